"""A float ONNX model of this pipeline back into a ``best.pt`` that ``--init`` can fine-tune.

The shipped models are in git (``models/*_fp32.onnx``); the training checkpoints that made them
are not. Fine-tuning a shipped model (the next DAgger round of the shipped GRIL, say) needs its
weights as a PyTorch state_dict, and the ONNX file holds all of them, with one twist: the exporter
folds each BatchNorm into the convolution before it (``W' = W * g / sqrt(v + eps)``,
``b' = beta - m * g / sqrt(v + eps)``). The import reverses that exactly:

1. the model is rebuilt from the ONNX file's own ``gril.train_config``;
2. each ONNX ``Conv`` is matched to the network's ``Conv2d`` modules in the order the forward pass
   calls them (shapes checked); the conv takes ``W'``, and its BatchNorm is set so that it adds
   ``b'`` in eval mode;
3. the BatchNorm statistics are then recalibrated on real frames: each BN gets the mean ``m`` and
   variance ``v`` of its input as running statistics and ``g = sqrt(v + eps)``, ``beta = b' + m``.
   Eval mode stays exactly the ONNX function, and in train mode (fine-tuning) the batch statistics
   are close to the running ones, so the first training steps start from the shipped model's
   outputs rather than from a renormalized network;
4. the heads' ``Gemm`` weights load by name.

Both steps are checked against onnxruntime on the calibration frames (eval mode, context probes
included); a mismatch refuses with the error, so a ``best.pt`` written here computes what the ONNX
file computes.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper

from .config import Config, config_from_dict
from .data import DatasetError, decode_frame, load_dataset
from .export import ort_outputs, probe_contexts, torch_outputs
from .models import build_model
from .pipeline import sha256_file

log = logging.getLogger(__name__)


class ImportError_(ValueError):
    """The ONNX file is not a float model of this pipeline that can be imported."""


def _conv_call_order(model: torch.nn.Module, cfg: Config, ctx_dim: int) -> list[str]:
    """Names of the Conv2d modules in the order one forward pass calls them."""
    order: list[str] = []
    hooks = []
    for name, mod in model.named_modules():
        if isinstance(mod, torch.nn.ConvTranspose2d):
            raise ImportError_("models with transposed convolutions (AGIL) cannot be imported")
        if isinstance(mod, torch.nn.Conv2d):
            hooks.append(mod.register_forward_hook(lambda m, i, o, n=name: order.append(n)))
    try:
        with torch.no_grad():
            x = torch.zeros(1, 3, cfg.data.height_px, cfg.data.width_px)
            model.eval()(x, torch.zeros(1, ctx_dim) if ctx_dim else None)
    finally:
        for h in hooks:
            h.remove()
    return order


def _bn_after(modules: dict[str, torch.nn.Module], conv_name: str) -> torch.nn.BatchNorm2d | None:
    """The BatchNorm that follows ``conv_name`` in its Sequential (``a.b.3`` -> ``a.b.4``)."""
    parent, _, idx = conv_name.rpartition(".")
    if not idx.isdigit():
        return None
    bn = modules.get(f"{parent}.{int(idx) + 1}" if parent else str(int(idx) + 1))
    return bn if isinstance(bn, torch.nn.BatchNorm2d) else None


def calibration_paths(roots: list[str | Path], n: int, seed: int = 0,
                      weights: list[int] | None = None) -> list[Path]:
    """``n`` frame paths drawn (seeded, without replacement) from the datasets under ``roots``.

    With ``weights`` (one per root, e.g. the ``DIR@K`` of a fine-tune's aggregate) a root's frames
    are drawn ``K`` times as often as a weight-1 root's, so the BatchNorm statistics match the
    batches that the fine-tune will normalize with; all 1 (or None): uniform over frames (the draw
    of every import before weights existed)."""
    if weights is not None and (len(weights) != len(roots) or any(w < 1 for w in weights)):
        raise DatasetError(f"calibration weights {weights}: one integer >= 1 per root")
    paths: list[Path] = []
    frame_w: list[float] = []
    for k, r in enumerate(roots):
        ds = load_dataset(r)
        for ep in ds.episodes:
            paths.extend(ep.frames)
            frame_w.extend([float(weights[k]) if weights else 1.0] * len(ep.frames))
    if not paths:
        raise DatasetError("no frames for the BatchNorm calibration")
    rng = np.random.default_rng(seed)
    probs = None
    if weights is not None and any(w != 1 for w in weights):
        w = np.asarray(frame_w)
        probs = w / w.sum()
    pick = rng.choice(len(paths), size=min(n, len(paths)), replace=False, p=probs)
    return [paths[i] for i in sorted(pick)]


def calibration_images(roots: list[str | Path], n: int, height_px: int, width_px: int, seed: int = 0,
                       weights: list[int] | None = None) -> np.ndarray:
    """The frames of :func:`calibration_paths` decoded at the training size, uint8 [n, H, W, 3]."""
    return np.stack([decode_frame(p, height_px, width_px) for p in calibration_paths(roots, n, seed, weights)])


def _max_diff(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> float:
    return max(float(np.abs(a[k] - b[k]).max()) for k in a if k in b)


def import_onnx(onnx_path: str | Path, data_roots: list[str | Path], out_dir: str | Path,
                calib_frames: int = 1024, tol: float = 2e-4, seed: int = 0,
                weights: list[int] | None = None) -> Path:
    """Writes ``out_dir/best.pt`` (method, state_dict, config, imported_from) from a float ONNX
    model of this pipeline; returns its path."""
    onnx_path = Path(onnx_path)
    try:
        m = onnx.load(str(onnx_path))
    except Exception as e:  # noqa: BLE001 - onnx raises several types for a bad file
        raise ImportError_(f"{onnx_path}: cannot read ONNX: {e}") from e
    meta = {p.key: p.value for p in m.metadata_props}
    if meta.get("gril.quantization", "none") != "none":
        raise ImportError_(f"{onnx_path}: gril.quantization is {meta['gril.quantization']!r}; import the float model")
    for k in ("gril.method", "gril.train_config"):
        if k not in meta:
            raise ImportError_(f"{onnx_path}: metadata {k} missing: not a model of this pipeline")
    method = meta["gril.method"]
    raw = json.loads(meta["gril.train_config"])
    cfg = config_from_dict(raw)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, pretrained_path=""))
    model = build_model(method, cfg)
    ctx_dim = int(getattr(model, "ctx_dim", 0))
    modules = dict(model.named_modules())
    inits = {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}
    convs = [n for n in m.graph.node if n.op_type == "Conv"]
    order = _conv_call_order(model, cfg, ctx_dim)
    if len(convs) != len(order):
        raise ImportError_(f"{onnx_path}: {len(convs)} Conv nodes, the {method} model has {len(order)} convolutions")
    with torch.no_grad():
        bns: list[tuple[torch.nn.BatchNorm2d, torch.Tensor]] = []
        for node, name in zip(convs, order):
            conv = modules[name]
            w = inits.get(node.input[1])
            if w is None or tuple(w.shape) != tuple(conv.weight.shape):
                raise ImportError_(f"{onnx_path}: Conv {node.name or node.output[0]} weight "
                                   f"{None if w is None else w.shape} does not fit {name} {tuple(conv.weight.shape)}")
            conv.weight.copy_(torch.from_numpy(np.array(w)))
            b = torch.from_numpy(np.array(inits[node.input[2]])) if len(node.input) > 2 and node.input[2] else torch.zeros(w.shape[0])
            bn = _bn_after(modules, name)
            if conv.bias is not None:
                conv.bias.copy_(b)
            elif bn is not None:
                bn.running_mean.zero_()
                bn.running_var.fill_(1.0)
                bn.weight.fill_(float(np.sqrt(1.0 + bn.eps)))
                bn.bias.copy_(b)
                bns.append((bn, b))
            else:
                raise ImportError_(f"{onnx_path}: {name} has neither a bias nor a BatchNorm for the Conv's bias")
        sd = model.state_dict()
        for name, arr in inits.items():
            key = name.removeprefix("model.")
            if key in sd and not key.startswith("trunk.") and not key.endswith((".mean", ".std")):
                if tuple(sd[key].shape) != tuple(arr.shape):
                    raise ImportError_(f"{onnx_path}: {name} has shape {arr.shape}, the model {tuple(sd[key].shape)}")
                sd[key].copy_(torch.from_numpy(np.array(arr)))
        for head in ("action_head", "gaze_head"):
            for k in sd:
                if k.startswith(head) and f"model.{k}" not in inits:
                    raise ImportError_(f"{onnx_path}: initializer model.{k} missing")
    images = calibration_images(data_roots, calib_frames, cfg.data.height_px, cfg.data.width_px, seed, weights)
    probe = images[: min(64, len(images))]
    want = ort_outputs(onnx_path, probe)
    d0 = _max_diff(torch_outputs(model, method, probe), want)
    if d0 > tol:
        raise ImportError_(f"{onnx_path}: imported weights differ from onnxruntime by {d0:.2e} (> {tol:.0e})")
    # Recalibrate the BatchNorm statistics on the frames (eval mode: every BN input is exactly the
    # ONNX graph's conv output).
    sums: dict[int, list] = {}
    hooks = []
    for i, (bn, _) in enumerate(bns):
        def hook(mod, inp, out, i=i):
            x = inp[0].double()
            s = sums.setdefault(i, [0.0, 0.0, 0])
            s[0] = s[0] + x.sum(dim=(0, 2, 3))
            s[1] = s[1] + (x * x).sum(dim=(0, 2, 3))
            s[2] += x.shape[0] * x.shape[2] * x.shape[3]
        hooks.append(bn.register_forward_hook(hook))
    model.eval()
    ctx = probe_contexts(len(images), ctx_dim)
    with torch.no_grad():
        for a in range(0, len(images), 64):
            x = torch.from_numpy(images[a:a + 64]).permute(0, 3, 1, 2).float() / 255.0
            c = torch.from_numpy(ctx[a:a + 64]) if ctx is not None else None
            model(x, c)
    for h in hooks:
        h.remove()
    with torch.no_grad():
        for i, (bn, b) in enumerate(bns):
            s0, s1, n = sums[i]
            mean = s0 / n
            var = (s1 / n - mean * mean).clamp(min=0.0)
            bn.running_mean.copy_(mean.float())
            bn.running_var.copy_(var.float())
            bn.weight.copy_(torch.sqrt(var + bn.eps).float())
            bn.bias.copy_((b.double() + mean).float())
    d1 = _max_diff(torch_outputs(model, method, probe), want)
    if d1 > tol:
        raise ImportError_(f"{onnx_path}: after the BatchNorm calibration the model differs from onnxruntime "
                           f"by {d1:.2e} (> {tol:.0e})")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / "best.pt"
    torch.save({"method": method, "state_dict": model.state_dict(), "config": cfg.to_dict(),
                "imported_from": {"path": str(onnx_path.resolve()), "sha256": sha256_file(onnx_path),
                                  "calibration_frames": int(len(images)), "max_abs_diff": d1,
                                  "calibration_data": [f"{r}@{w}" for r, w in
                                                       zip(data_roots, weights or [1] * len(data_roots))]}}, path)
    log.info("imported %s (%s, %d convs, %d BatchNorms recalibrated on %d frames; max |torch - ort| %.1e) -> %s",
             onnx_path, method, len(order), len(bns), len(images), d1, path)
    return path
