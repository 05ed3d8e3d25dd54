"""Weight blending (model soups, WiSE-FT; issue 14): a weighted average of the weights of several
checkpoints of one method and model configuration, exported and quantized like a trained model.

Fine-tunes that start from the same weights stay in one basin of the loss, so their average is a
model too (Wortsman et al. 2022, "Model soups"; "Robust fine-tuning of zero-shot models", the
interpolation between the initial and the fine-tuned weights). Here the members are DAgger
fine-tunes and the weights they started from. Floating-point tensors (parameters and BatchNorm
statistics) are averaged with the given weights; integer buffers come from the first member.
With ``bn_frames`` > 0 the BatchNorm statistics are then recomputed on that many training frames
(the averaged weights' own activations), as an average of statistics need not match them.

The run directory holds ``config.json`` (members, their sha256 and weights), ``best.pt`` and
``summary.json`` (validation of the blend), so ``--init`` can fine-tune from it.
"""

from __future__ import annotations

import copy
import json
import logging
import time
from pathlib import Path

import numpy as np
import torch

from .config import METHODS, Config, config_from_dict
from .models import build_model
from .train import TrainError, _sha256_file, batch_tensors, evaluate, prepare_data

log = logging.getLogger(__name__)


def parse_member(spec: str) -> tuple[Path, float]:
    """``PATH`` or ``PATH@W`` (W > 0, default 1)."""
    path, sep, w = spec.rpartition("@")
    if not sep:
        return Path(spec), 1.0
    try:
        weight = float(w)
    except ValueError:
        raise TrainError(f"blend member {spec!r}: weight {w!r} is not a number") from None
    if not (weight > 0 and np.isfinite(weight)):
        raise TrainError(f"blend member {spec!r}: weight must be > 0")
    return Path(path), weight


def _load(path: Path) -> dict:
    p = path / "best.pt" if path.is_dir() else path
    if not p.is_file():
        raise FileNotFoundError(f"blend member {p} does not exist")
    ck = torch.load(p, map_location="cpu", weights_only=True)
    if not isinstance(ck, dict) or not {"method", "state_dict", "config"} <= set(ck):
        raise TrainError(f"blend member {p} is not a gril_train best.pt (method, state_dict, config)")
    ck["_path"] = p
    return ck


def average_states(states: list[dict], weights: list[float]) -> dict:
    """The weighted average of state dicts with the same keys and shapes (integer buffers: the first's)."""
    if not states or len(states) != len(weights):
        raise TrainError("blend needs at least one member and one weight per member")
    keys = list(states[0])
    for i, s in enumerate(states[1:], 1):
        if list(s) != keys:
            raise TrainError(f"blend member {i} has other tensors than member 0 (another model configuration)")
        for k in keys:
            if s[k].shape != states[0][k].shape:
                raise TrainError(f"blend member {i}: {k} has shape {tuple(s[k].shape)}, member 0 "
                                 f"{tuple(states[0][k].shape)}")
    total = float(sum(weights))
    out = {}
    for k in keys:
        t0 = states[0][k]
        if t0.is_floating_point():
            acc = torch.zeros_like(t0, dtype=torch.float64)
            for s, w in zip(states, weights):
                acc += s[k].to(torch.float64) * (w / total)
            out[k] = acc.to(t0.dtype)
        else:
            out[k] = t0.clone()
    return out


@torch.no_grad()
def recalibrate_bn(model: torch.nn.Module, p, n_frames: int, seed: int, channels_last: bool) -> int:
    """BatchNorm running statistics recomputed (cumulative average) on ``n_frames`` training
    frames drawn with ``seed``; returns the frames used."""
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    n = min(n_frames, len(p.train))
    if not bns or n == 0:
        return 0
    saved = [bn.momentum for bn in bns]
    for bn in bns:
        bn.reset_running_stats()
        bn.momentum = None  # cumulative moving average: every batch counts equally
    model.train()
    idx = np.random.default_rng(seed).choice(len(p.train), n, replace=False)
    for i in range(0, n, 64):
        b = batch_tensors(p, p.train, idx[i:i + 64], channels_last)
        model(b["x"], b.get("ctx"))
    for bn, m in zip(bns, saved):
        bn.momentum = m
    model.eval()
    return n


