#!/usr/bin/env bash
# Issue 15: the rollout benchmark of this build against a baseline gril-pilot, alternating, and
# the render's instruction count per frame. Usage:
#   bash reports/2026-12-25-shared-renderer/run.sh BASELINE_GRIL_PILOT [OUT] [PAIRS]
# BASELINE_GRIL_PILOT: a gril-pilot built at the commit before (git stash or a worktree at
# 867046d, `cargo build --release -p gril-pilot --bin gril-pilot`).
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
cd "$root"
base="${1:?usage: run.sh BASELINE_GRIL_PILOT [OUT] [PAIRS]}"
out="${2:-/tmp/shared-renderer}"
pairs="${3:-8}"
fig="$root/reports/2026-12-25-shared-renderer/figures"
cargo build --release --workspace --bins -q
cargo build --release -p gril-sim --example render_frames -q
mkdir -p "$out" "$fig"
new="$out/gril-pilot.new"
cp target/release/gril-pilot "$new"
# 4 evaluation starts x 1 rollout, stationary, the shipped GRIL, 112 px, 2 jobs: as
# reports/2026-12-25-camera-112/bench.sh, the two builds one after the other, PAIRS times.
for i in $(seq 1 "$pairs"); do
  for b in base new; do
    bin="$base"; [ "$b" = new ] && bin="$new"
    d="$out/${b}_$i"; rm -rf "$d"
    RUST_LOG=error "$bin" eval --camera-px 112 --models models/gril_int8.onnx --task stationary \
        --starts 4 --rollouts 1 --jobs 2 --no-gaze-strips --out "$d" 2>&1 | grep throughput | sed "s|^|$b $i |"
  done
done > "$fig/ab_rollouts.txt"
for d in "$out"/base_* "$out"/new_*; do
  cut -d, -f1-17,19- "$d/results.csv" | md5sum | sed "s|-|$(basename "$d")|"
done >> "$fig/ab_rollouts.txt"
python3 - "$fig/ab_rollouts.txt" <<'PY'
import re, statistics, sys
t = open(sys.argv[1]).read()
for b in ("base", "new"):
    ms = [float(x) for x in re.findall(rf"^{b} \d+ .*?([0-9.]+) ms CPU per frame", t, re.M)]
    pc = [float(x) for x in re.findall(rf"^{b} \d+ .*?([0-9.]+)x per core", t, re.M)]
    print(f"{b}: CPU per frame median {statistics.median(ms):.2f} ms ({min(ms):.2f}-{max(ms):.2f}), "
          f"real time per core median {statistics.median(pc):.2f}x ({min(pc):.2f}-{max(pc):.2f}), {len(ms)} runs")
PY
# The render alone, instructions per frame (this build's tile size), when valgrind is there.
if command -v valgrind > /dev/null; then
  for px in 112 224; do
    for reps in 0 1; do
      valgrind --tool=callgrind --callgrind-out-file="$out/cg_${px}_$reps.out" \
          target/release/examples/render_frames "$px" "$reps" 2>&1 | grep -E "frames|Collected" | sed "s|^|$px px, reps $reps: |"
    done
  done > "$fig/callgrind_render.txt"
fi
# Where a rollout's CPU goes now (1 job).
if command -v perf > /dev/null; then
  perf record -F 1999 -g -o "$out/perf.data" "$new" eval --camera-px 112 --models models/gril_int8.onnx \
      --task stationary --starts 4 --rollouts 1 --jobs 1 --no-gaze-strips --out "$out/perf_eval" > /dev/null 2>&1
  perf report -i "$out/perf.data" --no-children --sort sym --stdio -g none 2>/dev/null \
      | grep -v '^#' | grep '%' | sed -n 1,40p > "$fig/profile_112.txt"
  perf report -i "$out/perf.data" --no-children --sort comm --stdio -g none 2>/dev/null \
      | grep -v '^#' | grep '%' > "$fig/profile_112_threads.txt"
fi
