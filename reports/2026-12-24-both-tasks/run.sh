#!/usr/bin/env bash
# Regenerates this report's flights (about 10 min per round on 2 cores, plus 2.5 min per model for
# the second heading set):
#   reports/2026-12-24-both-tasks/run.sh [RUNS_DIR] [ROUNDS]     (default ../exp/both, 8 rounds; round 6 is shipped)
# Issue 14's "both tasks" lever: the GRIL shipped before it (sha256 92982de6..., git 1b473ef,
# round 3 of training/regenerate_onpolicy_gril.sh step 8) continued with DAgger rounds whose
# measurement and collection flights fly BOTH tasks from the 24 training starts (stationary and
# moving truck, 1 rollout each), with step 8's recipe otherwise unchanged: turn-memory search
# labels, expert takeover within 2 m of a tree, beta 0, context turn_memory+body_velocity at gain
# 8, 40,000 fine-tuning samples a round at lr 1.5e-4, the demonstrations + this loop's on-policy
# sets (each repeated 3 times). Round 0's weights are imported from the shipped fp32 ONNX.
# Then every round's model on a second heading set (9001), both tasks.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
cd "$root"
runs="$(realpath -m "${1:-$root/../exp/both}")"
rounds="${2:-8}"
py=training/.venv/bin/python
bash training/setup_venv.sh
cargo build --release --workspace --bins
export RUST_LOG="${RUST_LOG:-warn}"
[[ -f data/demos/manifest.json ]] || target/release/gril-sim demos --task stationary --starts train \
    --episodes 270 --seed 2 --out data/demos
# Round 0: the GRIL shipped before this report (git 1b473ef; this report's round 4 replaced it).
mkdir -p "$runs/r0"
git show 1b473ef:models/gril_int8.onnx > "$runs/r0/gril_int8.onnx"
git show 1b473ef:models/gril_fp32.onnx > "$runs/r0/gril_fp32.onnx"
echo "92982de6e43a6c05be850c27aae4f6dec4800ebb17b72c275600e0973266f5b3  $runs/r0/gril_int8.onnx" | sha256sum -c -
imp="$runs/shipped_import"
[[ -f "$imp/best.pt" ]] || "$py" -m gril_train import-onnx "$runs/r0/gril_fp32.onnx" --data data/demos --out "$imp"
"$py" -m gril_train dagger --camera-px 224 --method gril --demos data/demos --out "$runs/loop" --rounds "$rounds" --task both \
    --round0-model "$runs/r0/gril_int8.onnx" --round0-init "$imp/best.pt" \
    --measure-rollouts 1 --mixed-rollouts 1 --beta0 0.0 --takeover-clearance-m 2.0 --search-rule turn-memory \
    --set model.context=turn_memory+body_velocity --set model.context_gain=8
# Round R's model on the 24 training starts, both tasks, heading set SEED -> $runs/seedSEED_roundR
# (skipped when already flown).
fly_heading_set() {
  local r=$1 seed=$2 m out="$runs/seed$2_round$1"
  if [[ $r == 0 ]]; then m="$runs/r0/gril_int8.onnx"; else m="$runs/loop/round$r/gril_int8.onnx"; fi
  [[ -f "$out/results.csv" ]] || target/release/gril-pilot eval --camera-px 224 --models "$m" \
      --sha256 "$(sha256sum "$m" | cut -d' ' -f1)" --task both --start-set train --starts 24 --rollouts 1 \
      --heading-seed "$seed" --seed 7 --no-gaze-strips --max-time-s 60 --search-rule turn-memory \
      --out "$out"
}
for r in $(seq 0 "$rounds"); do fly_heading_set "$r" 9001; done
# For the record, after round 6 was chosen: a third heading set (9002) for rounds 4, 6 and 8.
for r in 4 6 8; do if (( r <= rounds )); then fly_heading_set "$r" 9002; fi; done
python3 "$here/summary.py" "$runs"
