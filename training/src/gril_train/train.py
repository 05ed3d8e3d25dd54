"""Training loop shared by the four methods (appendix C hyperparameters).

``train(method, data, cfg, runs_dir)`` reads and validates the demonstrations, builds the
frame cache, splits by episode, applies appendix B to the training split, trains with Adam and a
staircase exponential learning-rate decay, keeps the best-validation checkpoint, and writes a run
directory: ``config.json``, ``metrics.csv``, ``loss_curves.png``, ``best.pt``, ``summary.json``.

``data`` may name several dataset roots, each with a repetition weight (``PATH@K``): DAgger rounds
aggregated with the demonstrations. ``init`` fine-tunes from an earlier run's ``best.pt``.
"""

from __future__ import annotations

import csv
import dataclasses
import hashlib
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .augment import Samples, augment_train, episode_samples, gather_images, split_episodes
from .config import METHODS, TRAINING_DIR, Config
from .data import (CLEARANCE_RANGE_M, ConcatFrames, DataRoot, Dataset, Episode, ValidationReport, clearance_columns,
                   combined_identity, frame_cache, load_dataset, parse_data_specs)
from .losses import (REFERENCE_WIDTH_PX, coverage_gaze_loss, gaze_heatmap, kl_heatmap, masked_gaze_mse,
                     weighted_action_mse)
from .models import AgilNet, build_model, has_gaze_output

log = logging.getLogger(__name__)


class TrainError(RuntimeError):
    """Training cannot proceed (empty split, unknown method)."""


@dataclass
class Prepared:
    """Everything a run needs from the data: frames, splits, identity.

    With several dataset roots, ``ds`` is their concatenation (episodes in root order, named
    ``<label>/<episode>``, identity from :func:`combined_identity`), ``frames`` a
    :class:`ConcatFrames` over the per-root caches, and ``roots`` describes each root."""

    ds: Dataset
    frames: np.ndarray
    train: Samples
    val: Samples
    train_episodes: list[str]
    val_episodes: list[str]
    roots: list[dict] = field(default_factory=list)


@dataclass
class _RootPart:
    ds: Dataset
    frames: np.ndarray
    train: Samples
    val: Samples
    tr_ids: list[int]
    va_ids: list[int]
    n_raw_train: int


def _prepare_root(root: DataRoot, cfg: Config) -> _RootPart:
    """Load, cache, split and augment one root (exactly the single-dataset recipe)."""
    d = cfg.data
    ds = load_dataset(root.path, include_failed=d.include_failed, max_bad_row_fraction=d.max_bad_row_fraction)
    cache_dir = Path(d.cache_dir)
    if not cache_dir.is_absolute():
        cache_dir = TRAINING_DIR / cache_dir
    frames = frame_cache(ds, d.height_px, d.width_px, cache_dir, progress=cfg.train.progress)
    tr_ids, va_ids = split_episodes(len(ds.episodes), d.val_fraction, d.split_seed)
    raw_train = episode_samples(ds, tr_ids, cfg.model.context_threshold)
    val = episode_samples(ds, va_ids, cfg.model.context_threshold)
    if d.frame_stride > 1:
        raw_train = _stride(raw_train, d.frame_stride)
        val = _stride(val, d.frame_stride)
    train = augment_train(raw_train, d.flip_augment, d.zero_yaw_reject_fraction, d.zero_yaw_eps, d.undersample_seed)
    if len(train) == 0:
        raise TrainError(f"{ds.root}: no training samples after augmentation/undersampling")
    if root.weight > 1:
        train = Samples.concat([train] * root.weight)
    log.info("%s: train %d episodes, %d raw -> %d samples after appendix B%s; val: %d episodes, %d samples",
             ds.dataset_id, len(tr_ids), len(raw_train), len(train),
             f" (x{root.weight})" if root.weight > 1 else "", len(va_ids), len(val))
    return _RootPart(ds, frames, train, val, tr_ids, va_ids, len(raw_train))


