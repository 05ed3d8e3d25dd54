#!/usr/bin/env bash
# Issue 14 lever: the detour rule (--search-rule turn-memory-detour). Round 4 of
# training/runs/dagger_mem again, with only the labels of round 4's on-policy sets changed:
# the same flights of round 3's model (lockstep, deterministic) relabelled by a shadow expert
# whose detours pass on the side of the pilot's turn memory; fine-tuned exactly as round 4
# (the control: 52.1 % reached / 35.4 % collisions) and measured on the training starts.
set -euo pipefail
cd "$(dirname "$0")/../.."
D=training/runs/dagger_mem
OUT=training/runs/exp_detour
P=target/release/gril-pilot
M=$D/round3/gril_int8.onnx
SHA=$(sha256sum $M | cut -d' ' -f1)
RULE=turn-memory-detour
if [ ! -f $OUT/r4/onpolicy/manifest.json ]; then
  rm -rf $OUT/r4/onpolicy $OUT/r4/relabel_measure
  $P eval --models $M --sha256 $SHA --task stationary --start-set train --starts 24 --rollouts 2 --heading-seed 9000 \
    --seed 7 --jobs 2 --no-gaze-strips --out $OUT/r4/relabel_measure --collect $OUT/r4/onpolicy --beta 0.0 \
    --takeover-clearance-m 0.0 --collect-note "detour rule: round 4 relabelled (measure round 3)" --search-rule $RULE
fi
if [ ! -f $OUT/r4/mixed/manifest.json ]; then
  rm -rf $OUT/r4/mixed $OUT/r4/mixed_report
  $P eval --models $M --sha256 $SHA --task stationary --start-set train --starts 24 --rollouts 1 --heading-seed 104 \
    --seed 7 --jobs 2 --no-gaze-strips --out $OUT/r4/mixed_report --collect $OUT/r4/mixed --beta 0.0 \
    --takeover-clearance-m 2.0 --collect-note "detour rule: round 4 mixed, takeover 2 m" --search-rule $RULE
fi
DATA=()
for r in 1 2 3; do for k in onpolicy mixed; do DATA+=(--data $D/round$r/$k@3); done; done
DATA+=(--data $OUT/r4/onpolicy@3 --data $OUT/r4/mixed@3)
if [ ! -f $OUT/r4/gril_int8.onnx ]; then
  training/.venv/bin/python -m gril_train build --method gril --out $OUT/r4 --runs $OUT/r4/runs --run-name gril_detour_r4 \
    --data data/demos "${DATA[@]}" --init $D/round3/runs/gril_round3/best.pt --set train.epochs=1 --set train.sample_budget=0 \
    --set train.max_train_samples=40000 --set train.lr=0.00015 --set train.threads=2 --set train.progress=false \
    --set model.context=turn_memory+body_velocity --set model.context_gain=8
fi
SHA4=$(sha256sum $OUT/r4/gril_int8.onnx | cut -d' ' -f1)
if [ ! -f $OUT/r4/measure/results.csv ]; then
  $P eval --models $OUT/r4/gril_int8.onnx --sha256 $SHA4 --task stationary --start-set train --starts 24 --rollouts 2 \
    --heading-seed 9000 --seed 7 --jobs 2 --no-gaze-strips --out $OUT/r4/measure --search-rule turn-memory
fi
