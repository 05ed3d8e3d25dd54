#!/usr/bin/env bash
# Issue 14's conservative-labeller lever (RULE.md): the shipped GRIL flies the onpolicy-share
# report's six on-policy sets again, labelled by the conservative shadow expert, then the
# `cosine` fine-tune of the shipped weights on the demonstrations + those sets (training seeds 42
# and 43), each judged on 240 flights.
#   bash reports/2026-12-25-conservative-labels/run.sh [RUNS_DIR]   (default ../exp/cons; resumable)
# then python3 reports/2026-12-25-conservative-labels/summary.py RUNS_DIR. About 60 min on 2 cores.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
cd "$root"
runs="$(realpath -m "${1:-$root/../exp/cons}")"
py=training/.venv/bin/python
bash training/setup_venv.sh > /dev/null
cargo build --release --workspace --bins -q
export RUST_LOG="${RUST_LOG:-warn}"
[[ -f data/demos/manifest.json ]] || target/release/gril-sim demos --task stationary --starts train \
    --episodes 270 --seed 2 --out data/demos
# The GRIL these flights fly and fine-tune: the one shipped until 2026-12-25 (git 7ce8a91; later
# replaced by this report's calbn), taken from git so that a re-run after the change is the same.
r0="$runs/r0"
m="$(bash scripts/shipped_at.sh 7ce8a91 "$r0" 7befc8776689f45a98aca4fea6eba692e3bf225ebfa1be94692869ae47386c8e)"
sha="$(sha256sum "$m" | cut -d' ' -f1)"
mkdir -p "$runs"
stamp() { echo "$(date -u +%FT%TZ) $*" >> "$runs/times.log"; }
imp="$runs/shipped_import"
[[ -f "$imp/best.pt" ]] || "$py" -m gril_train import-onnx "$r0/gril_fp32.onnx" --data data/demos --out "$imp"
common=(--camera-px 112 --task both --seed 7 --no-gaze-strips --max-time-s 60
        --search-rule turn-memory --jobs 3)
# The conservative labeller (reports/2026-12-22-conservative-expert).
cons=(--shadow-set perception.inflate_m=1.2 --shadow-set expert.pass_margin_m=1.6
      --shadow-set expert.reflex_inflate_m=0.8 --shadow-set expert.cruise_speed_mps=3.5)
