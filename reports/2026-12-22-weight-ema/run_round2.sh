#!/usr/bin/env bash
# Issue 14 study, second DAgger round from a round-1 variant of run.sh: that model flies the 24
# training starts x 2 (heading seed 9000) and 24 takeover flights (2 m, heading seed 102),
# labelled by the default shadow expert; a fine-tune from its weights on the demonstrations +
# rounds 1 and 2 (x3), 40k samples, lr 1.5e-4, with the round-1 variant's weight average (if
# any); the 48 measurement rollouts (and heading seed 9001 with MEASURE2=1).
# Usage: run_round2.sh OUT_DIR ROUND1_VARIANT (e.g. ema999)
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT="${1:?OUT_DIR}"
R1V="${2:?ROUND1_VARIANT}"
PY=training/.venv/bin/python
PILOT=target/release/gril-pilot
export RUST_LOG="${RUST_LOG:-warn}"
stamp() { echo "$(date -u +%FT%TZ) $*" | tee -a "$OUT/times.log"; }
measure() {  # MODEL OUT_DIR HEADING_SEED
  local model=$1 out=$2 sha
  [ -f "$out/results.csv" ] && return 0
  stamp "measure $model $3 start"
  sha=$(sha256sum "$model" | cut -d' ' -f1)
  $PILOT eval --models "$(realpath "$model")" --sha256 "$sha" --task stationary --start-set train \
    --starts 24 --rollouts 2 --heading-seed "$3" --seed 7 --jobs 2 --no-gaze-strips --out "$(realpath -m "$out")" \
    --search-rule turn-memory > "$out.log" 2>&1
  stamp "measure $model $3 done"
}
R1="$OUT/$R1V/model/gril_int8.onnx"
R1_CK=$(ls "$OUT/$R1V/model/runs"/*/best.pt)
R1_SHA=$(sha256sum "$R1" | cut -d' ' -f1)
ema=()
case $R1V in
  ema*) ema=(--set "train.ema_decay=0.${R1V#ema}") ;;
esac
V=${R1V}_r2
mkdir -p "$OUT/$V"
fly() {  # KIND HEADING_SEED ROLLOUTS TAKEOVER_M
  local dir="$OUT/$V/$1"
  [ -f "$dir/data/manifest.json" ] && return 0
  rm -rf "$dir"
  stamp "$V $1 flights start"
  $PILOT eval --models "$(realpath "$R1")" --sha256 "$R1_SHA" --task stationary --start-set train \
    --starts 24 --rollouts "$3" --heading-seed "$2" --seed 7 --jobs 2 --no-gaze-strips --out "$(realpath -m "$dir/report")" \
    --collect "$(realpath -m "$dir/data")" --search-rule turn-memory --takeover-clearance-m "$4" \
    --collect-note "2026-12-22 weight-ema study: round 2 $1 from $R1V" > "$dir.log" 2>&1
  stamp "$V $1 flights done"
}
fly onpolicy 9000 2 0.0
fly mixed 102 1 2.0
M="$OUT/$V/model"
if [ ! -f "$M/gril_int8.onnx" ]; then
  stamp "$V train start"
  $PY -m gril_train build --method gril --out "$M" --runs "$M/runs" --run-name "gril_$V" \
    --data data/demos --data "$OUT/flights/onpolicy/data@3" --data "$OUT/flights/mixed/data@3" \
    --data "$OUT/$V/onpolicy/data@3" --data "$OUT/$V/mixed/data@3" \
    --init "$R1_CK" --set train.epochs=1 --set train.sample_budget=0 \
    --set train.max_train_samples=40000 --set train.lr=0.00015 --set train.threads=2 --set train.progress=false \
    --set model.context=turn_memory+body_velocity --set model.context_gain=8 "${ema[@]}" > "$M.log" 2>&1
  stamp "$V train done"
fi
measure "$M/gril_int8.onnx" "$OUT/$V/measure" 9000
[ -z "${MEASURE2:-}" ] || measure "$M/gril_int8.onnx" "$OUT/$V/measure9001" 9001
