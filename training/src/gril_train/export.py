"""ONNX export with the pilot's model contract (docs/architecture.md "Model (ONNX)").

Input ``image``: uint8 NHWC [1, H, W, 3] RGB; the graph casts, scales to [0, 1], transposes to
NCHW and normalizes. Outputs ``action`` float32 [1, 4] (roll, pitch, yaw_rate, throttle) and, for
GRIL and AGIL, ``gaze`` float32 [1, 2] (x col, y row in [0, 1]). metadata_props carry the method,
action order, input description, quantization, dataset identity and the training config.

A model trained with a context (``model.context = "turn_memory"``) has a second input ``context``
float32 [1, 1] and declares it in ``gril.context`` (the kind) and ``gril.context_threshold``; the
pilot feeds it from its own last outputs (src/policy/context.rs). Image-only models have neither.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch

from .config import Config
from .data import ACTION_ORDER
from .models import context_dim, has_gaze_output

#: Name of the optional context input.
CONTEXT_INPUT = "context"


def model_context_dim(model: torch.nn.Module) -> int:
    """Context width of a built model (0 = image only)."""
    inner = model.policy if hasattr(model, "policy") else model
    return int(getattr(inner, "ctx_dim", 0))


def probe_contexts(n: int, dim: int) -> np.ndarray | None:
    """Context values for comparisons and calibration: the three turn-memory values in turn
    (-1, 0, +1, ...), so every path is checked with the memory set both ways and clear."""
    if dim == 0:
        return None
    k = np.arange(n)
    cols = [np.array([-1.0, 0.0, 1.0], np.float32)[k % 3],       # turn memory
            np.array([0.0, 0.5, 1.0, 0.25], np.float32)[k % 4],   # forward speed / 4 m/s
            np.array([-0.25, 0.0, 0.25], np.float32)[(k // 3) % 3]]  # rightward / 4 m/s
    return np.stack(cols[:dim], axis=1).astype(np.float32)


class ContractWrapper(torch.nn.Module):
    def __init__(self, model: torch.nn.Module, with_gaze: bool) -> None:
        super().__init__()
        self.model = model
        self.with_gaze = with_gaze

    def forward(self, image: torch.Tensor, context: torch.Tensor | None = None):
        x = image.to(torch.float32).permute(0, 3, 1, 2) * (1.0 / 255.0)
        out = self.model(x, context)
        if self.with_gaze:
            return out["action"], out["gaze"]
        return out["action"]


def input_tag(cfg: Config) -> str:
    return f"rgb8_nhwc_{cfg.data.height_px}x{cfg.data.width_px}"


def contract_metadata(method: str, cfg: Config, dataset_id: str, dataset_sha256: str,
                      quantization: str = "none") -> dict[str, str]:
    meta = {
        "gril.method": method,
        "gril.action_order": ACTION_ORDER,
        "gril.input": input_tag(cfg),
        "gril.quantization": quantization,
        "gril.dataset": f"{dataset_id} sha256:{dataset_sha256}",
        "gril.train_config": cfg.to_json(),
    }
    if cfg.model.context:
        meta["gril.context"] = cfg.model.context
        meta["gril.context_threshold"] = repr(float(cfg.model.context_threshold))
    return meta


def set_metadata(model: onnx.ModelProto, meta: dict[str, str]) -> None:
    keep = [p for p in model.metadata_props if p.key not in meta]
    del model.metadata_props[:]
    for p in keep:
        model.metadata_props.append(p)
    for k, v in meta.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=k, value=v))


def get_metadata(model: onnx.ModelProto) -> dict[str, str]:
    return {p.key: p.value for p in model.metadata_props}


def export_onnx(model: torch.nn.Module, method: str, cfg: Config, dataset_id: str, dataset_sha256: str,
                path: str | Path) -> Path:
    """Export ``model`` (eval mode) to a single self-contained ONNX file with the contract."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval().to(memory_format=torch.contiguous_format)
    with_gaze = has_gaze_output(method)
    wrapper = ContractWrapper(model, with_gaze).eval()
    dummy = torch.zeros(1, cfg.data.height_px, cfg.data.width_px, 3, dtype=torch.uint8)
    outputs = ["action", "gaze"] if with_gaze else ["action"]
    cdim = context_dim(cfg)
    if cdim != model_context_dim(model):
        raise ValueError(f"model.context {cfg.model.context!r} does not match the model's context width "
                         f"{model_context_dim(model)}")
    args = (dummy,) if cdim == 0 else (dummy, torch.zeros(1, cdim, dtype=torch.float32))
    names = ["image"] if cdim == 0 else ["image", CONTEXT_INPUT]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(wrapper, args, str(path), input_names=names, output_names=outputs,
                          opset_version=cfg.export.opset, dynamo=False, do_constant_folding=True)
    m = onnx.load(str(path))
    set_metadata(m, contract_metadata(method, cfg, dataset_id, dataset_sha256, "none"))
    onnx.checker.check_model(m)
    onnx.save(m, str(path))
    return path


