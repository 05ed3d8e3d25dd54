#!/usr/bin/env bash
# Issue 14 study: training-only clearance targets (gril-sim clearance), round-4 protocol of
# reports/2026-12-18-loss-weights (fine-tune round 3 on the same aggregate, 40k samples),
# measured on the 24 training starts x 2 rollouts, heading seed 9000. Variants (arguments):
# clr, near, both, ft120k (fine-tuned from round 3); s96, s96clr, s128, s128clr (from scratch).
# Needs training/runs/dagger_mem (training/regenerate_onpolicy_gril.sh) and release binaries.
set -euo pipefail
cd "$(dirname "$0")/../.."
D=training/runs/dagger_mem
OUT=training/runs/exp_clear
DATA=()
for r in 1 2 3 4; do for k in onpolicy mixed; do DATA+=(--data $D/round$r/$k@3); done; done
# The clearance targets: clearance.csv beside every log.csv (skips the ones up to date).
target/release/gril-sim clearance data/demos $D/round{1,2,3,4}/{onpolicy,mixed}
for v in "$@"; do
  case $v in
    clr) SETS=(--set loss.clearance_lambda=0.3) ;;
    near) SETS=(--set loss.near_weight=4 --set loss.near_m=2.0) ;;
    both) SETS=(--set loss.clearance_lambda=0.3 --set loss.near_weight=4 --set loss.near_m=2.0) ;;
    # From scratch on the same aggregate (no --init), 120k samples at lr 3e-4: does the
    # auxiliary target shape the features when it is there from the start? And 128 px.
    ft120k) SETS=() ;;  # the control's recipe with 3x the samples (a longer fine-tune)
    s96) SETS=() ;;
    s96clr) SETS=(--set loss.clearance_lambda=0.3) ;;
    s128) SETS=(--set data.height_px=128 --set data.width_px=128) ;;
    s128clr) SETS=(--set data.height_px=128 --set data.width_px=128 --set loss.clearance_lambda=0.3) ;;
    *) echo "unknown variant $v"; exit 2 ;;
  esac
  case $v in
    s*) INIT=() ; TRAIN=(--set train.max_train_samples=120000 --set train.lr=0.0003) ;;
    ft120k) INIT=(--init $D/round3/runs/gril_round3/best.pt) ; TRAIN=(--set train.max_train_samples=120000 --set train.lr=0.00015) ;;
    *) INIT=(--init $D/round3/runs/gril_round3/best.pt) ; TRAIN=(--set train.max_train_samples=40000 --set train.lr=0.00015) ;;
  esac
  if [ ! -f $OUT/$v/gril_int8.onnx ]; then
    training/.venv/bin/python -m gril_train build --method gril --out $OUT/$v --runs $OUT/$v/runs --run-name gril_$v \
      --data data/demos "${DATA[@]}" \
      "${INIT[@]}" --set train.epochs=1 --set train.sample_budget=0 \
      "${TRAIN[@]}" --set train.threads=2 --set train.progress=false \
      --set model.context=turn_memory+body_velocity --set model.context_gain=8 "${SETS[@]}"
  fi
  SHA=$(sha256sum $OUT/$v/gril_int8.onnx | cut -d' ' -f1)
  if [ ! -f $OUT/$v/measure/results.csv ]; then
    target/release/gril-pilot eval --models $OUT/$v/gril_int8.onnx --sha256 $SHA --task stationary --start-set train \
      --starts 24 --rollouts 2 --heading-seed 9000 --seed 7 --jobs 2 --no-gaze-strips --out $OUT/$v/measure \
      --search-rule turn-memory
  fi
done
