#!/usr/bin/env bash
# Regenerates this report's flights (about 25 min per round on 2 cores: the loop's round, then
# the judging flights of its model):
#   reports/2026-12-24-extra-starts/run.sh [RUNS_DIR] [ROUNDS] [BOTH_RUNS]
# (defaults ../exp/extra, 3 rounds, ../exp/both).
# Issue 14's "new start points" lever: the shipped GRIL (round 6 of
# reports/2026-12-24-both-tasks, sha256 7befc877...) continued with DAgger rounds whose mixed
# collection flights fly from the world's 48 EXTRA training-region start points (gril-sim's
# `extra` set: clearings found after the trees are planted, at least 8 m from every other start)
# instead of the 24 training starts, both tasks, 1 rollout each (96 flights a round). Everything
# else is that report's recipe: the measurement flights on the 24 training starts (heading set
# 9000, both tasks), turn-memory search labels, expert takeover within 2 m of a tree, beta 0,
# context turn_memory+body_velocity at gain 8, 40,000 fine-tuning samples a round at lr 1.5e-4,
# the demonstrations + the both-tasks loop's rounds 1-6 on-policy sets (what round 6 was trained
# on) + this loop's sets, each repeated 3 times.
# Every model (round 0 = the shipped one) is judged on the training starts (heading sets 9000 and
# 9001) and on the 24 HELD-OUT training-region starts (gril-sim's `holdout` set, 2 rollouts per
# start and task, heading set 9100), never on the evaluation starts.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
cd "$root"
runs="$(realpath -m "${1:-$root/../exp/extra}")"
rounds="${2:-3}"
both="$(realpath -m "${3:-$root/../exp/both}")"
py=training/.venv/bin/python
bash training/setup_venv.sh
cargo build --release --workspace --bins
export RUST_LOG="${RUST_LOG:-warn}"
# Round 0 and its training data: the both-tasks loop's rounds 1-6.
[[ -f "$both/loop/round6/gril.json" ]] || bash reports/2026-12-24-both-tasks/run.sh "$both" 6
echo "7befc8776689f45a98aca4fea6eba692e3bf225ebfa1be94692869ae47386c8e  $both/loop/round6/gril_int8.onnx" | sha256sum -c -
[[ -f data/demos/manifest.json ]] || target/release/gril-sim demos --task stationary --starts train \
    --episodes 270 --seed 2 --out data/demos
extra=()
for r in 1 2 3 4 5 6; do extra+=(--extra-data "$both/loop/round$r/onpolicy" --extra-data "$both/loop/round$r/mixed"); done
model_of() { if [[ $1 == 0 ]]; then echo "$both/loop/round6/gril_int8.onnx"; else echo "$runs/loop/round$1/gril_int8.onnx"; fi; }
# Round R's model judged: heading set 9001 on the training starts, and the held-out starts.
judge() {
  local r=$1 m
  m="$(model_of "$r")"
  local common=(--camera-px 224 --models "$m" --sha256 "$(sha256sum "$m" | cut -d' ' -f1)" --task both --seed 7
                --no-gaze-strips --max-time-s 60 --search-rule turn-memory)
  [[ -f "$runs/seed9001_round$r/results.csv" ]] || target/release/gril-pilot eval "${common[@]}" \
      --start-set train --starts 24 --rollouts 1 --heading-seed 9001 --out "$runs/seed9001_round$r"
  [[ -f "$runs/holdout_round$r/results.csv" ]] || target/release/gril-pilot eval "${common[@]}" \
      --start-set holdout --starts 24 --rollouts 2 --heading-seed 9100 --out "$runs/holdout_round$r"
}
judge 0
for r in $(seq 1 "$rounds"); do
  "$py" -m gril_train dagger --camera-px 224 --method gril --demos data/demos --out "$runs/loop" --rounds "$r" --task both \
      --round0-model "$both/loop/round6/gril_int8.onnx" --round0-init "$both/loop/round6/runs/gril_round6/best.pt" \
      --measure-rollouts 1 --mixed-rollouts 1 --collect-start-set extra --collect-starts 48 \
      --beta0 0.0 --takeover-clearance-m 2.0 --search-rule turn-memory "${extra[@]}" \
      --set model.context=turn_memory+body_velocity --set model.context_gain=8
  judge "$r"
done
python3 "$here/summary.py" "$runs"