def torch_outputs(model: torch.nn.Module, method: str, images: np.ndarray,
                  contexts: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """PyTorch reference outputs for uint8 [n, H, W, 3] images through the same wrapper
    (``contexts`` [n, d] for a context model; default :func:`probe_contexts`)."""
    wrapper = ContractWrapper(model.eval(), has_gaze_output(method)).eval()
    cdim = model_context_dim(model)
    if contexts is None:
        contexts = probe_contexts(len(images), cdim)
    acts, gazes = [], []
    with torch.no_grad():
        for i in range(len(images)):
            ctx = None if cdim == 0 else torch.from_numpy(np.ascontiguousarray(contexts[i:i + 1, :cdim]))
            out = wrapper(torch.from_numpy(np.ascontiguousarray(images[i:i + 1])), ctx)
            if isinstance(out, tuple):
                acts.append(out[0].numpy())
                gazes.append(out[1].numpy())
            else:
                acts.append(out.numpy())
    res = {"action": np.concatenate(acts)}
    if gazes:
        res["gaze"] = np.concatenate(gazes)
    return res


def ort_session(path: str | Path, threads: int = 2):
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.log_severity_level = 3
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def session_context_dim(sess) -> int:
    """Width of an onnxruntime session's ``context`` input (0 = none)."""
    for i in sess.get_inputs():
        if i.name == CONTEXT_INPUT:
            return int(i.shape[-1])
    return 0


def ort_outputs(path_or_sess, images: np.ndarray, contexts: np.ndarray | None = None) -> dict[str, np.ndarray]:
    sess = ort_session(path_or_sess) if isinstance(path_or_sess, (str, Path)) else path_or_sess
    names = [o.name for o in sess.get_outputs()]
    cdim = session_context_dim(sess)
    if cdim and contexts is None:
        contexts = probe_contexts(len(images), cdim)
    res: dict[str, list] = {n: [] for n in names}
    for i in range(len(images)):
        feed = {"image": np.ascontiguousarray(images[i:i + 1])}
        if cdim:
            feed[CONTEXT_INPUT] = np.ascontiguousarray(contexts[i:i + 1, :cdim], dtype=np.float32)
        outs = sess.run(names, feed)
        for n, o in zip(names, outs):
            res[n].append(o)
    return {n: np.concatenate(v) for n, v in res.items()}


def compare_torch_onnx(model: torch.nn.Module, method: str, path: str | Path, images: np.ndarray) -> dict[str, float]:
    """Max abs difference per output between PyTorch and onnxruntime on ``images``."""
    ref = torch_outputs(model, method, images)
    got = ort_outputs(path, images)
    return {f"max_abs_diff_{k}": float(np.max(np.abs(ref[k] - got[k]))) for k in ref}


def check_contract(path: str | Path, method: str, quantization: str | None = None) -> dict[str, str]:
    """Raise ValueError unless the file matches the model contract; returns its metadata."""
    m = onnx.load(str(path))
    meta = get_metadata(m)
    errs = []
    for k in ("gril.method", "gril.action_order", "gril.input", "gril.quantization", "gril.dataset",
              "gril.train_config"):
        if k not in meta:
            errs.append(f"metadata {k} missing")
    if meta.get("gril.method") != method:
        errs.append(f"gril.method {meta.get('gril.method')!r} != {method!r}")
    if meta.get("gril.action_order") != ACTION_ORDER:
        errs.append("gril.action_order wrong")
    if quantization is not None and meta.get("gril.quantization") != quantization:
        errs.append(f"gril.quantization {meta.get('gril.quantization')!r} != {quantization!r}")
    try:
        json.loads(meta.get("gril.train_config", ""))
    except json.JSONDecodeError:
        errs.append("gril.train_config is not JSON")
    sess = ort_session(path)
    ins = sess.get_inputs()
    ctx_kind = meta.get("gril.context", "")
    if ctx_kind:
        from .config import CONTEXT_KINDS, CONTEXT_WIDTHS
        if ctx_kind not in CONTEXT_KINDS:
            errs.append(f"gril.context {ctx_kind!r} is not one of {CONTEXT_KINDS[1:]}")
        try:
            thr = float(meta.get("gril.context_threshold", ""))
            if not 0.0 < thr < 1.0:
                errs.append(f"gril.context_threshold {thr} not in (0, 1)")
        except ValueError:
            errs.append("gril.context_threshold missing or not a number")
        width = CONTEXT_WIDTHS.get(ctx_kind, 1)
        ctx_in = [i for i in ins if i.name == CONTEXT_INPUT]
        if len(ctx_in) != 1 or ctx_in[0].type != "tensor(float)" or list(ctx_in[0].shape) != [1, width]:
            errs.append(f"gril.context is set but the model has no `context` float32 [1, {width}] input: "
                        f"{[(i.name, i.type, i.shape) for i in ins]}")
        ins = [i for i in ins if i.name != CONTEXT_INPUT]
    if len(ins) != 1 or ins[0].name != "image" or ins[0].type != "tensor(uint8)":
        errs.append(f"inputs {[(i.name, i.type) for i in ins]} != [image uint8]" +
                    ("" if ctx_kind else " (a `context` input needs gril.context)"))
    else:
        shp = ins[0].shape
        tag = meta.get("gril.input", "")
        if len(shp) != 4 or shp[0] != 1 or shp[3] != 3 or tag != f"rgb8_nhwc_{shp[1]}x{shp[2]}":
            errs.append(f"input shape {shp} does not match gril.input {tag!r}")
    want = [("action", [1, 4])] + ([("gaze", [1, 2])] if has_gaze_output(method) else [])
    got = [(o.name, list(o.shape)) for o in sess.get_outputs()]
    if got != want or any(o.type != "tensor(float)" for o in sess.get_outputs()):
        errs.append(f"outputs {got} != {want} float32")
    if errs:
        raise ValueError(f"{path}: model contract violated: " + "; ".join(errs))
    return meta