def _shift(s: Samples, frame_off: int, episode_off: int) -> Samples:
    return Samples(s.frame + frame_off, s.flip, s.action, s.gaze, s.gaze_valid, s.episode + episode_off, s.context,
                   s.clearance)


def _merged_report(reports: list[ValidationReport]) -> ValidationReport:
    out = ValidationReport()
    for r in reports:
        for f in dataclasses.fields(ValidationReport):
            if f.name == "problems":
                out.problems.extend(r.problems)
            else:
                setattr(out, f.name, getattr(out, f.name) + getattr(r, f.name))
    return out


def prepare_data(data, cfg: Config) -> Prepared:
    """Frames, splits and identity of one dataset root or several.

    ``data``: a path, a ``PATH@K`` / comma-separated spec string, or a list of them (see
    :func:`gril_train.data.parse_data_specs`). Each root is loaded, cached, split by episode and
    augmented on its own (the single-root recipe, same seeds); its training samples are repeated
    ``K`` times; the roots' samples are concatenated with unique frame and episode indices.
    """
    roots = parse_data_specs(data)
    parts = [_prepare_root(r, cfg) for r in roots]
    if len(parts) == 1:
        pt = parts[0]
        ds = pt.ds
        if roots[0].weight != 1:
            ds_id, sha = combined_identity([(ds.dataset_id, ds.sha256, roots[0].weight)])
            ds = dataclasses.replace(ds, dataset_id=ds_id, sha256=sha)
        frames, train, val = pt.frames, pt.train, pt.val
        train_eps = [pt.ds.episodes[i].name for i in pt.tr_ids]
        val_eps = [pt.ds.episodes[i].name for i in pt.va_ids]
        labels = [pt.ds.dataset_id]
    else:
        labels = _root_labels([pt.ds.dataset_id for pt in parts])
        episodes: list[Episode] = []
        trains, vals, train_eps, val_eps = [], [], [], []
        frame_off = 0
        for label, pt in zip(labels, parts):
            ep_off = len(episodes)
            episodes.extend(dataclasses.replace(e, name=f"{label}/{e.name}") for e in pt.ds.episodes)
            trains.append(_shift(pt.train, frame_off, ep_off))
            vals.append(_shift(pt.val, frame_off, ep_off))
            train_eps += [f"{label}/{pt.ds.episodes[i].name}" for i in pt.tr_ids]
            val_eps += [f"{label}/{pt.ds.episodes[i].name}" for i in pt.va_ids]
            frame_off += pt.ds.n_frames
        ds_id, sha = combined_identity([(pt.ds.dataset_id, pt.ds.sha256, r.weight) for r, pt in zip(roots, parts)])
        ds = Dataset(root=parts[0].ds.root, dataset_id=ds_id, sha256=sha, episodes=episodes,
                     report=_merged_report([pt.ds.report for pt in parts]))
        frames = ConcatFrames([pt.frames for pt in parts])
        train, val = Samples.concat(trains), Samples.concat(vals)
        log.info("aggregate %s: %d roots, train %d samples, val %d samples", ds_id, len(parts), len(train), len(val))
    info = [{"path": str(pt.ds.root), "label": label, "id": pt.ds.dataset_id, "sha256": pt.ds.sha256,
             "weight": r.weight, "episodes": len(pt.ds.episodes), "train_episodes": len(pt.tr_ids),
             "val_episodes": len(pt.va_ids), "train_samples": len(pt.train), "val_samples": len(pt.val)}
            for r, pt, label in zip(roots, parts, labels)]
    return Prepared(ds=ds, frames=frames, train=train, val=val, train_episodes=train_eps, val_episodes=val_eps,
                    roots=info)