def blend(method: str, members: list[str], data, out_dir: str | Path, runs_dir: str | Path,
          run_name: str | None = None, bn_frames: int = 0, cfg: Config | None = None) -> dict:
    """Average ``members`` (``PATH[@W]``: best.pt files or run directories), validate, export and
    quantize into ``out_dir`` like ``build``; returns the record. The network (``model`` and the
    input size) is the members'; everything else (data reading, validation, quantization) comes
    from ``cfg`` (default: member 0's)."""
    from .pipeline import build_method, refuse_shipped_out
    if method not in METHODS:
        raise TrainError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    if bn_frames < 0:
        raise TrainError("blend: bn_frames >= 0")
    out_dir = Path(out_dir)
    refuse_shipped_out(out_dir, "blend", "give another --out")
    specs = [parse_member(m) for m in members]
    cks = [_load(path) for path, _ in specs]
    for ck in cks:
        if ck["method"] != method:
            raise TrainError(f"blend member {ck['_path']} is a {ck['method']} checkpoint, not {method}")
    net = config_from_dict(cks[0]["config"])
    for ck in cks[1:]:
        other = config_from_dict(ck["config"])
        for section, fields in (("data", ("height_px", "width_px")), ("model", tuple(vars(net.model)))):
            a, b = getattr(net, section), getattr(other, section)
            for field in fields:
                if field != "pretrained_path" and getattr(a, field) != getattr(b, field):
                    raise TrainError(f"blend member {ck['_path']}: {section}.{field} is {getattr(b, field)!r}, "
                                     f"member 0 has {getattr(a, field)!r}")
    if cfg is None:
        cfg = net
    else:
        cfg = copy.deepcopy(cfg)
        cfg.model = copy.deepcopy(net.model)
        cfg.data.height_px, cfg.data.width_px = net.data.height_px, net.data.width_px
    cfg.model.pretrained_path = ""
    cfg.validate()
    t0 = time.perf_counter()
    torch.set_num_threads(cfg.train.threads)
    p = prepare_data(data, cfg)
    model = build_model(method, cfg)
    model.load_state_dict(average_states([ck["state_dict"] for ck in cks], [w for _, w in specs]))
    used = recalibrate_bn(model, p, bn_frames, cfg.train.seed, cfg.train.channels_last) if bn_frames else 0
    model.eval()
    run_dir = Path(runs_dir) / (run_name or f"{method}_blend_{time.strftime('%Y%m%d_%H%M%S')}")
    run_dir.mkdir(parents=True, exist_ok=True)
    member_recs = [{"path": str(ck["_path"].resolve()), "sha256": _sha256_file(ck["_path"]), "weight": w}
                   for ck, (_, w) in zip(cks, specs)]
    init = {"blend": member_recs, "bn_recalibration_frames": used}
    record = {"method": method, "config": cfg.to_dict(), "effective_epochs": 0,
              "dataset": {"id": p.ds.dataset_id, "sha256": p.ds.sha256, "root": str(p.ds.root),
                          "roots": p.roots, "validation": p.ds.report.summary()},
              "init": init,
              "split": {"train_episodes": p.train_episodes, "val_episodes": p.val_episodes,
                        "train_samples": len(p.train), "val_samples": len(p.val)},
              "torch": torch.__version__}
    (run_dir / "config.json").write_text(json.dumps(record, indent=2))
    val = evaluate(model, method, p, p.val, cfg, method, 0) if len(p.val) else {}
    torch.save({"method": method, "state_dict": model.state_dict(), "config": cfg.to_dict()}, run_dir / "best.pt")
    summary = {"method": method, "init": init, "best": {"epoch": None}, "train_time_s": round(time.perf_counter() - t0, 1),
               "train_samples": len(p.train), "epochs": 0, "val": val}
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    log.info("%s: blend of %d members (weights %s), BN recalibrated on %d frames, val %s", method, len(cks),
             [w for _, w in specs], used, val.get("loss"))
    out_dir.mkdir(parents=True, exist_ok=True)
    rec = build_method(method, p, cfg, Path(runs_dir), out_dir, ship_fp32=True, trained_run_dir=run_dir)
    (out_dir / f"{method}.json").write_text(json.dumps(rec, indent=2))
    return rec
