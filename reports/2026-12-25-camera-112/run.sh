#!/usr/bin/env bash
# The shipped GRIL at the 112 px and the 224 px simulated camera, on the sets that judged it
# (training starts, heading sets 9000-9002; held-out starts, 9100 x 2), both tasks, then the
# summary. Usage: bash reports/2026-12-25-camera-112/run.sh [OUT] [CAMERAS]
#   OUT default /tmp/camera-112; CAMERAS default "112 224". Resumable (a set already flown is kept).
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
cd "$root"
out="${1:-/tmp/camera-112}"
cams="${2:-112 224}"
cargo build --release --workspace --bins -q
m=models/gril_int8.onnx
sha="$(sha256sum "$m" | cut -d' ' -f1)"
mkdir -p "$out"
for px in $cams; do
  common=(--camera-px "$px" --models "$m" --sha256 "$sha" --task both --seed 7 --no-gaze-strips
          --max-time-s 60 --search-rule turn-memory)
  for seed in 9000 9001 9002; do
    o="$out/px${px}_train$seed"
    [[ -f "$o/results.csv" ]] || target/release/gril-pilot eval "${common[@]}" --start-set train --starts 24 \
        --rollouts 1 --heading-seed "$seed" --out "$o" > "$o.log" 2>&1
  done
  o="$out/px${px}_holdout9100"
  [[ -f "$o/results.csv" ]] || target/release/gril-pilot eval "${common[@]}" --start-set holdout --starts 24 \
      --rollouts 2 --heading-seed 9100 --out "$o" > "$o.log" 2>&1
done
mkdir -p "$root/reports/2026-12-25-camera-112/figures"
for f in "$out"/px*.log; do echo "$(basename "$f" .log): $(grep throughput "$f")"; done \
    > "$root/reports/2026-12-25-camera-112/figures/throughput.txt"
python3 "$root/reports/2026-12-25-camera-112/summary.py" "$out"