def _root_labels(ids: list[str]) -> list[str]:
    """Per-root episode-name prefixes: the dataset id, with ``~2``, ``~3``... on repeats."""
    seen: dict[str, int] = {}
    out = []
    for i in ids:
        seen[i] = seen.get(i, 0) + 1
        out.append(i if seen[i] == 1 else f"{i}~{seen[i]}")
    return out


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
        "ctx": torch.from_numpy(np.ascontiguousarray(s.context[idx], dtype=np.float32)),
        "clearance": torch.from_numpy(np.ascontiguousarray(s.clearance[idx], dtype=np.float32)),
    }


def drop_context(b: dict[str, torch.Tensor], p_drop: float, rng: np.random.Generator) -> None:
    """Context dropout (``train.context_dropout``): zero each sample's context with probability
    ``p_drop``, in place."""
    if p_drop <= 0:
        return
    keep = torch.from_numpy((rng.random(len(b["ctx"])) >= p_drop).astype(np.float32)).unsqueeze(1)
    b["ctx"] = b["ctx"] * keep  # the whole context of a dropped sample: memory and velocity


def lr_at(step: int, cfg: Config, total_steps: int = 0) -> float:
    """The learning rate at optimizer step ``step`` (0-based) of a stage of ``total_steps``:
    ``train.lr_schedule`` "staircase" (lr * rate ** floor(step / decay_steps)) or "cosine"
    (lr * (1 + cos(pi * step / total_steps)) / 2; without a total, the staircase), times the linear
    warm-up (step + 1) / lr_warmup_steps during the first ``train.lr_warmup_steps``."""
    t = cfg.train
    if t.lr_schedule == "cosine" and total_steps > 0:
        lr = t.lr * 0.5 * (1.0 + math.cos(math.pi * min(step, total_steps) / total_steps))
    else:
        lr = t.lr * t.lr_decay_rate ** (step // t.lr_decay_steps)
    if t.lr_warmup_steps > 0 and step < t.lr_warmup_steps:
        lr *= (step + 1) / t.lr_warmup_steps
    return lr


class MethodLoss:
    """The training criterion of each method (and of AGIL's gaze stage, ``agil_gaze``)."""

    def __init__(self, method: str, cfg: Config) -> None:
        self.method = method
        self.cfg = cfg
        self.w = torch.tensor(cfg.loss.action_weights, dtype=torch.float32)
        self.clear_cols = torch.from_numpy(clearance_columns(cfg.loss.clearance_half_deg))
        self.near_cols = torch.from_numpy(clearance_columns(cfg.loss.near_half_deg))

    def action_loss(self, pred: torch.Tensor, b: dict[str, torch.Tensor]) -> torch.Tensor:
        """The weighted action MSE; with ``loss.near_weight`` > 1 the samples nearer an obstacle
        than ``loss.near_m`` (least clearance over +-near_half_deg) count that many times."""
        lo = self.cfg.loss
        if lo.near_weight <= 1 or "clearance" not in b:
            return weighted_action_mse(pred, b["action"], self.w)
        least = b["clearance"][:, self.near_cols].amin(dim=1)  # NaN (no clearance) compares False
        sw = torch.where(least < lo.near_m, torch.full_like(least, lo.near_weight), torch.ones_like(least))
        per = ((pred - b["action"]) ** 2 * self.w).sum(dim=1)
        return (per * sw).sum() / sw.sum()

    def clearance_loss(self, out: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> torch.Tensor | None:
        """MSE of the auxiliary clearance head (fraction of the probe range) over the samples with
        clearances; None without the head."""
        if "clearance" not in out or "clearance" not in b:
            return None
        target = b["clearance"][:, self.clear_cols] / CLEARANCE_RANGE_M
        ok = torch.isfinite(target).all(dim=1)
        if not ok.any():
            return out["clearance"].sum() * 0.0
        return ((out["clearance"][ok] - target[ok].clamp(0.0, 1.0)) ** 2).mean()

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
            act = model.policy(b["x"], lm, b.get("ctx"))
            bc = self.action_loss(act, b)
            return bc, {"bc": float(bc.detach())}
        out = model(b["x"], b.get("ctx"))
        bc = self.action_loss(out["action"], b)
        if self.method == "bc":
            loss, comps = bc, {"bc": float(bc.detach())}
        elif self.method == "gril":
            gp = masked_gaze_mse(out["gaze"], b["gaze"], b["valid"])
            loss, comps = lo.action_lambda * bc + lo.gaze_lambda * gp, {"bc": float(bc.detach()), "gaze_mse": float(gp.detach())}
        elif self.method == "cgl":
            cg = coverage_gaze_loss(out["features"], b["gaze_raw"], b["valid"], lo.heatmap_kernel_px)
            loss, comps = lo.action_lambda * bc + lo.gaze_lambda * cg, {"bc": float(bc.detach()), "cgl": float(cg.detach())}
        else:
            raise TrainError(f"unknown method {self.method!r}")
        cl = self.clearance_loss(out, b)
        if cl is not None:
            loss = loss + lo.clearance_lambda * cl
            comps["clearance_mse"] = float(cl.detach())
        return loss, comps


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
            out = model(b["x"], b.get("ctx"))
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


def steps_per_epoch(cfg: Config, n_train: int) -> int:
    t = cfg.train
    n = math.ceil(n_train / t.batch_size)
    return min(n, t.max_steps_per_epoch) if t.max_steps_per_epoch else n


def max_steps(cfg: Config) -> int:
    """Cap on optimizer steps per stage from ``train.max_train_samples`` (0 = none)."""
    t = cfg.train
    return math.ceil(t.max_train_samples / t.batch_size) if t.max_train_samples > 0 else 0


def effective_epochs(cfg: Config, n_train: int) -> int:
    """min(epochs, max(1, round(sample_budget / n_train))) with a sample budget; then, with
    ``train.max_train_samples``, no more epochs than that many samples need (the last one may stop
    part way)."""
    t = cfg.train
    epochs = t.epochs
    if t.sample_budget > 0:
        epochs = min(epochs, max(1, round(t.sample_budget / max(n_train, 1))))
    if t.max_train_samples > 0:
        per_epoch = max(1, min(n_train, steps_per_epoch(cfg, n_train) * t.batch_size))
        epochs = min(epochs, max(1, math.ceil(t.max_train_samples / per_epoch)))
    return epochs


def freeze_batchnorm(model: torch.nn.Module) -> int:
    """Puts every BatchNorm layer of `model` in eval mode (train.freeze_bn): it normalizes with its
    running statistics and leaves them as they are, while its scale and shift still train.
    Returns how many layers it froze."""
    n = 0
    for mod in model.modules():
        if isinstance(mod, torch.nn.modules.batchnorm._BatchNorm):
            mod.eval()
            n += 1
    return n


def freeze_trunks(model: torch.nn.Module, params: list[torch.nn.Parameter]) -> tuple[list[torch.nn.Module],
                                                                                     list[torch.nn.Parameter]]:
    """``train.freeze_trunk``: the model's convolutional trunks stop learning (no gradient; the
    caller keeps them in eval mode, so their BatchNorm statistics stay too). Returns the trunks and
    what is left of ``params`` to train; refuses a model with nothing left."""
    from .models import Trunk
    trunks = [m for m in model.modules() if isinstance(m, Trunk)]
    held = {id(q) for m in trunks for q in m.parameters()}
    for m in trunks:
        for q in m.parameters():
            q.requires_grad_(False)
    left = [q for q in params if id(q) not in held]
    if not left:
        raise TrainError("train.freeze_trunk: nothing left to train (this stage has only trunk weights)")
    return trunks, left


def anchored_episodes(ds: Dataset) -> np.ndarray:
    """``train.anchor_successes``: per episode of ``ds``, whether it is an on-policy flight that
    reached the truck with no frame flown by the expert."""
    return np.array([e.meta.get("on_policy") is True and e.meta.get("success") is True
                     and e.meta.get("expert_frames") == 0 for e in ds.episodes], dtype=bool)


def _anchor_teacher(model: torch.nn.Module, method: str, p: Prepared) -> tuple[torch.nn.Module, np.ndarray]:
    """The frozen copy of the starting model and the per-training-sample anchor mask."""
    import copy
    if method not in ("gril", "bc", "cgl"):
        raise TrainError(f"train.anchor_successes: not for {method} (GRIL, BC and BC+CGL only)")
    teacher = copy.deepcopy(model).eval()
    for q in teacher.parameters():
        q.requires_grad_(False)
    per_episode = anchored_episodes(p.ds)
    mask = per_episode[p.train.episode]
    log.info("anchor_successes: %d of %d episodes, %d of %d training samples take the starting model's actions",
             int(per_episode.sum()), len(per_episode), int(mask.sum()), len(mask))
    return teacher, mask


def anchor_targets(b: dict[str, torch.Tensor], teacher: torch.nn.Module, mask: np.ndarray) -> None:
    """Replaces, in place, the action targets of the batch's anchored samples by the teacher's
    outputs on the same image and (already dropped-out) context."""
    a = torch.from_numpy(mask)
    if not bool(a.any()):
        return
    with torch.no_grad():
        ta = teacher(b["x"], b.get("ctx"))["action"].to(b["action"].dtype)
    b["action"] = torch.where(a.unsqueeze(1), ta, b["action"])


class WeightEma:
    """Exponential moving average of a model's state (``train.ema_decay``): floating-point
    parameters and buffers (BatchNorm statistics) are averaged, integer buffers copied. The decay
    warms up as min(d, (1 + n) / (10 + n)) after n updates, so a short run is not dominated by its
    initial weights."""

    def __init__(self, model: torch.nn.Module, decay: float) -> None:
        self.decay = decay
        self.updates = 0
        self.state = {k: v.detach().clone() for k, v in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model: torch.nn.Module) -> None:
        d = min(self.decay, (1.0 + self.updates) / (10.0 + self.updates))
        self.updates += 1
        for k, v in model.state_dict().items():
            e = self.state[k]
            if e.is_floating_point():
                e.mul_(d).add_(v.detach(), alpha=1.0 - d)
            else:
                e.copy_(v)

    def swap_into(self, model: torch.nn.Module) -> dict:
        """Load the average into ``model``; returns the raw state to restore afterwards."""
        raw = {k: v.detach().clone() for k, v in model.state_dict().items()}
        model.load_state_dict(self.state)
        return raw


def _fit_stage(model: torch.nn.Module, params: list[torch.nn.Parameter], stage: str, method: str, p: Prepared,
               cfg: Config, epochs: int, run_dir: Path, rows: list[dict], seed: int) -> dict:
    """Train one stage; returns the best validation metrics; best weights are loaded into ``model``
    (with ``train.ema_decay`` > 0: the weights' moving average is what is validated and kept)."""
    t = cfg.train
    trunks: list[torch.nn.Module] = []
    if t.freeze_trunk:
        trunks, params = freeze_trunks(model, params)
        log.info("%s:%s: trunks frozen, %d parameters train", method, stage, sum(q.numel() for q in params))
    teacher, anchor = _anchor_teacher(model, method, p) if t.anchor_successes else (None, None)
    opt = torch.optim.Adam(params, lr=t.lr)
    ema = WeightEma(model, t.ema_decay) if t.ema_decay > 0 else None
    crit = MethodLoss(stage, cfg)
    n = len(p.train)
    n_steps = steps_per_epoch(cfg, n)
    cap = max_steps(cfg)
    # The stage's optimizer steps, for the cosine schedule (the cap may end it part way).
    total_steps = min(cap, epochs * n_steps) if cap else epochs * n_steps
    best = {"val_loss": math.inf}
    best_state = None
    step = 0
    rng = np.random.default_rng(seed)
    ctx_rng = np.random.default_rng(seed + 7919)
    p_ctx_drop = t.context_dropout if cfg.model.context else 0.0
    from tqdm import tqdm
    for epoch in range(1, epochs + 1):
        model.train()
        if stage == "agil":
            model.gaze_net.eval()  # frozen: BN statistics and weights stay as trained
        if t.freeze_bn:
            freeze_batchnorm(model)
        for m in trunks:
            m.eval()
        perm = rng.permutation(n)
        t0 = time.perf_counter()
        loss_sum, comp_sum, seen = 0.0, {}, 0
        if cap and step >= cap:
            break
        # The bar counts the steps this epoch will take: with train.max_train_samples, the cap.
        bar = tqdm(range(n_steps), desc=f"{method}:{stage} epoch {epoch}/{epochs}", unit="step",
                   total=min(n_steps, cap - step) if cap else n_steps, disable=not t.progress, leave=False)
        for si in bar:
            idx = perm[si * t.batch_size:(si + 1) * t.batch_size]
            if len(idx) == 0 or (cap and step >= cap):
                break
            b = batch_tensors(p, p.train, idx, t.channels_last)
            drop_context(b, p_ctx_drop, ctx_rng)
            if teacher is not None:
                anchor_targets(b, teacher, anchor[idx])
            if stage == "agil_gaze" and not bool(b["valid"].any()):
                continue  # no gaze in this batch: nothing to learn for the gaze network
            for g in opt.param_groups:
                g["lr"] = lr_at(step, cfg, total_steps)
            opt.zero_grad(set_to_none=True)
            loss, comps = crit(model, b)
            if not torch.isfinite(loss):
                raise TrainError(f"{method}:{stage}: non-finite loss at step {step}")
            loss.backward()
            opt.step()
            if ema is not None:
                ema.update(model)
            step += 1
            loss_sum += float(loss.detach()) * len(idx)
            seen += len(idx)
            for k, v in comps.items():
                comp_sum[k] = comp_sum.get(k, 0.0) + v * len(idx)
            bar.set_postfix(loss=f"{float(loss.detach()):.4f}")
        train_s = time.perf_counter() - t0
        row = {"stage": stage, "epoch": epoch, "step": step, "lr": lr_at(step, cfg, total_steps),
               "train_loss": loss_sum / max(seen, 1), "train_s": round(train_s, 2),
               "samples_per_s": round(seen / train_s, 1) if train_s > 0 else 0.0}
        row.update({f"train_{k}": v / max(seen, 1) for k, v in comp_sum.items()})
        raw = ema.swap_into(model) if ema is not None else None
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
            if t.max_val_samples == 0 and vm:
                best["_full_val"] = vm  # the whole split: train() need not evaluate it again
        if raw is not None:
            model.load_state_dict(raw)  # training goes on from the raw weights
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


# Settings that change the shape of the weights or what they were trained to see: a checkpoint
# given to ``--init`` must agree on all of them.
_INIT_MUST_MATCH = (("model", "width_mult"), ("model", "extra_conv_channels"), ("model", "head_hidden"))
# The input size may differ (``data.height_px`` / ``width_px``): the convolutions do not depend on
# it, and the heads' first layers, which see the flattened feature map, are resampled to the new
# map (``_resample_for_input``).


def load_init_checkpoint(path: str | Path, method: str, cfg: Config) -> tuple[dict, Path]:
    """The checkpoint to fine-tune from (a run's ``best.pt``, or its run directory), refused with a
    clear error unless it is of ``method`` and has the same model config (the input size may
    differ: see ``_resample_for_input``)."""
    p = Path(path)
    if p.is_dir():
        p = p / "best.pt"
    if not p.is_file():
        raise TrainError(f"init checkpoint not found: {p}")
    try:
        ck = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - torch raises many types for a bad file
        raise TrainError(f"init checkpoint {p} cannot be read: {e}") from e
    if not isinstance(ck, dict) or not {"method", "state_dict", "config"} <= set(ck):
        raise TrainError(f"init checkpoint {p} is not a gril_train best.pt (method, state_dict, config)")
    if ck["method"] != method:
        raise TrainError(f"init checkpoint {p} is a {ck['method']!r} model; this run trains {method!r}")
    old = ck["config"] if isinstance(ck["config"], dict) else {}
    diffs = []
    for section, key in _INIT_MUST_MATCH:
        was = old.get(section, {}).get(key)
        now = getattr(getattr(cfg, section), key)
        if was != now:
            diffs.append(f"{section}.{key} {was!r} in the checkpoint, {now!r} in this run")
    d = old.get("data", {})
    if method == "agil" and (d.get("height_px"), d.get("width_px")) != (cfg.data.height_px, cfg.data.width_px):
        # AGIL's gaze network decodes a heatmap of the input's size: no resampling for it.
        diffs.append(f"data.height_px/width_px {d.get('height_px')!r}x{d.get('width_px')!r} in the checkpoint, "
                     f"{cfg.data.height_px}x{cfg.data.width_px} in this run (an AGIL model keeps its input size)")
    if diffs:
        raise TrainError(f"init checkpoint {p} does not match this run's model config: " + "; ".join(diffs))
    return ck, p


def build_run_model(method: str, cfg: Config, init_ck: dict | None = None) -> torch.nn.Module:
    """The model a run starts from: fresh (seeded by the caller), or the ``init_ck`` weights."""
    if init_ck is None:
        return build_model(method, cfg)
    # The weights come from the checkpoint: no ImageNet backbone file is needed or read.
    model = build_model(method, dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, pretrained_path="")))
    state = _resample_for_input(init_ck["state_dict"], init_ck.get("config"), model, cfg)
    state = _widen_for_context(state, model.state_dict())
    fresh = [k for k in model.state_dict() if k.startswith("clearance_head.") and k not in state]
    for k in fresh:  # the training-only auxiliary head starts fresh on an init without one
        state[k] = model.state_dict()[k]
    if fresh:
        log.info("init: the clearance head (%d tensors) starts fresh", len(fresh))
    try:
        model.load_state_dict(state)
    except RuntimeError as e:
        raise TrainError(f"init checkpoint does not fit the {method} model: {e}") from e
    return model


