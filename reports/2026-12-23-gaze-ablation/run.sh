#!/usr/bin/env bash
# Regenerates this report's flights (about 1 h 20 min on 2 cores):
#   reports/2026-12-23-gaze-ablation/run.sh [RUNS_DIR]     (default /tmp/gaze-ablation)
# The shipped GRIL's last lineage step (training/regenerate_onpolicy_gril.sh step 8: 3 DAgger
# rounds from the 2026-12-16 model with the turn-memory search labels) run again with the gaze
# loss off (loss.gaze_lambda=0), and round 1 of it with the gaze loss on, on the same data.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
cd "$root"
runs="$(realpath -m "${1:-/tmp/gaze-ablation}")"
py=training/.venv/bin/python
bash training/setup_venv.sh
cargo build --release --workspace --bins
export RUST_LOG="${RUST_LOG:-warn}"
mkdir -p "$runs/r0"
# Round 0: the model shipped on 2026-12-16 (git ef9ed20), int8 for the flights, fp32 for the weights.
git show ef9ed20:models/gril_int8.onnx > "$runs/r0/gril_int8.onnx"
git show ef9ed20:models/gril_fp32.onnx > "$runs/r0/gril_fp32.onnx"
[[ -f data/demos/manifest.json ]] || target/release/gril-sim demos --task stationary --starts train \
    --episodes 270 --seed 2 --out data/demos
[[ -f "$runs/shipped_gril_import/best.pt" ]] || "$py" -m gril_train import-onnx "$runs/r0/gril_fp32.onnx" \
    --data data/demos --out "$runs/shipped_gril_import"
common=(--set model.context=turn_memory+body_velocity --set model.context_gain=8)
# 1. No gaze loss, 3 rounds (step 8's command plus loss.gaze_lambda=0).
"$py" -m gril_train dagger --camera-px 224 --method gril --demos data/demos --out "$runs/dagger_mem_nogaze" --rounds 3 \
    --round0-model "$runs/r0/gril_int8.onnx" --round0-init "$runs/shipped_gril_import/best.pt" \
    --measure-rollouts 2 --mixed-rollouts 1 --beta0 0.0 --takeover-clearance-m 2.0 --search-rule turn-memory \
    "${common[@]}" --set loss.gaze_lambda=0 --jobs 3
# 2. Round 1 with the gaze loss, on exactly round 1's data (round 0's flights are the same model's).
R="$runs/dagger_mem_nogaze/round1"
[[ -f "$runs/gril_r1_paired/gril.json" ]] || "$py" -m gril_train build --method gril --out "$runs/gril_r1_paired" \
    --runs "$runs/gril_r1_paired/runs" --run-name gril_r1_paired --data data/demos --data "$R/onpolicy@3" \
    --data "$R/mixed@3" --init "$runs/shipped_gril_import/best.pt" --set train.epochs=1 \
    --set train.sample_budget=0 --set train.max_train_samples=40000 --set train.lr=0.00015 "${common[@]}"
m="$runs/gril_r1_paired/gril_int8.onnx"
[[ -f "$runs/gril_r1_paired/measure/results.csv" ]] || target/release/gril-pilot eval --camera-px 224 --models "$m" \
    --sha256 "$(sha256sum "$m" | cut -d' ' -f1)" --task stationary --start-set train --starts 24 --rollouts 2 \
    --heading-seed 9000 --seed 7 --jobs 3 --no-gaze-strips --max-time-s 60 --out "$runs/gril_r1_paired/measure"
# 3. The no-gaze round 3 on three more heading sets.
m="$runs/dagger_mem_nogaze/round3/gril_int8.onnx"
for seed in 9001 9002 9003; do
  [[ -f "$runs/nogaze_seed$seed/results.csv" ]] || target/release/gril-pilot eval --camera-px 224 --models "$m" \
      --sha256 "$(sha256sum "$m" | cut -d' ' -f1)" --task stationary --start-set train --starts 24 --rollouts 2 \
      --heading-seed $seed --seed 7 --jobs 3 --no-gaze-strips --max-time-s 60 --search-rule turn-memory \
      --out "$runs/nogaze_seed$seed"
done
# 4. The paired round 1 (same data, gaze loss on / off) on three more heading sets.
for seed in 9001 9002 9003; do
  for m in "$runs/gril_r1_paired/gril_int8.onnx" "$runs/dagger_mem_nogaze/round1/gril_int8.onnx"; do
    o="$runs/r1_$(basename "$(dirname "$m")")_seed$seed"
    [[ -f "$o/results.csv" ]] || target/release/gril-pilot eval --camera-px 224 --models "$m" \
        --sha256 "$(sha256sum "$m" | cut -d' ' -f1)" --task stationary --start-set train --starts 24 --rollouts 2 \
        --heading-seed $seed --seed 7 --jobs 3 --no-gaze-strips --max-time-s 60 --search-rule turn-memory --out "$o"
  done
done
echo "rows: $runs/dagger_mem_nogaze/dagger.csv, $runs/dagger_mem_nogaze/round*/measure/results.csv, $runs/gril_r1_paired/measure/results.csv"
