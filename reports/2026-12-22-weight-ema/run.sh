#!/usr/bin/env bash
# Issue 14 study: a moving average of the weights (train.ema_decay) in the DAgger fine-tune.
# The protocol of reports/2026-12-22-conservative-expert's `ctl` variant: the shipped GRIL
# (weights imported from models/gril_fp32.onnx) flies the 24 training starts x 2 (heading seed
# 9000, turn-memory search rule) and 24 takeover flights (expert within 2 m of a tree, heading
# seed 101), labelled by the default shadow expert; a fine-tune of the imported weights on the
# demonstrations + both sets (x3), 40k samples, lr 1.5e-4; the 48 measurement rollouts of the
# result (and 48 more on heading seed 9001). Variants: `ctl` (no average: must reproduce the
# recorded ctl model's flights) and `emaD` (average with decay 0.D, e.g. ema999), and `wiseNN`:
# no training, `gril_train blend` of NN % of ctl's weights and (100 - NN) % of the imported
# shipped weights (WiSE-FT; needs ctl first). Then the loop: `loop` runs `gril_train dagger`
# from wise50 with --blend-previous 0.5 for 3 rounds (LOOP_ROUNDS), the flights above as extra data.
# The evaluation starts are not flown. Needs data/demos (README) and release binaries.
# Usage: run.sh OUT_DIR [variants...]   (this report: ctl ema999 wise30 wise50 wise70 loop)
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT="${1:?OUT_DIR}"
shift
PY=training/.venv/bin/python
PILOT=target/release/gril-pilot
export RUST_LOG="${RUST_LOG:-warn}"
mkdir -p "$OUT"
stamp() { echo "$(date -u +%FT%TZ) $*" | tee -a "$OUT/times.log"; }
measure() {  # MODEL OUT_DIR HEADING_SEED
  local model=$1 out=$2 sha
  [ -f "$out/results.csv" ] && return 0
  stamp "measure $model $3 start"
  sha=$(sha256sum "$model" | cut -d' ' -f1)
  $PILOT eval --camera-px 224 --models "$(realpath "$model")" --sha256 "$sha" --task stationary --start-set train \
    --starts 24 --rollouts 2 --heading-seed "$3" --seed 7 --jobs 2 --no-gaze-strips --out "$(realpath -m "$out")" \
    --search-rule turn-memory > "$out.log" 2>&1
  stamp "measure $model $3 done"
}
SHIP_SHA=$(sha256sum models/gril_int8.onnx | cut -d' ' -f1)
fly() {  # KIND HEADING_SEED ROLLOUTS TAKEOVER_M
  local dir="$OUT/flights/$1"
  [ -f "$dir/data/manifest.json" ] && return 0
  rm -rf "$dir"; mkdir -p "$OUT/flights"
  stamp "$1 flights start"
  $PILOT eval --camera-px 224 --models "$(realpath models/gril_int8.onnx)" --sha256 "$SHIP_SHA" --task stationary --start-set train \
    --starts 24 --rollouts "$3" --heading-seed "$2" --seed 7 --jobs 2 --no-gaze-strips --out "$(realpath -m "$dir/report")" \
    --collect "$(realpath -m "$dir/data")" --search-rule turn-memory --takeover-clearance-m "$4" \
    --collect-note "2026-12-22 conservative-expert study: ctl $1" > "$dir.log" 2>&1
  stamp "$1 flights done"
}
fly onpolicy 9000 2 0.0
fly mixed 101 1 2.0
while [ ! -f data/demos/manifest.json ]; do sleep 10; done
[ -f "$OUT/import/best.pt" ] || { stamp "import start"; $PY -m gril_train import-onnx models/gril_fp32.onnx --data data/demos --out "$OUT/import"; stamp "import done"; }
for v in "$@"; do
  M="$OUT/$v/model"; mkdir -p "$OUT/$v"
  ema=()
  case $v in
    ctl) ;;
    ema*) ema=(--set "train.ema_decay=0.${v#ema}") ;;
    wise*)
      nn=${v#wise}
      if [ ! -f "$M/gril_int8.onnx" ]; then
        stamp "$v blend start"
        $PY -m gril_train blend --method gril --member "$OUT/import/best.pt@$((100 - nn))" \
          --member "$OUT/ctl/model/runs/gril_ctl/best.pt@$nn" --out "$M" --runs "$M/runs" --run-name "gril_$v" \
          --data data/demos --data "$OUT/flights/onpolicy/data@3" --data "$OUT/flights/mixed/data@3" > "$M.log" 2>&1
        stamp "$v blend done"
      fi
      measure "$M/gril_int8.onnx" "$OUT/$v/measure" 9000
      [ "$nn" != 50 ] || measure "$M/gril_int8.onnx" "$OUT/$v/measure9001" 9001
      continue ;;
    loop)
      CK=$(ls "$OUT/wise50/model/runs/gril_wise50/best.pt")
      stamp "loop start"
      $PY -m gril_train dagger --camera-px 224 --method gril --demos data/demos --out "$OUT/loop_w50" --rounds "${LOOP_ROUNDS:-3}" \
        --round0-model "$OUT/wise50/model/gril_int8.onnx" --round0-init "$CK" --measure-rollouts 2 \
        --mixed-rollouts 1 --beta0 0.0 --takeover-clearance-m 2.0 --search-rule turn-memory --blend-previous 0.5 \
        --extra-data "$OUT/flights/onpolicy/data" --extra-data "$OUT/flights/mixed/data" \
        --set model.context=turn_memory+body_velocity --set model.context_gain=8 --set train.threads=2 \
        --set train.progress=false --jobs 2 > "$OUT/loop_w50.log" 2>&1
      stamp "loop done"
      continue ;;
    *) echo "unknown variant $v"; exit 2 ;;
  esac
  if [ ! -f "$M/gril_int8.onnx" ]; then
    stamp "$v train start"
    $PY -m gril_train build --method gril --out "$M" --runs "$M/runs" --run-name "gril_$v" \
      --data data/demos --data "$OUT/flights/onpolicy/data@3" --data "$OUT/flights/mixed/data@3" \
      --init "$OUT/import/best.pt" --set train.epochs=1 --set train.sample_budget=0 \
      --set train.max_train_samples=40000 --set train.lr=0.00015 --set train.threads=2 --set train.progress=false \
      --set model.context=turn_memory+body_velocity --set model.context_gain=8 "${ema[@]}" > "$M.log" 2>&1
    stamp "$v train done"
  fi
  measure "$M/gril_int8.onnx" "$OUT/$v/measure" 9000
done