def _feature_hw(cfg_dict: dict | None, cfg: Config) -> tuple[int, int] | None:
    """The trunk's feature-map size for the input size recorded in a checkpoint's config."""
    if not isinstance(cfg_dict, dict):
        return None
    d = cfg_dict.get("data", {})
    h, w = d.get("height_px"), d.get("width_px")
    if not isinstance(h, int) or not isinstance(w, int):
        return None
    if (h, w) == (cfg.data.height_px, cfg.data.width_px):
        return None
    from .models import Trunk
    old = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, height_px=h, width_px=w),
                              model=dataclasses.replace(cfg.model, pretrained_path=""))
    return Trunk(old).out_hw


def _resample_for_input(old: dict, old_cfg: dict | None, model: torch.nn.Module, cfg: Config) -> dict:
    """A checkpoint trained at another input size made to fit this one. Every convolution keeps
    its weights (they do not depend on the input size); the first layer of each head sees the
    flattened C x h x w feature map, so its weights are viewed as [hidden, C, h, w], resampled
    bilinearly (corners aligned) to the new map h' x w' and scaled by (h w) / (h' w'), which keeps
    a head's response to a map that is constant over space; the context columns after the map are
    kept as they are. The fine-tune then adapts the rest. Same input size: the state unchanged."""
    trunk = getattr(model, "trunk", None)
    old_hw = _feature_hw(old_cfg, cfg) if trunk is not None else None
    if old_hw is None or tuple(old_hw) == tuple(trunk.out_hw):
        return old
    c = trunk.out_channels
    (h0, w0), (h1, w1) = old_hw, trunk.out_hw
    new = model.state_dict()
    out = dict(old)
    for k, v in new.items():
        wt = old.get(k)
        if wt is None or not k.endswith("_head.0.weight") or wt.ndim != 2 or v.ndim != 2:
            continue
        extra = wt.shape[1] - c * h0 * w0
        if extra < 0 or v.shape[1] != c * h1 * w1 + extra or wt.shape[0] != v.shape[0]:
            continue
        grid = wt[:, : c * h0 * w0].reshape(wt.shape[0], c, h0, w0).float()
        res = torch.nn.functional.interpolate(grid, size=(h1, w1), mode="bilinear", align_corners=True)
        res = res * (h0 * w0) / (h1 * w1)
        out[k] = torch.cat([res.reshape(wt.shape[0], -1).to(wt.dtype), wt[:, c * h0 * w0:]], dim=1)
        log.info("init: %s resampled from a %dx%d to a %dx%d feature map (input %dx%d)", k, h0, w0, h1, w1,
                 cfg.data.height_px, cfg.data.width_px)
    return out


