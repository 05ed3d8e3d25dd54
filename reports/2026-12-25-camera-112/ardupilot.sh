#!/usr/bin/env bash
# The shipped GRIL on real ArduCopter SITL (JSON backend, real time) at both cameras: the first
# 10 training starts at their own headings, windless, stationary, 2 flights at once; then the
# table. Usage: GRIL_ARDUPILOT_SITL=DIR bash reports/2026-12-25-camera-112/ardupilot.sh [OUT]
# (about 5-6 min per camera on 2 cores; real-time flights are not bit-reproducible).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
cd "$root"
out="${1:-/tmp/camera-112-ardupilot}"
cargo build --release --workspace --bins -q
mkdir -p "$out" "$here/results"
for px in 112 224; do
  [[ -f "$out/px$px/results.csv" ]] || RUST_LOG=warn target/release/gril-pilot eval --models models/gril_int8.onnx \
      --task stationary --start-set train --starts 10 --rollouts 1 --wind-max-mps 0 --jobs 2 --fc ardupilot \
      --camera-px "$px" --no-gaze-strips --out "$out/px$px" > "$out/px$px.log" 2>&1
  cp "$out/px$px/results.csv" "$here/results/ardupilot_px$px.csv"
done
python3 - "$here" <<'PY' | tee "$here/figures/ardupilot.md"
import csv, sys
from pathlib import Path
res = Path(sys.argv[1]) / "results"
rows = {px: {int(r["start"]): r for r in csv.DictReader(open(res / f"ardupilot_px{px}.csv"))} for px in (112, 224)}
cell = lambda r: f"{r['outcome']}{' ' + r['hit'] if r['hit'] else ''} ({float(r['duration_s']):.1f} s, {float(r['path_length_m']):.0f} m)"
print("| training start | 112 px | 224 px |\n|---|---|---|")
for s in sorted(rows[112]):
    print(f"| train:{s} | {cell(rows[112][s])} | {cell(rows[224][s])} |")
n = {px: sum(r["outcome"] == "reached" for r in rows[px].values()) for px in rows}
print(f"| **reached** | **{n[112]}/{len(rows[112])}** | **{n[224]}/{len(rows[224])}** |")
PY
