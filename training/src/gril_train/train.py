"""Training loop shared by the four methods (appendix C hyperparameters).

``train(method, data_dir, cfg, runs_dir)`` reads and validates the demonstrations, builds the
frame cache, splits by episode, applies appendix B to the training split, trains with Adam and a
staircase exponential learning-rate decay, keeps the best-validation checkpoint, and writes a run
directory: ``config.json``, ``metrics.csv``, ``loss_curves.png``, ``best.pt``, ``summary.json``.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from .augment import Samples, augment_train, episode_samples, gather_images, split_episodes
from .config import METHODS, TRAINING_DIR, Config
from .data import Dataset, frame_cache, load_dataset
from .losses import (REFERENCE_WIDTH_PX, coverage_gaze_loss, gaze_heatmap, kl_heatmap, masked_gaze_mse,
                     weighted_action_mse)
from .models import AgilNet, build_model, has_gaze_output

log = logging.getLogger(__name__)


class TrainError(RuntimeError):
    """Training cannot proceed (empty split, unknown method)."""


@dataclass
class Prepared:
    """Everything a run needs from the data: frames, splits, identity."""

    ds: Dataset
    frames: np.ndarray
    train: Samples
    val: Samples
    train_episodes: list[str]
    val_episodes: list[str]


def prepare_data(data_dir: str | Path, cfg: Config) -> Prepared:
    d = cfg.data
    ds = load_dataset(data_dir, include_failed=d.include_failed, max_bad_row_fraction=d.max_bad_row_fraction)
    cache_dir = Path(d.cache_dir)
    if not cache_dir.is_absolute():
        cache_dir = TRAINING_DIR / cache_dir
    frames = frame_cache(ds, d.height_px, d.width_px, cache_dir, progress=cfg.train.progress)
    tr_ids, va_ids = split_episodes(len(ds.episodes), d.val_fraction, d.split_seed)
    raw_train = episode_samples(ds, tr_ids)
    val = episode_samples(ds, va_ids)
    if d.frame_stride > 1:
        raw_train = _stride(raw_train, d.frame_stride)
        val = _stride(val, d.frame_stride)
    train = augment_train(raw_train, d.flip_augment, d.zero_yaw_reject_fraction, d.zero_yaw_eps, d.undersample_seed)
    if len(train) == 0:
        raise TrainError("no training samples after augmentation/undersampling")
    log.info("train: %d episodes, %d raw -> %d samples after appendix B; val: %d episodes, %d samples",
             len(tr_ids), len(raw_train), len(train), len(va_ids), len(val))
    return Prepared(ds=ds, frames=frames, train=train, val=val,
                    train_episodes=[ds.episodes[i].name for i in tr_ids],
                    val_episodes=[ds.episodes[i].name for i in va_ids])


def _stride(s: Samples, k: int) -> Samples:
    keep = []
    for ep in np.unique(s.episode):
        idx = np.flatnonzero(s.episode == ep)
        keep.append(idx[::k])
    return s.subset(np.concatenate(keep)) if keep else s


def to_tensor(imgs: np.ndarray, channels_last: bool = False) -> torch.Tensor:
    """uint8 [b, H, W, 3] -> float [b, 3, H, W] in [0, 1]."""
    x = torch.from_numpy(np.ascontiguousarray(imgs)).permute(0, 3, 1, 2).float().div_(255.0)
    return x.contiguous(memory_format=torch.channels_last) if channels_last else x.contiguous()


def batch_tensors(p: Prepared, s: Samples, idx: np.ndarray, channels_last: bool) -> dict[str, torch.Tensor]:
    return {
        "x": to_tensor(gather_images(p.frames, s, idx), channels_last),
        "action": torch.from_numpy(s.action[idx]),
        "gaze": torch.from_numpy(np.nan_to_num(s.gaze[idx], nan=0.0)),
        "gaze_raw": torch.from_numpy(s.gaze[idx]),
        "valid": torch.from_numpy(s.gaze_valid[idx]),
    }


def lr_at(step: int, cfg: Config) -> float:
    """Staircase exponential decay: lr * rate ** floor(step / decay_steps)."""
    t = cfg.train
    return t.lr * t.lr_decay_rate ** (step // t.lr_decay_steps)


class MethodLoss:
    """The training criterion of each method (and of AGIL's gaze stage, ``agil_gaze``)."""

    def __init__(self, method: str, cfg: Config) -> None:
        self.method = method
        self.cfg = cfg
        self.w = torch.tensor(cfg.loss.action_weights, dtype=torch.float32)

    def __call__(self, model: torch.nn.Module, b: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        lo = self.cfg.loss
        if self.method == "agil_gaze":
            assert isinstance(model, AgilNet)
            lm = model.gaze_net(b["x"])
            target = gaze_heatmap(b["gaze_raw"], lm.shape[1], lm.shape[2], lo.heatmap_kernel_px)
            kl = kl_heatmap(target, lm, b["valid"])
            return kl, {"kl": float(kl.detach())}
        if self.method == "agil":
            assert isinstance(model, AgilNet)
            with torch.no_grad():
                lm = model.gaze_net(b["x"])
            act = model.policy(b["x"], lm)
            bc = weighted_action_mse(act, b["action"], self.w)
            return bc, {"bc": float(bc.detach())}
        out = model(b["x"])
        bc = weighted_action_mse(out["action"], b["action"], self.w)
        if self.method == "bc":
            return bc, {"bc": float(bc.detach())}
        if self.method == "gril":
            gp = masked_gaze_mse(out["gaze"], b["gaze"], b["valid"])
            return lo.action_lambda * bc + lo.gaze_lambda * gp, {"bc": float(bc.detach()), "gaze_mse": float(gp.detach())}
        if self.method == "cgl":
            cg = coverage_gaze_loss(out["features"], b["gaze_raw"], b["valid"], lo.heatmap_kernel_px)
            return lo.action_lambda * bc + lo.gaze_lambda * cg, {"bc": float(bc.detach()), "cgl": float(cg.detach())}
        raise TrainError(f"unknown method {self.method!r}")


@torch.no_grad()
def evaluate(model: torch.nn.Module, method: str, p: Prepared, s: Samples, cfg: Config, stage: str,
             max_samples: int = 0) -> dict[str, float]:
    """Validation metrics: the stage's loss, per-component action MSE, gaze error (px at 224)."""
    model.eval()
    if isinstance(model, AgilNet):
        model.gaze_net.eval()
    n = len(s) if max_samples == 0 else min(len(s), max_samples)
    if n == 0:
        return {}
    idx_all = np.arange(len(s)) if n == len(s) else np.random.default_rng(0).choice(len(s), n, replace=False)
    crit = MethodLoss(stage, cfg)
    loss_sum, comp_sum = 0.0, {}
    se = np.zeros(4)
    gerr, gcount = 0.0, 0
    bs = max(cfg.train.batch_size, 64)
    for i in range(0, n, bs):
        idx = idx_all[i:i + bs]
        b = batch_tensors(p, s, idx, cfg.train.channels_last)
        loss, comps = crit(model, b)
        loss_sum += float(loss.detach()) * len(idx)
        for k, v in comps.items():
            comp_sum[k] = comp_sum.get(k, 0.0) + v * len(idx)
        if stage != "agil_gaze":
            out = model(b["x"])
            se += ((out["action"] - b["action"]) ** 2).sum(dim=0).numpy()
            if "gaze" in out and b["valid"].any():
                v = b["valid"]
                d = (out["gaze"][v] - b["gaze"][v]) * REFERENCE_WIDTH_PX
                gerr += float(d.norm(dim=1).sum())
                gcount += int(v.sum())
        else:
            v = b["valid"]
            if v.any():
                from .losses import expected_coordinate
                g = expected_coordinate(model.gaze_net(b["x"]))
                d = (g[v] - b["gaze"][v]) * REFERENCE_WIDTH_PX
                gerr += float(d.norm(dim=1).sum())
                gcount += int(v.sum())
    m = {"loss": loss_sum / n}
    m.update({k: v / n for k, v in comp_sum.items()})
    if stage != "agil_gaze":
        for j, name in enumerate(("roll", "pitch", "yaw", "throttle")):
            m[f"mse_{name}"] = float(se[j] / n)
        m["mse_weighted"] = float((se / n * np.asarray(cfg.loss.action_weights)).sum())
    if gcount:
        m["gaze_err_px224"] = gerr / gcount
    return m


def _plot(metrics_rows: list[dict], path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(6, 4))
    for stage in sorted({r["stage"] for r in metrics_rows}):
        rows = [r for r in metrics_rows if r["stage"] == stage]
        ep = [r["epoch"] for r in rows]
        ax.plot(ep, [r["train_loss"] for r in rows], marker="o", label=f"{stage} train")
        if any(r.get("val_loss") is not None for r in rows):
            ax.plot(ep, [r.get("val_loss", math.nan) for r in rows], marker="s", label=f"{stage} val")
    ax.set_xlabel("epoch")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def effective_epochs(cfg: Config, n_train: int) -> int:
    t = cfg.train
    if t.sample_budget > 0:
        return min(t.epochs, max(1, round(t.sample_budget / max(n_train, 1))))
    return t.epochs


def _fit_stage(model: torch.nn.Module, params: list[torch.nn.Parameter], stage: str, method: str, p: Prepared,
               cfg: Config, epochs: int, run_dir: Path, rows: list[dict], seed: int) -> dict:
    """Train one stage; returns the best validation metrics; best weights are loaded into ``model``."""
    t = cfg.train
    opt = torch.optim.Adam(params, lr=t.lr)
    crit = MethodLoss(stage, cfg)
    n = len(p.train)
    steps_per_epoch = math.ceil(n / t.batch_size)
    if t.max_steps_per_epoch:
        steps_per_epoch = min(steps_per_epoch, t.max_steps_per_epoch)
    best = {"val_loss": math.inf}
    best_state = None
    step = 0
    rng = np.random.default_rng(seed)
    from tqdm import tqdm
    for epoch in range(1, epochs + 1):
        model.train()
        if stage == "agil":
            model.gaze_net.eval()  # frozen: BN statistics and weights stay as trained
        perm = rng.permutation(n)
        t0 = time.perf_counter()
        loss_sum, comp_sum, seen = 0.0, {}, 0
        bar = tqdm(range(steps_per_epoch), desc=f"{method}:{stage} epoch {epoch}/{epochs}", unit="step",
                   disable=not t.progress, leave=False)
        for si in bar:
            idx = perm[si * t.batch_size:(si + 1) * t.batch_size]
            if len(idx) == 0:
                break
            b = batch_tensors(p, p.train, idx, t.channels_last)
            if stage == "agil_gaze" and not bool(b["valid"].any()):
                continue  # no gaze in this batch: nothing to learn for the gaze network
            for g in opt.param_groups:
                g["lr"] = lr_at(step, cfg)
            opt.zero_grad(set_to_none=True)
            loss, comps = crit(model, b)
            if not torch.isfinite(loss):
                raise TrainError(f"{method}:{stage}: non-finite loss at step {step}")
            loss.backward()
            opt.step()
            step += 1
            loss_sum += float(loss.detach()) * len(idx)
            seen += len(idx)
            for k, v in comps.items():
                comp_sum[k] = comp_sum.get(k, 0.0) + v * len(idx)
            bar.set_postfix(loss=f"{float(loss.detach()):.4f}")
        train_s = time.perf_counter() - t0
        row = {"stage": stage, "epoch": epoch, "step": step, "lr": lr_at(step, cfg),
               "train_loss": loss_sum / max(seen, 1), "train_s": round(train_s, 2),
               "samples_per_s": round(seen / train_s, 1) if train_s > 0 else 0.0}
        row.update({f"train_{k}": v / max(seen, 1) for k, v in comp_sum.items()})
        vm = evaluate(model, method, p, p.val, cfg, stage, t.max_val_samples) if len(p.val) else {}
        row["val_loss"] = vm.get("loss")
        row.update({f"val_{k}": v for k, v in vm.items() if k != "loss"})
        rows.append(row)
        _write_metrics(rows, run_dir / "metrics.csv")
        score = vm.get("loss", row["train_loss"])  # no validation split: fall back to training loss
        log.info("%s:%s epoch %d/%d train %.5f val %s (%.0f samples/s)", method, stage, epoch, epochs,
                 row["train_loss"], f"{score:.5f}" if vm else "-", row["samples_per_s"])
        if score < best["val_loss"]:
            best = {"val_loss": score, "epoch": epoch, **{f"val_{k}": v for k, v in vm.items() if k != "loss"}}
            best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
    if best_state is not None:
        model.load_state_dict(best_state)
    best["steps"] = step
    return best


def _write_metrics(rows: list[dict], path: Path) -> None:
    keys: list[str] = []
    for r in rows:
        for k in r:
            if k not in keys:
                keys.append(k)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in keys})


