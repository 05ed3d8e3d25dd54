#!/usr/bin/env bash
# The full closed-loop evaluation (the paper's Table 1) in one command:
#   bash scripts/evaluate.sh [REPORT_NAME]            (default: <UTC date>-table1)
# Table 1 in two groups of rows, both flown by this build, stationary and moving tasks, 10
# evaluation starts x 5 rollouts each, lockstep SITL through the pilot's own code path:
# 1. offline/: the paper's protocol (offline, single frame): GRIL, BC, AGIL and BC+CGL trained on
#    the demonstrations only (models/offline/), and the built-in expert (the ceiling);
# 2. onpolicy/: the on-policy protocol: the four methods after the same DAgger rounds
#    (ONPOLICY_DIR, default models/onpolicy/, when it holds them; see
#    reports/2026-12-24-onpolicy-uniform), and the shipped GRIL (models/gril_int8.onnx, the longer
#    on-policy lineage of training/regenerate_onpolicy_gril.sh + reports/2026-12-24-both-tasks);
# then table.md joins the two groups;
# 3. the float GRIL model on the stationary task (the cost of int8 in flight), in int8_vs_fp32/;
# 4. the offline per-phase diagnosis on the validation episodes, when the dataset is present
#    (DATA=dir, default data/demos; regenerate it with `gril-sim demos --episodes 270 --seed 2
#    --out data/demos`).
# STARTS and ROLLOUTS (default 10 and 5) shrink the run for a quick look; Table 1 is 10 x 5.
# Every rollout is seeded (world 7, start headings, per-rollout wind); config.json records it all.
# Flight logs stay in the report's flightlogs/ (not committed).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
name="${1:-$(date -u +%F)-table1}"
out="reports/$name"
data="${DATA:-data/demos}"
onpolicy_dir="${ONPOLICY_DIR:-models/onpolicy}"
starts="${STARTS:-10}"
rollouts="${ROLLOUTS:-5}"
cargo build --release -p gril-pilot -p gril-sim
bin=target/release/gril-pilot
export RUST_LOG="${RUST_LOG:-warn}"
m=models
o=models/offline
run=(--task both --starts "$starts" --rollouts "$rollouts")
"$bin" eval --models "$o/gril_int8.onnx,$o/bc_int8.onnx,$o/agil_int8.onnx,$o/cgl_int8.onnx" --expert \
    "${run[@]}" --out "$out/offline"
onpolicy="$m/gril_int8.onnx"
for method in gril bc agil cgl; do
    if [[ -f "$onpolicy_dir/${method}_int8.onnx" ]]; then
        onpolicy+=",$onpolicy_dir/${method}_int8.onnx"
    else
        echo "evaluate.sh: no $onpolicy_dir/${method}_int8.onnx: the on-policy group has no $method row" >&2
    fi
done
"$bin" eval --models "$onpolicy" "${run[@]}" --out "$out/onpolicy"
"$bin" eval --models "$m/gril_fp32.onnx" --task stationary --starts "$starts" --rollouts "$rollouts" \
    --no-gaze-strips --out "$out/int8_vs_fp32"
py=python3
if [[ -d "$data" ]]; then
    bash training/setup_venv.sh
    py=training/.venv/bin/python
    "$py" -m gril_train diagnose --data "$data" \
        --models "$m/gril_fp32.onnx,$m/gril_int8.onnx,$o/gril_int8.onnx,$o/bc_int8.onnx,$o/agil_int8.onnx,$o/cgl_int8.onnx" \
        --out "$out/diagnosis.md" > /dev/null
else
    echo "no dataset at $data: offline diagnosis skipped" >&2
fi
"$py" scripts/table1_groups.py "$out"
echo "report: $out/table.md"
