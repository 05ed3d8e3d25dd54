#!/usr/bin/env bash
# Issue 14 study: a more conservative shadow expert (wider pass margins, slower cruise) labels
# one DAgger round from the shipped GRIL, against a control round labelled by the default
# expert. Both: the shipped model (weights imported from models/gril_fp32.onnx) flies the 24
# training starts x 2 rollouts (heading seed 9000, turn-memory search rule) and 24 takeover
# flights (expert within 2 m of a tree, heading seed 101), each labelled; then a fine-tune of
# the imported weights on the demonstrations + those two sets (x3), 40k samples, lr 1.5e-4;
# then the 48 measurement rollouts of the result. The evaluation starts are not flown.
# Needs data/demos (README) and release binaries. Usage: run.sh OUT_DIR [variants: ctl cons consfast]
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT="${1:?OUT_DIR}"
shift
PY=training/.venv/bin/python
PILOT=target/release/gril-pilot
export RUST_LOG="${RUST_LOG:-warn}"
mkdir -p "$OUT"
stamp() { echo "$(date -u +%FT%TZ) $*" | tee -a "$OUT/times.log"; }
. reports/2026-12-22-conservative-expert/measure.sh
SHIP_SHA=$(sha256sum models/gril_int8.onnx | cut -d' ' -f1)
# The conservative labeller: obstacles inflated 1.2 m instead of 0.85 (the fan it steers and slows by),
# a 1.6 m pass margin instead of 1.2, reflex braking from 0.8 m instead of 0.55, cruise 3.5 m/s instead of 4.
# `consfast`: the same margins at the default cruise speed (4 m/s).
MARGINS=(--shadow-set perception.inflate_m=1.2 --shadow-set expert.pass_margin_m=1.6
         --shadow-set expert.reflex_inflate_m=0.8)
CONS=("${MARGINS[@]}" --shadow-set expert.cruise_speed_mps=3.5)
fly() {  # VARIANT KIND HEADING_SEED ROLLOUTS TAKEOVER_M
  local v=$1 kind=$2 dir="$OUT/$1/$2"
  local extra=()
  case $v in
    ctl) ;;
    cons) extra=("${CONS[@]}") ;;
    consfast) extra=("${MARGINS[@]}") ;;
    *) echo "unknown variant $v"; exit 2 ;;
  esac
  [ -f "$dir/data/manifest.json" ] && return 0
  rm -rf "$dir"; mkdir -p "$OUT/$v"
  stamp "$v $kind flights start"
  $PILOT eval --camera-px 224 --models "$(realpath models/gril_int8.onnx)" --sha256 "$SHIP_SHA" --task stationary --start-set train \
    --starts 24 --rollouts "$4" --heading-seed "$3" --seed 7 --jobs 2 --no-gaze-strips --out "$(realpath -m "$dir/report")" \
    --collect "$(realpath -m "$dir/data")" --search-rule turn-memory --takeover-clearance-m "$5" \
    --collect-note "2026-12-22 conservative-expert study: $v $kind" "${extra[@]}" > "$dir.log" 2>&1
  stamp "$v $kind flights done"
}
for v in "$@"; do
  fly "$v" onpolicy 9000 2 0.0
  fly "$v" mixed 101 1 2.0
done
while [ ! -f data/demos/manifest.json ]; do sleep 10; done
[ -f "$OUT/import/best.pt" ] || { stamp "import start"; $PY -m gril_train import-onnx models/gril_fp32.onnx --data data/demos --out "$OUT/import"; stamp "import done"; }
for v in "$@"; do
  M="$OUT/$v/model"
  if [ ! -f "$M/gril_int8.onnx" ]; then
    stamp "$v train start"
    $PY -m gril_train build --method gril --out "$M" --runs "$M/runs" --run-name "gril_$v" \
      --data data/demos --data "$OUT/$v/onpolicy/data@3" --data "$OUT/$v/mixed/data@3" \
      --init "$OUT/import/best.pt" --set train.epochs=1 --set train.sample_budget=0 \
      --set train.max_train_samples=40000 --set train.lr=0.00015 --set train.threads=2 --set train.progress=false \
      --set model.context=turn_memory+body_velocity --set model.context_gain=8 > "$M.log" 2>&1
    stamp "$v train done"
  fi
done
for v in "$@"; do
  measure "$OUT/$v/model/gril_int8.onnx" "$OUT/$v/measure"
done
