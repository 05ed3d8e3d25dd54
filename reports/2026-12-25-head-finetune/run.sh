#!/usr/bin/env bash
# Issue 14's head-only fine-tune lever (RULE.md): the shipped GRIL (calbn, git 12637b9) imported
# from its float ONNX, its heads fine-tuned with the trunk frozen (train.freeze_trunk): on its own
# aggregate at two peak learning rates and a second seed, on the conservative labeller's sets,
# and with the unaided arrivals anchored (train.anchor_successes); every arm, calbn and the GRIL
# calbn replaced judged on fresh flights.
#   bash reports/2026-12-25-head-finetune/run.sh [RUNS_DIR] [SHARE_DIR] [CONS_DIR]   (resumable)
# RUNS_DIR defaults to ../exp/heads; SHARE_DIR holds reports/2026-12-25-onpolicy-share's six
# on-policy sets (its run.sh makes them; default ../exp/share); CONS_DIR the six sets of the
# conservative labeller (reports/2026-12-25-conservative-labels/run.sh makes them as cons_*;
# default ../exp/cons; addendum 1). Then
# python3 reports/2026-12-25-head-finetune/summary.py RUNS_DIR. About 45 min on 2 cores.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
cd "$root"
runs="$(realpath -m "${1:-$root/../exp/heads}")"
share="$(realpath -m "${2:-$root/../exp/share}")"
cons="$(realpath -m "${3:-$root/../exp/cons}")"
py=training/.venv/bin/python
bash training/setup_venv.sh > /dev/null
cargo build --release --workspace --bins -q
export RUST_LOG="${RUST_LOG:-warn}"
[[ -f data/demos/manifest.json ]] || target/release/gril-sim demos --task stationary --starts train \
    --episodes 270 --seed 2 --out data/demos
mkdir -p "$runs"
stamp() { echo "$(date -u +%FT%TZ) $*" >> "$runs/times.log"; }
# calbn, taken from git so that a re-run after the shipped model changes is the same.
base="$runs/calbn"
m="$(bash scripts/shipped_at.sh 12637b9 "$base" 0f34354fe3ee4c2489adedb939820bf38e52755c52a7b42cc6abaf1e645818a3)"
# calbn's aggregate: the demonstrations + the six default on-policy sets x3. `heads` trains on "${agg[@]}".
default_agg=(--data "$root/data/demos")
for s in onpolicy mixed_all mixed_102 mixed_103 mixed_104 mixed_105; do default_agg+=(--data "$share/$s@3"); done
agg=("${default_agg[@]}")
imp="$runs/import"
[[ -f "$imp/best.pt" ]] || "$py" -m gril_train import-onnx "$base/gril_fp32.onnx" "${agg[@]}" --calib-frames 4096 \
    --out "$imp" > "$runs/import.log" 2>&1
common=(--camera-px 112 --task both --seed 7 --no-gaze-strips --max-time-s 60 --search-rule turn-memory --jobs 3)
judge() {  # NAME MODEL: 240 fresh flights (training starts 9003-9005 x 1, held-out 9101 x 2)
  local name="$1" am="$2" asha o seed
  asha="$(sha256sum "$am" | cut -d' ' -f1)"
  stamp "judge $name start"
  for seed in 9003 9004 9005; do
    o="$runs/judge_${name}_train$seed"
    [[ -f "$o/results.csv" ]] || target/release/gril-pilot eval --models "$am" --sha256 "$asha" "${common[@]}" \
        --start-set train --starts 24 --rollouts 1 --heading-seed "$seed" --out "$o" > "$o.log" 2>&1
  done
  o="$runs/judge_${name}_holdout9101"
  [[ -f "$o/results.csv" ]] || target/release/gril-pilot eval --models "$am" --sha256 "$asha" "${common[@]}" \
      --start-set holdout --starts 24 --rollouts 2 --heading-seed 9101 --out "$o" > "$o.log" 2>&1
  stamp "judge $name done"
}
# NAME TSEED LR [--set ...]: the cosine recipe from the import with the trunk frozen, then judged.
heads() {
  local name="$1" tseed="$2" lr="$3"; shift 3
  local d="$runs/$name"
  if [[ ! -f "$d/gril.json" ]]; then
    stamp "train $name start"
    "$py" -m gril_train build --method gril --out "$d" --runs "$d/runs" --run-name "gril_head_finetune_$name" \
        "${agg[@]}" --init "$imp/best.pt" --set train.epochs=1 --set train.sample_budget=0 \
        --set train.max_train_samples=40000 --set "train.lr=$lr" --set "train.seed=$tseed" \
        --set train.lr_schedule=cosine --set train.lr_warmup_steps=125 --set train.freeze_trunk=true \
        --set model.context=turn_memory+body_velocity --set model.context_gain=8 "$@" > "$d.build.log" 2>&1
    stamp "train $name done"
  fi
  judge "$name" "$d/gril_int8.onnx"
}
judge calbn "$m"
heads heads 42 0.00015
python3 "$here/summary.py" "$runs"
heads heads_hi 42 0.0006
python3 "$here/summary.py" "$runs"
# Addendum 1: heads only on the conservative labeller's six sets, with and without the demonstrations.
csets=()
for s in onpolicy mixed_101 mixed_102 mixed_103 mixed_104 mixed_105; do csets+=(--data "$cons/cons_$s@3"); done
agg=(--data "$root/data/demos" "${csets[@]}")
heads heads_cons 42 0.00015
python3 "$here/summary.py" "$runs"
agg=("${csets[@]}")
heads heads_cons_nd 42 0.00015
python3 "$here/summary.py" "$runs"
# Addendum 2: heads only with the unaided on-policy arrivals anchored to the starting model.
agg=("${default_agg[@]}")
heads heads_anchor 42 0.00015 --set train.anchor_successes=true
python3 "$here/summary.py" "$runs"
# Addendum 3: the GRIL shipped before calbn (git 7ce8a91) on the same fresh flights.
prev="$(bash scripts/shipped_at.sh 7ce8a91 "$runs/prev" 7befc8776689f45a98aca4fea6eba692e3bf225ebfa1be94692869ae47386c8e)"
judge prev "$prev"
python3 "$here/summary.py" "$runs"
# Addendum 4: `heads` with training seed 43.
agg=("${default_agg[@]}")
heads heads_s43 43 0.00015
python3 "$here/summary.py" "$runs"