def train(method: str, data: str | Path | Prepared, cfg: Config, runs_dir: str | Path,
          run_name: str | None = None) -> Path:
    """Train ``method`` on the demonstrations; returns the run directory (with ``best.pt``)."""
    if method not in METHODS:
        raise TrainError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    cfg.validate()
    torch.set_num_threads(cfg.train.threads)
    torch.manual_seed(cfg.train.seed)
    np.random.seed(cfg.train.seed)
    p = data if isinstance(data, Prepared) else prepare_data(data, cfg)
    run_dir = Path(runs_dir) / (run_name or f"{method}_{time.strftime('%Y%m%d_%H%M%S')}")
    run_dir.mkdir(parents=True, exist_ok=True)
    epochs = effective_epochs(cfg, len(p.train))
    gaze_epochs = (cfg.train.agil_gaze_epochs or epochs) if method == "agil" else 0
    record = {"method": method, "config": cfg.to_dict(), "effective_epochs": epochs,
              "agil_gaze_epochs": gaze_epochs,
              "dataset": {"id": p.ds.dataset_id, "sha256": p.ds.sha256, "root": str(p.ds.root),
                          "validation": p.ds.report.summary()},
              "split": {"train_episodes": p.train_episodes, "val_episodes": p.val_episodes,
                        "train_samples": len(p.train), "val_samples": len(p.val)},
              "torch": torch.__version__}
    (run_dir / "config.json").write_text(json.dumps(record, indent=2))

    torch.manual_seed(cfg.train.seed)
    model = build_model(method, cfg)
    if cfg.train.channels_last:
        model = model.to(memory_format=torch.channels_last)
    rows: list[dict] = []
    t0 = time.perf_counter()
    summary: dict = {"method": method}
    if method == "agil":
        assert isinstance(model, AgilNet)
        summary["gaze_stage"] = _fit_stage(model, list(model.gaze_net.parameters()), "agil_gaze", method, p, cfg,
                                           gaze_epochs, run_dir, rows, cfg.train.seed)
        for prm in model.gaze_net.parameters():
            prm.requires_grad_(False)
        summary["best"] = _fit_stage(model, list(model.policy.parameters()), "agil", method, p, cfg, epochs,
                                     run_dir, rows, cfg.train.seed + 1)
    else:
        summary["best"] = _fit_stage(model, list(model.parameters()), method, method, p, cfg, epochs, run_dir,
                                     rows, cfg.train.seed)
    summary["train_time_s"] = round(time.perf_counter() - t0, 1)
    summary["train_samples"] = len(p.train)
    summary["epochs"] = epochs
    final_val = evaluate(model, method, p, p.val, cfg, method, 0) if len(p.val) else {}
    summary["val"] = final_val
    model = model.to(memory_format=torch.contiguous_format)
    torch.save({"method": method, "state_dict": model.state_dict(), "config": cfg.to_dict()}, run_dir / "best.pt")
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    _plot(rows, run_dir / "loss_curves.png", f"{method} ({p.ds.dataset_id})")
    log.info("%s: trained in %.0f s, run dir %s", method, summary["train_time_s"], run_dir)
    return run_dir


def load_run_model(run_dir: str | Path) -> tuple[str, torch.nn.Module, Config, dict]:
    """(method, model in eval mode, config, run record) from a run directory."""
    from .config import config_from_dict
    run_dir = Path(run_dir)
    record = json.loads((run_dir / "config.json").read_text())
    ck = torch.load(run_dir / "best.pt", map_location="cpu", weights_only=True)
    cfg = config_from_dict(ck["config"])
    cfg.model.pretrained_path = ""  # weights come from the checkpoint
    model = build_model(ck["method"], cfg)
    model.load_state_dict(ck["state_dict"])
    model.eval()
    return ck["method"], model, cfg, record


__all__ = ["train", "prepare_data", "evaluate", "load_run_model", "lr_at", "effective_epochs", "Prepared",
           "MethodLoss", "TrainError", "has_gaze_output"]
