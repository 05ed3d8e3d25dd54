#!/usr/bin/env bash
# The full closed-loop evaluation (the paper's Table 1) in one command:
#   bash scripts/evaluate.sh [REPORT_NAME]            (default: <UTC date>-table1)
# 1. the four shipped int8 models (GRIL, BC, AGIL, BC+CGL) and the built-in expert (the ceiling),
#    stationary and moving tasks, 10 evaluation starts x 5 rollouts each, lockstep SITL through
#    the pilot's own code path; trajectory figures and gaze strips;
# 2. the float GRIL model on the stationary task (the cost of int8 in flight), in int8_vs_fp32/;
# 3. the offline per-phase diagnosis on the validation episodes, when the dataset is present
#    (DATA=dir, default data/demos; regenerate it with `gril-sim demos --episodes 270 --seed 2
#    --out data/demos`).
# Every rollout is seeded (world 7, start headings, per-rollout wind); config.json records it all.
# Flight logs stay in the report's flightlogs/ (not committed).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
name="${1:-$(date -u +%F)-table1}"
out="reports/$name"
data="${DATA:-data/demos}"
cargo build --release -p gril-pilot -p gril-sim
bin=target/release/gril-pilot
export RUST_LOG="${RUST_LOG:-warn}"
m=models
"$bin" eval --models "$m/gril_int8.onnx,$m/bc_int8.onnx,$m/agil_int8.onnx,$m/cgl_int8.onnx" --expert \
    --task both --starts 10 --rollouts 5 --out "$out"
"$bin" eval --models "$m/gril_fp32.onnx" --task stationary --starts 10 --rollouts 5 --no-gaze-strips \
    --out "$out/int8_vs_fp32"
if [[ -d "$data" ]]; then
    bash training/setup_venv.sh
    training/.venv/bin/python -m gril_train diagnose --data "$data" \
        --models "$m/gril_fp32.onnx,$m/gril_int8.onnx,$m/bc_int8.onnx,$m/agil_int8.onnx,$m/cgl_int8.onnx" \
        --out "$out/diagnosis.md" > /dev/null
else
    echo "no dataset at $data: offline diagnosis skipped" >&2
fi
echo "report: $out/table.md"
