#!/usr/bin/env bash
# Issue 14's on-policy share lever (RULE.md): fine-tunes of the shipped GRIL on the
# demonstrations plus six on-policy sets (`big`) and on the six sets alone (`nodemos`), training
# seeds 42 and 43, each judged on 240 flights; then the addenda's diagnostic `bnonly` (lr 1e-12)
# and lever `frozen` (train.freeze_bn, seeds 42 and 43), the control `frozen0` (both),
# and lever `small` (lr 3e-5, seeds 42 and 43).
#   bash reports/2026-12-25-onpolicy-share/run.sh [RUNS_DIR]     (default ../exp/share; resumable)
# then python3 reports/2026-12-25-onpolicy-share/summary.py RUNS_DIR. The sets `onpolicy` and
# `mixed_all` are reports/2026-12-25-far-starts' (made here the same way when missing, or link
# that report's RUNS_DIR/onpolicy and RUNS_DIR/mixed_all into this one). About 45 min on 2 cores.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/../.." && pwd)"
cd "$root"
runs="$(realpath -m "${1:-$root/../exp/share}")"
py=training/.venv/bin/python
bash training/setup_venv.sh > /dev/null
cargo build --release --workspace --bins -q
export RUST_LOG="${RUST_LOG:-warn}"
[[ -f data/demos/manifest.json ]] || target/release/gril-sim demos --task stationary --starts train \
    --episodes 270 --seed 2 --out data/demos
# The GRIL these flights fly and fine-tune: the one shipped until 2026-12-25 (git 7ce8a91; later
# replaced by reports/2026-12-25-conservative-labels' calbn), taken from git so that a re-run after the change is the same.
r0="$runs/r0"
m="$(bash scripts/shipped_at.sh 7ce8a91 "$r0" 7befc8776689f45a98aca4fea6eba692e3bf225ebfa1be94692869ae47386c8e)"
sha="$(sha256sum "$m" | cut -d' ' -f1)"
mkdir -p "$runs"
imp="$runs/shipped_import"
[[ -f "$imp/best.pt" ]] || "$py" -m gril_train import-onnx "$r0/gril_fp32.onnx" --data data/demos --out "$imp"
common=(--camera-px 112 --task both --seed 7 --no-gaze-strips --max-time-s 60
        --search-rule turn-memory --jobs 3)
# The far report's two sets (the same commands).
[[ -f "$runs/onpolicy/manifest.json" ]] || target/release/gril-pilot eval --models "$m" --sha256 "$sha" \
    "${common[@]}" --start-set train --starts 24 --rollouts 1 --heading-seed 9000 --beta 0 --takeover-clearance-m 0 \
    --collect "$runs/onpolicy" --collect-note "far-starts: measure the shipped GRIL" --out "$runs/onpolicy_report"
sets=(onpolicy mixed_all)
for hs in 101 102 103 104 105; do
  name="mixed_all"; [[ $hs != 101 ]] && name="mixed_$hs"
  note="on-policy share: mixed, all 24 starts, heading seed $hs"
  [[ $hs == 101 ]] && note="far-starts: mixed, all 24 starts"
  [[ -f "$runs/$name/manifest.json" ]] || target/release/gril-pilot eval --models "$m" --sha256 "$sha" \
      "${common[@]}" --start-set train --starts 24 --rollouts 1 --heading-seed "$hs" --beta 0 --takeover-clearance-m 2.0 \
      --collect "$runs/$name" --collect-note "$note" --out "$runs/${name}_report"
  [[ $hs != 101 ]] && sets+=("$name")