collect() {  # NAME HEADING_SEED TAKEOVER_M NOTE
  [[ -f "$runs/$1/manifest.json" ]] && return 0
  stamp "collect $1 start"
  target/release/gril-pilot eval --models "$m" --sha256 "$sha" "${common[@]}" "${cons[@]}" \
      --start-set train --starts 24 --rollouts 1 --heading-seed "$2" --beta 0 --takeover-clearance-m "$3" \
      --collect "$runs/$1" --collect-note "$4" --out "$runs/$1_report" > "$runs/$1.log" 2>&1
  stamp "collect $1 done"
}
# The six sets with the labeller of "${cons[@]}": PREFIX_onpolicy (heading seed 9000, pure policy)
# and PREFIX_mixed_101 ... _105 (expert takeover within 2 m); their --data arguments (x3) in `data`.
collect_six() {  # PREFIX NOTE
  collect "$1_onpolicy" 9000 0 "$2: measure the shipped GRIL"
  data=(--data "$runs/$1_onpolicy@3")
  local hs
  for hs in 101 102 103 104 105; do
    collect "$1_mixed_$hs" "$hs" 2.0 "$2: mixed, all 24 starts, heading seed $hs"
    data+=(--data "$runs/$1_mixed_$hs@3")
  done
}
collect_six cons "conservative labels"
# One model: fine-tune NAME from the shipped weights with training seed TSEED (the onpolicy-share
# report's `cosine` recipe; peak lr FT_LR, default 1.5e-4) on DATA, then judge it on 240 flights.
finetune_and_judge() {
  local name="$1" tseed="$2"; shift 2
  local d="$runs/$name"
  if [[ ! -f "$d/gril.json" ]]; then
    stamp "train $name start"
    "$py" -m gril_train build --method gril --out "$d" --runs "$d/runs" \
        --run-name "gril_conservative_labels_$name" "$@" \
        --init "$imp/best.pt" --set train.epochs=1 --set train.sample_budget=0 \
        --set train.max_train_samples=40000 --set "train.lr=${FT_LR:-0.00015}" --set "train.seed=$tseed" \
        --set train.lr_schedule=cosine --set train.lr_warmup_steps=125 \
        --set model.context=turn_memory+body_velocity --set model.context_gain=8 > "$d.build.log" 2>&1
    stamp "train $name done"
  fi
  local am="$d/gril_int8.onnx" asha o seed
  asha="$(sha256sum "$am" | cut -d' ' -f1)"
  stamp "judge $name start"
  for seed in 9000 9001 9002; do
    o="$runs/judge_${name}_train$seed"
    [[ -f "$o/results.csv" ]] || target/release/gril-pilot eval --models "$am" --sha256 "$asha" "${common[@]}" \
        --start-set train --starts 24 --rollouts 1 --heading-seed "$seed" --out "$o" > "$o.log" 2>&1
  done
  o="$runs/judge_${name}_holdout9100"
  [[ -f "$o/results.csv" ]] || target/release/gril-pilot eval --models "$am" --sha256 "$asha" "${common[@]}" \
      --start-set holdout --starts 24 --rollouts 2 --heading-seed 9100 --out "$o" > "$o.log" 2>&1
  stamp "judge $name done"
}
finetune_and_judge conscos 42 --data "$root/data/demos" "${data[@]}"
python3 "$here/summary.py" "$runs"
finetune_and_judge conscos_s43 43 --data "$root/data/demos" "${data[@]}"
python3 "$here/summary.py" "$runs"
# Addendum 1: the diagnostic collection (the shipped model on the holdout starts, stationary,
# pure policy; lost_truck.py reads it), then `memcos`: the six sets labelled with a 6 s memory of
# the truck (expert.memory_s, default 2), the same cosine fine-tune, seeds 42 and 43.
[[ -f "$runs/diag_holdout/manifest.json" ]] || target/release/gril-pilot eval --models "$m" --sha256 "$sha" \
    --camera-px 112 --task stationary --seed 7 --no-gaze-strips --max-time-s 60 --search-rule turn-memory --jobs 2 \
    --start-set holdout --starts 24 --rollouts 2 --heading-seed 9100 --beta 0 --takeover-clearance-m 0 \
    --collect "$runs/diag_holdout" --collect-note "diagnostic: the shipped model on holdout 9100" \
    --out "$runs/diag_holdout_report" > "$runs/diag_holdout.log" 2>&1
python3 "$here/lost_truck.py" "$runs/diag_holdout" > "$here/lost_truck.md"
cons=(--shadow-set expert.memory_s=6)
collect_six mem "memory labels"
finetune_and_judge memcos 42 --data "$root/data/demos" "${data[@]}"
python3 "$here/summary.py" "$runs"
finetune_and_judge memcos_s43 43 --data "$root/data/demos" "${data[@]}"
python3 "$here/summary.py" "$runs"
# Addendum 3: the import calibrated on the cosine fine-tune's own aggregate (demos + the six
# default sets of the onpolicy-share report, each weighing 3), then `calcos` (the cosine
# fine-tune) and `calbn` (lr 1e-12) from it.
share="$(realpath -m "${SHARE_RUNS:-$root/../exp/share}")"
agg=(--data "$root/data/demos")
for s in onpolicy mixed_all mixed_102 mixed_103 mixed_104 mixed_105; do agg+=(--data "$share/$s@3"); done
imp="$runs/agg_import"
[[ -f "$imp/best.pt" ]] || "$py" -m gril_train import-onnx "$r0/gril_fp32.onnx" "${agg[@]}" --calib-frames 4096 \
    --out "$imp" > "$runs/agg_import.log" 2>&1
finetune_and_judge calcos 42 "${agg[@]}"
python3 "$here/summary.py" "$runs"
FT_LR=1e-12 finetune_and_judge calbn 42 "${agg[@]}"
python3 "$here/summary.py" "$runs"
