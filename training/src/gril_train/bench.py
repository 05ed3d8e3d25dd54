"""Measure training-step time per method on random data (to choose input size and width).

    python -m gril_train.bench --size 128 --width 0.5 --steps 5
"""

from __future__ import annotations

import argparse
import time

import torch

from .config import Config, METHODS
from .losses import coverage_gaze_loss, kl_heatmap, gaze_heatmap, masked_gaze_mse, weighted_action_mse
from .models import build_model


def step_times(method: str, cfg: Config, steps: int, warmup: int = 1) -> list[float]:
    torch.manual_seed(0)
    b = cfg.train.batch_size
    x = torch.rand(b, 3, cfg.data.height_px, cfg.data.width_px)
    a = torch.rand(b, 4) * 2 - 1
    g = torch.rand(b, 2)
    valid = torch.ones(b, dtype=torch.bool)
    w = torch.tensor(cfg.loss.action_weights)
    model = build_model(method, cfg)
    model.train()
    if method == "agil":
        # Policy stage (the dearer one): frozen gaze net forward + two-stream policy.
        model.gaze_net.eval()
        params = model.policy.parameters()
    else:
        params = model.parameters()
    opt = torch.optim.Adam(params, lr=3e-4)
    out = []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        opt.zero_grad()
        if method == "agil":
            with torch.no_grad():
                lm = model.gaze_net(x)
            loss = weighted_action_mse(model.policy(x, lm), a, w)
        else:
            o = model(x)
            loss = weighted_action_mse(o["action"], a, w)
            if method == "gril":
                loss = 0.9 * loss + 0.1 * masked_gaze_mse(o["gaze"], g, valid)
            elif method == "cgl":
                loss = 0.9 * loss + 0.1 * coverage_gaze_loss(o["features"], g, valid)
        loss.backward()
        opt.step()
        if i >= warmup:
            out.append(time.perf_counter() - t0)
    return out


def agil_gaze_step_times(cfg: Config, steps: int, warmup: int = 1) -> list[float]:
    b = cfg.train.batch_size
    x = torch.rand(b, 3, cfg.data.height_px, cfg.data.width_px)
    g = torch.rand(b, 2)
    valid = torch.ones(b, dtype=torch.bool)
    model = build_model("agil", cfg).gaze_net
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=3e-4)
    out = []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        opt.zero_grad()
        lm = model(x)
        loss = kl_heatmap(gaze_heatmap(g, lm.shape[1], lm.shape[2], 10.0), lm, valid)
        loss.backward()
        opt.step()
        if i >= warmup:
            out.append(time.perf_counter() - t0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--width", type=float, default=0.5)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--methods", default=",".join(METHODS))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = Config()
    cfg.data.height_px = cfg.data.width_px = args.size
    cfg.model.width_mult = args.width
    cfg.validate()
    print(f"size {args.size} width {args.width} batch {cfg.train.batch_size} threads {args.threads}")
    for m in args.methods.split(","):
        ts = sorted(step_times(m, cfg, args.steps))
        print(f"{m:5s} step median {ts[len(ts) // 2] * 1000:8.1f} ms  min {ts[0] * 1000:8.1f} ms")
        if m == "agil":
            ts = sorted(agil_gaze_step_times(cfg, args.steps))
            print(f"agil-gaze step median {ts[len(ts) // 2] * 1000:8.1f} ms  min {ts[0] * 1000:8.1f} ms")


if __name__ == "__main__":
    main()