done
data=()
for s in "${sets[@]}"; do data+=(--data "$runs/$s@3"); done
# One model: fine-tune NAME from the shipped weights with training seed TSEED and lr LR on DATA
# (--data ... arguments), extra --set arguments after a "--", then judge it on 240 flights.
finetune_and_judge() {
  local name="$1" tseed="$2" lr="$3"; shift 3
  local args=() extra=()
  while (($#)) && [[ $1 != -- ]]; do args+=("$1"); shift; done
  (($#)) && shift && extra=("$@")
  local d="$runs/$name"
  [[ -f "$d/gril.json" ]] || "$py" -m gril_train build --method gril --out "$d" --runs "$d/runs" \
      --run-name "gril_onpolicy_share_$name" "${args[@]}" \
      --init "$imp/best.pt" --set train.epochs=1 --set train.sample_budget=0 \
      --set train.max_train_samples=40000 --set "train.lr=$lr" --set "train.seed=$tseed" "${extra[@]}" \
      --set model.context=turn_memory+body_velocity --set model.context_gain=8 > "$d.build.log" 2>&1
  local am="$d/gril_int8.onnx" asha o seed
  asha="$(sha256sum "$am" | cut -d' ' -f1)"
  for seed in 9000 9001 9002; do
    o="$runs/judge_${name}_train$seed"
    [[ -f "$o/results.csv" ]] || target/release/gril-pilot eval --models "$am" --sha256 "$asha" "${common[@]}" \
        --start-set train --starts 24 --rollouts 1 --heading-seed "$seed" --out "$o" > "$o.log" 2>&1
  done
  o="$runs/judge_${name}_holdout9100"
  [[ -f "$o/results.csv" ]] || target/release/gril-pilot eval --models "$am" --sha256 "$asha" "${common[@]}" --start-set holdout \
      --starts 24 --rollouts 2 --heading-seed 9100 --out "$o" > "$o.log" 2>&1
}
demos=(--data "$root/data/demos")
# The rule's two arms, training seeds 42 and 43.
finetune_and_judge big 42 0.00015 "${demos[@]}" "${data[@]}"
finetune_and_judge nodemos 42 0.00015 "${data[@]}"
finetune_and_judge big_s43 43 0.00015 "${demos[@]}" "${data[@]}"
finetune_and_judge nodemos_s43 43 0.00015 "${data[@]}"
# Addendum 1: `bnonly`, lr 1e-12: only the BatchNorm running statistics move.
finetune_and_judge bnonly 42 1e-12 "${demos[@]}" "${data[@]}"
# Addendum 2: `frozen`, train.freeze_bn=true, seeds 42 and 43.
finetune_and_judge frozen 42 0.00015 "${demos[@]}" "${data[@]}" -- --set train.freeze_bn=true
finetune_and_judge frozen_s43 43 0.00015 "${demos[@]}" "${data[@]}" -- --set train.freeze_bn=true
# Addendum 3: `frozen0`, lr 1e-12 and frozen: only the int8 calibration differs.
finetune_and_judge frozen0 42 1e-12 "${demos[@]}" "${data[@]}" -- --set train.freeze_bn=true
# Addendum 4: `small`, lr 3e-5, seeds 42 and 43.
finetune_and_judge small 42 0.00003 "${demos[@]}" "${data[@]}"
finetune_and_judge small_s43 43 0.00003 "${demos[@]}" "${data[@]}"
python3 "$here/summary.py" "$runs"
# Addendum 5: the six sets collected again at the 224 px camera; `big224` and `small224`.
c224=(--camera-px 224 --task both --seed 7 --no-gaze-strips --max-time-s 60 --search-rule turn-memory --jobs 3)
[[ -f "$runs/onpolicy224/manifest.json" ]] || target/release/gril-pilot eval --models "$m" --sha256 "$sha" \
    "${c224[@]}" --start-set train --starts 24 --rollouts 1 --heading-seed 9000 --beta 0 --takeover-clearance-m 0 \
    --collect "$runs/onpolicy224" --collect-note "on-policy share: measure the shipped GRIL, 224 px" \
    --out "$runs/onpolicy224_report" > "$runs/onpolicy224.log" 2>&1
data224=(--data "$runs/onpolicy224@3")
for hs in 101 102 103 104 105; do
  name="mixed224_$hs"
  [[ -f "$runs/$name/manifest.json" ]] || target/release/gril-pilot eval --models "$m" --sha256 "$sha" \
      "${c224[@]}" --start-set train --starts 24 --rollouts 1 --heading-seed "$hs" --beta 0 --takeover-clearance-m 2.0 \
      --collect "$runs/$name" --collect-note "on-policy share: mixed, all 24 starts, heading seed $hs, 224 px" \
      --out "$runs/${name}_report" > "$runs/$name.log" 2>&1
  data224+=(--data "$runs/$name@3")
done
finetune_and_judge big224 42 0.00015 "${demos[@]}" "${data224[@]}"
finetune_and_judge small224 42 0.00003 "${demos[@]}" "${data224[@]}"
python3 "$here/summary.py" "$runs"
# Addendum 6: `cosine`, the `big` fine-tune with a warm-up and a cosine decay, seeds 42 and 43.
finetune_and_judge cosine 42 0.00015 "${demos[@]}" "${data[@]}" -- --set train.lr_schedule=cosine --set train.lr_warmup_steps=125
finetune_and_judge cosine_s43 43 0.00015 "${demos[@]}" "${data[@]}" -- --set train.lr_schedule=cosine --set train.lr_warmup_steps=125
python3 "$here/summary.py" "$runs"
# Addendum 7: `failcos`, the `cosine` fine-tune on the six sets' failed flights only.
faildata=()
for s in "${sets[@]}"; do
  [[ -d "$runs/failed_$s" ]] || bash "$here/failed_subset.sh" "$runs/$s" "$runs/failed_$s"
  faildata+=(--data "$runs/failed_$s@3")
done
finetune_and_judge failcos 42 0.00015 "${demos[@]}" "${faildata[@]}" -- --set train.lr_schedule=cosine --set train.lr_warmup_steps=125
python3 "$here/summary.py" "$runs"
