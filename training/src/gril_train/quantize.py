"""int8 static quantization (onnxruntime.quantization, QDQ format) calibrated on real frames.

The recipe is configurable (``[quant]`` in the config): per-channel weights or not, which op
types are quantized, whether depthwise convolutions stay in float, calibration method, and the
activation/weight integer types. metadata_props of the float model are carried over, with
``gril.quantization = int8`` and the recipe recorded in ``gril.quant_config``.

Recipe for the pilot's tract runtime (issue 7, measured in tools/bench_compare.sh):

- QDQ format, uint8 activations (asymmetric), int8 symmetric weights, MinMax calibration on
  real frames, batch 1.
- ``Clip`` and ``Relu`` are always added to the quantized op types when ``Conv`` is: onnxruntime
  then *removes* MobileNetV2's ReLU6 and folds it into the conv's output range (a u8 output with
  zero point 0 saturates at 0 and at the top of the calibrated range). Without this every conv
  output is quantized twice (Conv -> Q -> DQ -> Clip -> Q -> DQ), which also cost onnxruntime
  ~30% at 96x96.
- ``per_channel = false`` (per-tensor weights) for tract: gril_pilot's int8 rewrite
  (src/int8) then gets a scalar requantization scale that tract fuses into its int8 matmul
  epilogue; with per-channel weights tract runs the per-channel rescale, clamp and cast as
  four separate passes over i32 tensors (slower than float). Accuracy cost: see
  tools/bench_compare.sh's int8-vs-float error.
- ``exclude_depthwise = false``: depthwise convolutions are quantized too; the pilot runs them
  with its own int8 depthwise kernel, which saves the dequantize/quantize of the largest
  tensors.
"""


from __future__ import annotations

import dataclasses
import json
import tempfile
from pathlib import Path

import numpy as np
import onnx
from onnxruntime.quantization import CalibrationDataReader

from .config import QuantConfig
from .export import CONTEXT_INPUT, get_metadata, ort_outputs, probe_contexts, set_metadata

#: Activations that onnxruntime's QDQ quantizer removes (folds into the producer's output
#: range) when they are in the quantized op types.
REMOVABLE_ACTIVATIONS = ("Clip", "Relu")


class QuantError(RuntimeError):
    """Quantization failed or its inputs are unusable."""


class _FrameReader(CalibrationDataReader):
    """CalibrationDataReader over uint8 [n, H, W, 3] frames, one at a time (batch 1 like the contract)."""

    def __init__(self, frames: np.ndarray, context_dim: int = 0) -> None:
        self.frames = frames
        self.contexts = probe_contexts(len(frames), context_dim)
        self.i = 0

    def get_next(self):
        if self.i >= len(self.frames):
            return None
        x = np.ascontiguousarray(self.frames[self.i:self.i + 1])
        feed = {"image": x}
        if self.contexts is not None:
            feed[CONTEXT_INPUT] = np.ascontiguousarray(self.contexts[self.i:self.i + 1])
        self.i += 1
        return feed

    def rewind(self) -> None:
        self.i = 0


