"""Make GRIL-shaped benchmark models: float ONNX + int8 QDQ with the training recipe.

    training/.venv/bin/python tools/bench_models.py --size 96 --width 0.5 --out /tmp/gril_bench

Random weights (seeded), BatchNorm statistics recalibrated on synthetic forest-like frames so the
activations have realistic ranges; the frames (uint8 NHWC) are written next to the models as
``frames_<size>.npy`` for the accuracy check and for the tract bench.
Writes ``gril_<width>_<size>_fp32.onnx`` and ``gril_<width>_<size>_int8.onnx`` (recipe = the
``[quant]`` section of training/configs/default.toml unless overridden with --set quant.key=value).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "training" / "src"))

import torch  # noqa: E402

from gril_train.config import load_config  # noqa: E402
from gril_train.export import export_onnx  # noqa: E402
from gril_train.models import build_model  # noqa: E402
from gril_train.quantize import compare_int8_float, quantize_model, synthetic_frames  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", type=int, default=96)
    ap.add_argument("--width", type=float, default=0.5)
    ap.add_argument("--out", default="/tmp/gril_bench")
    ap.add_argument("--calib", type=int, default=64, help="calibration frames")
    ap.add_argument("--set", action="append", default=[], help="config override section.key=value")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    torch.manual_seed(a.seed)
    torch.set_num_threads(2)
    cfg = load_config(ROOT / "training" / "configs" / "default.toml",
                      [f"data.height_px={a.size}", f"data.width_px={a.size}", f"model.width_mult={a.width}",
                       *a.set])
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    frames = synthetic_frames(a.calib + 32, a.size, seed=a.seed)
    calib, test = frames[:a.calib], frames[a.calib:]
    np.save(out / f"frames_{a.size}.npy", test)
    model = build_model("gril", cfg)
    # BatchNorm recalibration: a few train-mode passes (no grad) so running stats match the frames.
    for mod in model.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.reset_running_stats()
            mod.momentum = None  # cumulative average: the stats of exactly these frames
    model.train()
    with torch.no_grad():
        x = torch.from_numpy(calib).permute(0, 3, 1, 2).float() / 255.0
        model(x)
    model.eval()
    # Head calibration: random heads on random features give outputs that barely depend on the
    # image, which would make the int8-vs-float error meaningless. Whiten the first layer of
    # each head on the calibration features, so that the outputs move by O(0.1-1) across frames.
    with torch.no_grad():
        f = torch.flatten(model.trunk(model.norm(x)), 1)
        # One scale for all features (per-feature whitening would amplify near-constant
        # features, i.e. quantization noise, far beyond what a trained head does).
        mean, std = f.mean(0), f.std(0).mean().clamp(min=1e-6)
        g = torch.Generator().manual_seed(a.seed + 1)
        for head in (model.action_head, model.gaze_head):
            if head is None:
                continue
            l1, l2 = head[0], head[3]
            r = torch.randn(l1.out_features, l1.in_features, generator=g) / l1.in_features ** 0.5
            l1.weight.copy_(r / std)
            l1.bias.copy_(-(r / std) @ mean)
            l2.weight.copy_(torch.randn(l2.out_features, l2.in_features, generator=g) * (2.0 / l2.in_features) ** 0.5)
            l2.bias.zero_()
    tag = f"gril_{a.width:g}_{a.size}"
    fp = export_onnx(model, "gril", cfg, "bench-random", "0" * 64, out / f"{tag}_fp32.onnx")
    qp = quantize_model(fp, out / f"{tag}_int8.onnx", calib, cfg.quant)
    err = compare_int8_float(fp, qp, test)
    (out / f"{tag}_accuracy_ort.json").write_text(json.dumps(err, indent=1))
    print(json.dumps({"float": str(fp), "int8": str(qp), "ort_int8_vs_float": err}))


if __name__ == "__main__":
    main()
