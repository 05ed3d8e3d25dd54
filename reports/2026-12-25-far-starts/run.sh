#!/usr/bin/env bash
# Issue 14's far-start lever, one DAgger round from the shipped GRIL in two arms (RULE.md):
#   bash reports/2026-12-25-far-starts/run.sh [RUNS_DIR]      (default ../exp/far; resumable)
# then python3 reports/2026-12-25-far-starts/summary.py RUNS_DIR. About 45 min on 2 cores (the
# demonstrations 7 min when missing, two fine-tunes of about 11 min, 3.5 min of judging per arm).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
cd "$root"
runs="$(realpath -m "${1:-$root/../exp/far}")"
py=training/.venv/bin/python
bash training/setup_venv.sh > /dev/null
cargo build --release --workspace --bins -q
export RUST_LOG="${RUST_LOG:-warn}"
[[ -f data/demos/manifest.json ]] || target/release/gril-sim demos --task stationary --starts train \
    --episodes 270 --seed 2 --out data/demos
m="$root/models/gril_int8.onnx"
sha="$(sha256sum "$m" | cut -d' ' -f1)"
mkdir -p "$runs"
imp="$runs/shipped_import"
[[ -f "$imp/best.pt" ]] || "$py" -m gril_train import-onnx models/gril_fp32.onnx --data data/demos --out "$imp"
far=3,4,5,7,8,11,15,17,19,20,22,23
common=(--camera-px 112 --task both --seed 7 --no-gaze-strips --max-time-s 60
        --search-rule turn-memory --jobs 3)
# The shipped model's labelled measurement flights (pure policy), shared by both arms.
[[ -f "$runs/onpolicy/manifest.json" ]] || target/release/gril-pilot eval --models "$m" --sha256 "$sha" \
    "${common[@]}" --start-set train --starts 24 --rollouts 1 --heading-seed 9000 --beta 0 --takeover-clearance-m 0 \
    --collect "$runs/onpolicy" --collect-note "far-starts: measure the shipped GRIL" --out "$runs/onpolicy_report"
# The mixed flights of each arm.
[[ -f "$runs/mixed_all/manifest.json" ]] || target/release/gril-pilot eval --models "$m" --sha256 "$sha" \
    "${common[@]}" --start-set train --starts 24 --rollouts 1 --heading-seed 101 --beta 0 --takeover-clearance-m 2.0 \
    --collect "$runs/mixed_all" --collect-note "far-starts: mixed, all 24 starts" --out "$runs/mixed_all_report"
[[ -f "$runs/mixed_far/manifest.json" ]] || target/release/gril-pilot eval --models "$m" --sha256 "$sha" \
    "${common[@]}" --start-set train --start-indices "$far" --rollouts 2 --heading-seed 101 --beta 0 --takeover-clearance-m 2.0 \
    --collect "$runs/mixed_far" --collect-note "far-starts: mixed, the 12 far starts x 2" --out "$runs/mixed_far_report"
# Each arm fine-tuned twice: training seed 42 (the default; RULE.md) and 43 (added after seed 42's
# judging, to tell the lever from the spread of one fine-tune).
for name in all far all_s43 far_s43; do
  arm="${name%_s43}"
  tseed=42; [[ $name == *_s43 ]] && tseed=43
  d="$runs/$name"
  [[ -f "$d/gril.json" ]] || "$py" -m gril_train build --method gril --out "$d" --runs "$d/runs" \
      --run-name "gril_far_starts_$name" --data "$root/data/demos" --data "$runs/onpolicy@3" \
      --data "$runs/mixed_$arm@3" --init "$imp/best.pt" --set train.epochs=1 --set train.sample_budget=0 \
      --set train.max_train_samples=40000 --set train.lr=0.00015 --set "train.seed=$tseed" \
      --set model.context=turn_memory+body_velocity --set model.context_gain=8 > "$d.build.log" 2>&1
  am="$d/gril_int8.onnx"
  asha="$(sha256sum "$am" | cut -d' ' -f1)"
  for seed in 9000 9001 9002; do
    o="$runs/judge_${name}_train$seed"
    [[ -f "$o/results.csv" ]] || target/release/gril-pilot eval --models "$am" --sha256 "$asha" "${common[@]}" \
        --start-set train --starts 24 --rollouts 1 --heading-seed "$seed" --out "$o" > "$o.log" 2>&1
  done
  o="$runs/judge_${name}_holdout9100"
  [[ -f "$o/results.csv" ]] || target/release/gril-pilot eval --models "$am" --sha256 "$asha" "${common[@]}" --start-set holdout \
      --starts 24 --rollouts 2 --heading-seed 9100 --out "$o" > "$o.log" 2>&1
done
python3 "$here/summary.py" "$runs"
