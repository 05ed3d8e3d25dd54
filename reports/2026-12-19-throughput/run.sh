#!/usr/bin/env bash
# Regenerates this report's figures on the current machine (about 5 minutes on 2 cores):
#   reports/2026-12-19-throughput/run.sh [OUT_DIR] [BASELINE_BIN_DIR]
# BASELINE_BIN_DIR: gril-pilot and gril-sim built from an older commit (e.g. e890b5e, in a git
# worktree), flown side by side with the current build on the same rollouts.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
out="${1:-/tmp/throughput}"
base="${2:-}"
cd "$root"
cargo build --release --workspace --bins
mkdir -p "$out"
export RUST_LOG=warn
bins=("$root/target/release")
[[ -n "$base" ]] && bins=("$base" "$root/target/release")
{
    grep -m1 "model name" /proc/cpuinfo
    nproc
    uptime
} > "$out/machine.txt"
for b in "${bins[@]}"; do
    tag="$(basename "$(dirname "$b")")_$(basename "$b")"
    "$b/gril-sim" bench --frames 300 --sim-seconds 20 > "$out/sim_bench_$tag.txt" 2>&1
    # Pilot stages on 640x480 JPEGs: full decode, then DCT-scaled decode (new builds only).
    "$b/gril-pilot" bench --model models/gril_int8.onnx --frames 500 --jpeg-dct-min-ratio 0 > "$out/pilot_bench_full_$tag.txt" 2>&1 \
        || "$b/gril-pilot" bench --model models/gril_int8.onnx --frames 500 > "$out/pilot_bench_full_$tag.txt" 2>&1
    "$b/gril-pilot" bench --model models/gril_int8.onnx --frames 500 > "$out/pilot_bench_default_$tag.txt" 2>&1
done
# The rollout benchmark: 4 evaluation starts x 1 rollout, stationary, lockstep, 2 jobs, twice
# per build, alternating; rows must be equal field for field except wall_s.
for rep in 1 2; do
    for b in "${bins[@]}"; do
        tag="$(basename "$(dirname "$b")")_$(basename "$b")_$rep"
        /usr/bin/time -f "%e s wall, %U s user, %S s sys" -o "$out/time_$tag.txt" \
            "$b/gril-pilot" eval --camera-px 224 --models models/gril_int8.onnx --task stationary --starts 4 \
            --rollouts 1 --jobs 2 --no-gaze-strips --out "$out/eval_$tag" > "$out/eval_$tag.log" 2>&1
    done
done
for d in "$out"/eval_*_1 "$out"/eval_*_2; do
    [[ -d "$d" ]] && cut -d, -f1-17,19- "$d/results.csv" | md5sum | sed "s|-|$d rows without wall_s|"
done | tee "$out/rows.txt"
# One profile of the current build (perf, if installed): where the CPU time of a rollout goes.
if command -v perf > /dev/null; then
    perf record -F 499 -o "$out/perf.data" target/release/gril-pilot eval --camera-px 224 --models models/gril_int8.onnx \
        --task stationary --starts 4 --rollouts 1 --jobs 1 --no-gaze-strips --out "$out/eval_perf" > /dev/null 2>&1
    perf report -i "$out/perf.data" --no-children --sort comm,symbol --stdio 2>/dev/null \
        | python3 "$root/reports/2026-12-19-throughput/profile_summary.py" > "$out/profile.txt"
fi
echo "figures in $out"