def _widen_for_context(old: dict, new: dict) -> dict:
    """A checkpoint of an image-only model made to fit a model with a context input: the action
    head's first layer gets zero weights for the extra inputs, so the fine-tuning starts from the
    old model's outputs exactly. Any other shape difference is left for load_state_dict to refuse."""
    out = dict(old)
    for k, v in new.items():
        w = old.get(k)
        if (w is not None and k.endswith("action_head.0.weight") and w.ndim == 2 and v.ndim == 2
                and w.shape[0] == v.shape[0] and w.shape[1] < v.shape[1]):
            pad = torch.zeros(w.shape[0], v.shape[1] - w.shape[1], dtype=w.dtype)
            out[k] = torch.cat([w, pad], dim=1)
            log.info("init: %s widened from %d to %d inputs (context, zero weights)", k, w.shape[1], v.shape[1])
    return out


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def train(method: str, data, cfg: Config, runs_dir: str | Path, run_name: str | None = None,
          init: str | Path | None = None) -> Path:
    """Train ``method`` on the demonstrations; returns the run directory (with ``best.pt``).

    ``data``: a :class:`Prepared`, or what :func:`prepare_data` takes (one root or several, with
    ``@K`` weights). ``init``: a ``best.pt`` (or run directory) of an earlier run of the same
    method and model config to fine-tune from."""
    if method not in METHODS:
        raise TrainError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    cfg.validate()
    if init is None and (cfg.train.anchor_successes or cfg.train.freeze_trunk):
        raise TrainError("train.anchor_successes and train.freeze_trunk are for fine-tunes: give --init")
    init_ck, init_path = load_init_checkpoint(init, method, cfg) if init is not None else (None, None)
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
                          "roots": p.roots, "validation": p.ds.report.summary()},
              "init": ({"path": str(init_path.resolve()), "sha256": _sha256_file(init_path)}
                       if init_path is not None else None),
              "split": {"train_episodes": p.train_episodes, "val_episodes": p.val_episodes,
                        "train_samples": len(p.train), "val_samples": len(p.val)},
              "torch": torch.__version__}
    (run_dir / "config.json").write_text(json.dumps(record, indent=2))

    torch.manual_seed(cfg.train.seed)
    model = build_run_model(method, cfg, init_ck)
    if cfg.train.channels_last:
        model = model.to(memory_format=torch.channels_last)
    rows: list[dict] = []
    t0 = time.perf_counter()
    summary: dict = {"method": method, "init": record["init"]}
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
    if "gaze_stage" in summary:
        summary["gaze_stage"].pop("_full_val", None)
    full = summary["best"].pop("_full_val", None)
    if full is not None:
        final_val = full  # the best epoch's weights, already evaluated on the whole split
    else:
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


__all__ = ["train", "prepare_data", "evaluate", "load_run_model", "load_init_checkpoint", "build_run_model",
           "lr_at", "effective_epochs", "steps_per_epoch", "max_steps", "Prepared", "MethodLoss", "TrainError",
           "has_gaze_output"]
