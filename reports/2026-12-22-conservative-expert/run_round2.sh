#!/usr/bin/env bash
# Issue 14 study, second round of the conservative-expert variant (run.sh first): the round-1
# model (OUT/cons/model) flies the 24 training starts x 2 (heading seed 9000) and 24 takeover
# flights (2 m, heading seed 102), labelled by the same conservative shadow expert; then a
# fine-tune from its weights on the demonstrations + rounds 1 and 2 (x3), 40k samples, lr
# 1.5e-4; then the 48 measurement rollouts. Usage: run_round2.sh OUT_DIR
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT="${1:?OUT_DIR}"
PY=training/.venv/bin/python
PILOT=target/release/gril-pilot
export RUST_LOG="${RUST_LOG:-warn}"
stamp() { echo "$(date -u +%FT%TZ) $*" | tee -a "$OUT/times.log"; }
. reports/2026-12-22-conservative-expert/measure.sh
CONS=(--shadow-set perception.inflate_m=1.2 --shadow-set expert.pass_margin_m=1.6
      --shadow-set expert.reflex_inflate_m=0.8 --shadow-set expert.cruise_speed_mps=3.5)
R1="$OUT/cons/model/gril_int8.onnx"
R1_SHA=$(sha256sum "$R1" | cut -d' ' -f1)
V=cons2
mkdir -p "$OUT/$V"
fly() {  # KIND HEADING_SEED ROLLOUTS TAKEOVER_M
  local dir="$OUT/$V/$1"
  [ -f "$dir/data/manifest.json" ] && return 0
  rm -rf "$dir"
  stamp "$V $1 flights start"
  $PILOT eval --models "$(realpath "$R1")" --sha256 "$R1_SHA" --task stationary --start-set train \
    --starts 24 --rollouts "$3" --heading-seed "$2" --seed 7 --jobs 2 --no-gaze-strips --out "$(realpath -m "$dir/report")" \
    --collect "$(realpath -m "$dir/data")" --search-rule turn-memory --takeover-clearance-m "$4" \
    --collect-note "2026-12-22 conservative-expert study: round 2 $1" "${CONS[@]}" > "$dir.log" 2>&1
  stamp "$V $1 flights done"
}
fly onpolicy 9000 2 0.0
fly mixed 102 1 2.0
M="$OUT/$V/model"
if [ ! -f "$M/gril_int8.onnx" ]; then
  stamp "$V train start"
  $PY -m gril_train build --method gril --out "$M" --runs "$M/runs" --run-name "gril_$V" \
    --data data/demos --data "$OUT/cons/onpolicy/data@3" --data "$OUT/cons/mixed/data@3" \
    --data "$OUT/$V/onpolicy/data@3" --data "$OUT/$V/mixed/data@3" \
    --init "$OUT/cons/model/runs/gril_cons/best.pt" --set train.epochs=1 --set train.sample_budget=0 \
    --set train.max_train_samples=40000 --set train.lr=0.00015 --set train.threads=2 --set train.progress=false \
    --set model.context=turn_memory+body_velocity --set model.context_gain=8 > "$M.log" 2>&1
  stamp "$V train done"
fi
measure "$M/gril_int8.onnx" "$OUT/$V/measure"