def synthetic_frames(n: int, size: int, seed: int = 0) -> np.ndarray:
    """``n`` forest-like uint8 [n, size, size, 3] RGB frames (seeded) for benchmarks and accuracy
    checks when no rendered or recorded frames are at hand: sky gradient, a horizon at a random
    height, textured ground, tree trunks with canopies, and a yellow "truck" blob."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / max(size - 1, 1)
    out = np.empty((n, size, size, 3), dtype=np.uint8)
    for i in range(n):
        horizon = rng.uniform(0.3, 0.6)
        img = np.zeros((size, size, 3), np.float32)
        sky = np.stack([110 + 60 * yy, 150 + 50 * yy, 230 - 20 * yy], -1)
        ground = np.stack([70 + 30 * yy, 100 + 40 * yy, 40 + 10 * yy], -1)
        img[:] = np.where((yy < horizon)[..., None], sky, ground)
        img += rng.normal(0, 12, img.shape).astype(np.float32) * (yy >= horizon)[..., None]
        for _ in range(rng.integers(3, 9)):
            cx, w = rng.uniform(0, 1), rng.uniform(0.01, 0.06)
            base, top = rng.uniform(horizon, 1.0), rng.uniform(0.05, horizon)
            trunk = (np.abs(xx - cx) < w) & (yy > top) & (yy < base)
            img[trunk] = (70, 50, 30)
            crown = (xx - cx) ** 2 + ((yy - top) * 1.3) ** 2 < (3 * w + 0.03) ** 2
            img[crown] = np.array([30, 90 + rng.uniform(-20, 40), 35])
        bx, by, r = rng.uniform(0.1, 0.9), rng.uniform(horizon, 0.95), rng.uniform(0.03, 0.08)
        img[((xx - bx) ** 2 + (yy - by) ** 2) < r * r] = (230, 200, 20)
        img += rng.normal(0, 4, img.shape).astype(np.float32)
        out[i] = np.clip(img, 0, 255).astype(np.uint8)
    return out


def depthwise_conv_nodes(model: onnx.ModelProto) -> list[str]:
    """Names of Conv nodes with group > 1 (MobileNetV2's depthwise convolutions)."""
    out = []
    for n in model.graph.node:
        if n.op_type == "Conv":
            for a in n.attribute:
                if a.name == "group" and a.i > 1:
                    out.append(n.name)
    return out


def op_types_for(qc: QuantConfig) -> list[str]:
    """The op types handed to quantize_static: the configured ones plus, when convolutions are
    quantized, the removable activations (so ReLU/ReLU6 fold into the conv's quantized output)."""
    ops = list(qc.op_types)
    if "Conv" in ops:
        ops += [a for a in REMOVABLE_ACTIVATIONS if a not in ops]
    return ops


def quantize_model(float_path: str | Path, out_path: str | Path, calib_frames: np.ndarray,
                   qc: QuantConfig) -> Path:
    """Static QDQ int8 quantization of ``float_path`` into ``out_path``, metadata preserved."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if calib_frames.ndim != 4 or calib_frames.dtype != np.uint8 or len(calib_frames) == 0:
        raise QuantError(f"calibration frames must be uint8 [n, H, W, 3], got {calib_frames.dtype} "
                         f"{calib_frames.shape}")
    float_path, out_path = Path(float_path), Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fm = onnx.load(str(float_path))
    meta = get_metadata(fm)
    ctx_dim = 0
    for inp in fm.graph.input:
        if inp.name == CONTEXT_INPUT:
            ctx_dim = int(inp.type.tensor_type.shape.dim[-1].dim_value)
    qtype = {"uint8": QuantType.QUInt8, "int8": QuantType.QInt8}
    method = {"minmax": CalibrationMethod.MinMax, "entropy": CalibrationMethod.Entropy,
              "percentile": CalibrationMethod.Percentile}[qc.calibrate_method]
    with tempfile.TemporaryDirectory() as td:
        pre = Path(td) / "pre.onnx"
        try:
            quant_pre_process(str(float_path), str(pre), skip_symbolic_shape=True)
        except Exception:  # pre-processing is an optimization; quantize the original if it fails
            pre = float_path
        exclude = depthwise_conv_nodes(onnx.load(str(pre))) if qc.exclude_depthwise else []
        quantize_static(str(pre), str(out_path), _FrameReader(calib_frames, ctx_dim), quant_format=QuantFormat.QDQ,
                        op_types_to_quantize=op_types_for(qc), per_channel=qc.per_channel,
                        activation_type=qtype[qc.activation_type], weight_type=qtype[qc.weight_type],
                        nodes_to_exclude=exclude, calibrate_method=method)
    qm = onnx.load(str(out_path))
    meta["gril.quantization"] = "int8"
    meta["gril.quant_config"] = json.dumps(dataclasses.asdict(qc), sort_keys=True, separators=(",", ":"))
    set_metadata(qm, meta)
    onnx.save(qm, str(out_path))
    return out_path


def count_quantized(model_path: str | Path) -> dict[str, int]:
    """Number of QuantizeLinear / DequantizeLinear nodes and of float Conv/Gemm left (for the report)."""
    m = onnx.load(str(model_path))
    ops: dict[str, int] = {}
    for n in m.graph.node:
        ops[n.op_type] = ops.get(n.op_type, 0) + 1
    return ops


def compare_int8_float(float_path: str | Path, int8_path: str | Path, images: np.ndarray,
                       actions: np.ndarray | None = None, contexts: np.ndarray | None = None) -> dict[str, float]:
    """int8-vs-float output error on ``images`` (and action MSE of each against ``actions``);
    ``contexts``: the frames' context values for a context model (ignored by image-only ones)."""
    f = ort_outputs(float_path, images, contexts)
    q = ort_outputs(int8_path, images, contexts)
    res: dict[str, float] = {"frames": float(len(images))}
    for k in f:
        d = np.abs(f[k] - q[k])
        res[f"{k}_max_abs_diff"] = float(d.max())
        res[f"{k}_mean_abs_diff"] = float(d.mean())
    if actions is not None:
        res["float_action_mse"] = float(((f["action"] - actions) ** 2).mean())
        res["int8_action_mse"] = float(((q["action"] - actions) ** 2).mean())
    return res
