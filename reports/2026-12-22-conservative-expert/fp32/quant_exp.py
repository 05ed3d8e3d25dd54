"""Per-tensor vs per-channel int8 of the shipped GRIL fp32: int8-float error on frames (onnxruntime)."""
import json, sys
from pathlib import Path
import numpy as np
from gril_train.config import QuantConfig
from gril_train.quantize import quantize_model, compare_int8_float
from gril_train.onnx_import import calibration_images
from gril_train.export import probe_contexts

# Usage (from the repository root): training/.venv/bin/python quant_exp.py FP32 OUT_DIR CALIB_DATA COMPARE_DATA [INT8]
fp32, out, calib_root, cmp_root = sys.argv[1], Path(sys.argv[2]), sys.argv[3], sys.argv[4]
out.mkdir(parents=True, exist_ok=True)
calib = calibration_images([calib_root], 300, 96, 96, seed=7)
test = calibration_images([cmp_root], 500, 96, 96, seed=11)
import onnx
m=onnx.load(fp32)
dim=[int(i.type.tensor_type.shape.dim[-1].dim_value) for i in m.graph.input if i.name=='context']
ctx = probe_contexts(len(test), dim[0] if dim else 0)
res = {}
for name, qc in [("pt", QuantConfig(per_channel=False)), ("pc", QuantConfig(per_channel=True))]:
    p = quantize_model(fp32, out / f"gril_int8_{name}.onnx", calib, qc)
    res[name] = compare_int8_float(fp32, p, test, contexts=ctx)
res["shipped"] = compare_int8_float(fp32, sys.argv[5] if len(sys.argv) > 5 else "models/gril_int8.onnx", test, contexts=ctx)
print(json.dumps(res, indent=1))
(out / "compare.json").write_text(json.dumps(res, indent=1))
