#!/usr/bin/env bash
# Regenerate every shipped model from a demonstration dataset:
#   training/regenerate_models.sh DATASET_DIR [extra gril_train options, e.g. --set train.epochs=5]
# Trains GRIL, BC, AGIL and BC+CGL with configs/default.toml, exports ONNX (opset 17, the pilot's
# contract), quantizes to int8 (QDQ, calibrated on dataset frames) and writes into models/:
# gril_int8.onnx, gril_fp32.onnx, bc_int8.onnx, agil_int8.onnx, cgl_int8.onnx, MODELS.md, models.json.
# Run directories (metrics.csv, loss_curves.png, checkpoints, float ONNX) go to training/runs/.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
if [[ $# -lt 1 ]]; then
    echo "usage: $0 DATASET_DIR [--config FILE] [--set section.key=value ...]" >&2
    exit 2
fi
data="$1"
shift
"$here/setup_venv.sh"
exec "$here/.venv/bin/python" -m gril_train regenerate --data "$data" --models "$here/../models" "$@"
