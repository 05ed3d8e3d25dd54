#!/usr/bin/env bash
# Regenerates this report's flights (about 1 h 40 min on 2 cores):
#   reports/2026-12-23-input-128/run.sh [RUNS_DIR]     (default /tmp/input-128)
# The shipped GRIL (round 3 of dagger_mem, sha256 92982de6..., git 1b473ef) continued at a
# 128 x 128 input: its weights imported from its fp32 ONNX initialise a 128 px network (every conv
# kept, the heads' first layers resampled from the 3 x 3 to the 4 x 4 feature map), then DAgger
# rounds with the recipe of training/regenerate_onpolicy_gril.sh step 8 (turn-memory search
# labels, takeover at 2 m, 40,000 fine-tuning samples a round; round 1 80,000), and every round's
# model on a second heading set.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
cd "$root"
runs="$(realpath -m "${1:-/tmp/input-128}")"
py=training/.venv/bin/python
bash training/setup_venv.sh
cargo build --release --workspace --bins
export RUST_LOG="${RUST_LOG:-warn}"
mkdir -p "$runs/r0"
git show 1b473ef:models/gril_int8.onnx > "$runs/r0/gril_int8.onnx"
git show 1b473ef:models/gril_fp32.onnx > "$runs/r0/gril_fp32.onnx"
[[ -f data/demos/manifest.json ]] || target/release/gril-sim demos --task stationary --starts train \
    --episodes 270 --seed 2 --out data/demos
[[ -f "$runs/shipped_r3_import/best.pt" ]] || "$py" -m gril_train import-onnx "$runs/r0/gril_fp32.onnx" \
    --data data/demos --out "$runs/shipped_r3_import"
"$py" -m gril_train dagger --camera-px 224 --method gril --demos data/demos --out "$runs/loop" --rounds 5 \
    --round0-model "$runs/r0/gril_int8.onnx" --round0-init "$runs/shipped_r3_import/best.pt" \
    --measure-rollouts 2 --mixed-rollouts 1 --beta0 0.0 --takeover-clearance-m 2.0 --search-rule turn-memory \
    --round1-budget 80000 --set model.context=turn_memory+body_velocity --set model.context_gain=8 \
    --set data.height_px=128 --set data.width_px=128 --jobs 3
# The second heading set (the shipped model's rows on it: reports/2026-12-18-loss-weights/paired_seed9001).
for r in 3 4 5; do
  m="$runs/loop/round$r/gril_int8.onnx"
  [[ -f "$runs/seed9001_round$r/results.csv" ]] || target/release/gril-pilot eval --camera-px 224 --models "$m" \
      --sha256 "$(sha256sum "$m" | cut -d' ' -f1)" --task stationary --start-set train --starts 24 --rollouts 2 \
      --heading-seed 9001 --seed 7 --jobs 3 --no-gaze-strips --max-time-s 60 --search-rule turn-memory \
      --out "$runs/seed9001_round$r"
done
# Two more heading sets for the shipped model and rounds 3 and 4.
for seed in 9002 9003; do
  for name in shipped round3 round4; do
    case $name in shipped) m="$runs/r0/gril_int8.onnx";; *) m="$runs/loop/$name/gril_int8.onnx";; esac
    [[ -f "$runs/seed${seed}_$name/results.csv" ]] || target/release/gril-pilot eval --camera-px 224 --models "$m" \
        --sha256 "$(sha256sum "$m" | cut -d' ' -f1)" --task stationary --start-set train --starts 24 --rollouts 2 \
        --heading-seed $seed --seed 7 --jobs 3 --no-gaze-strips --max-time-s 60 --search-rule turn-memory \
        --out "$runs/seed${seed}_$name"
  done
done
# The evaluation starts, flown once for the round chosen on the training starts (round 3).
m="$runs/loop/round3/gril_int8.onnx"
for task in stationary moving; do
  [[ -f "$runs/eval_round3_$task/results.csv" ]] || target/release/gril-pilot eval --camera-px 224 --models "$m" \
      --sha256 "$(sha256sum "$m" | cut -d' ' -f1)" --task $task --starts 10 --rollouts 5 --seed 7 --jobs 3 \
      --no-gaze-strips --out "$runs/eval_round3_$task"
done
echo "rows: $runs/loop/dagger.csv, $runs/loop/round*/measure/results.csv, $runs/seed900[123]_*/results.csv, $runs/eval_round3_*/"
