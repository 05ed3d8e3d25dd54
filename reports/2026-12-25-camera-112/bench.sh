#!/usr/bin/env bash
# The issue-15 rollout benchmark (4 evaluation starts x 1 rollout, stationary, the shipped GRIL)
# at both cameras and 2 and 3 jobs, alternating, RUNS times each; then a perf profile of one
# 112 px run (1 job) when perf is there. Usage: bash reports/2026-12-25-camera-112/bench.sh [OUT] [RUNS]
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
cd "$root"
out="${1:-/tmp/camera-112-bench}"
runs="${2:-3}"
fig="$root/reports/2026-12-25-camera-112/figures"
cargo build --release --workspace --bins -q
mkdir -p "$out" "$fig"
for i in $(seq 1 "$runs"); do
  for px in 112 224; do
    for jobs in 2 3; do
      d="$out/b${px}_j${jobs}_$i"
      rm -rf "$d"
      RUST_LOG=error target/release/gril-pilot eval --camera-px "$px" --models models/gril_int8.onnx \
          --task stationary --starts 4 --rollouts 1 --jobs "$jobs" --no-gaze-strips --out "$d" 2>&1 \
          | grep throughput | sed "s|^|${px} px, run $i: |"
    done
  done
done | tee "$fig/bench.txt"
# The same flights at every job count and run (results.csv without wall_s).
for d in "$out"/b*; do
  cut -d, -f1-17,19- "$d/results.csv" | md5sum | sed "s|-|$(basename "$d") rows without wall_s|"
done > "$fig/bench_rows.txt"
if command -v perf > /dev/null; then
  perf record -F 1999 -g -o "$out/perf.data" target/release/gril-pilot eval --camera-px 112 \
      --models models/gril_int8.onnx --task stationary --starts 4 --rollouts 1 --jobs 1 --no-gaze-strips \
      --out "$out/perf_eval" > /dev/null 2>&1
  perf report -i "$out/perf.data" --no-children --sort sym --stdio -g none 2>/dev/null \
      | grep -v '^#' | grep '%' | sed -n 1,40p > "$fig/profile_112.txt"
  perf report -i "$out/perf.data" --no-children --sort comm --stdio -g none 2>/dev/null \
      | grep -v '^#' | grep '%' > "$fig/profile_112_threads.txt"
fi
