#!/usr/bin/env bash
# Regenerates this report's figures (about 20 minutes on 2 idle cores):
#   reports/2026-12-22-camera-px/run.sh [OUT_DIR]
# The shipped GRIL (int8) flown from the simulated camera at 224 (the reports' frames), 112 and
# 96 px: 1. closed loop on the 24 training starts, 48 rollouts on each of two heading seeds
# (9000, 9001); 2. the throughput benchmark (4 evaluation starts x 1 rollout, stationary) at
# 2 and 3 jobs; 3. a perf profile of one 112 px rollout set.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
out="${1:-/tmp/camera-px}"
cd "$root"
cargo build --release --workspace --bins
mkdir -p "$out"
export RUST_LOG=warn
pilot="$root/target/release/gril-pilot"
model=models/gril_int8.onnx
{
    grep -m1 "model name" /proc/cpuinfo
    nproc
    uptime
} > "$out/machine.txt"
"$root/target/release/gril-sim" bench --frames 300 --sim-seconds 20 > "$out/sim_bench.txt" 2>&1
# 1. Closed loop on the training starts (every learning choice is judged there).
for px in 224 112 96; do
    for seed in 9000 9001; do
        "$pilot" eval --models "$model" --task stationary --start-set train --starts 24 --rollouts 2 \
            --heading-seed "$seed" --seed 7 --camera-px "$px" --no-gaze-strips \
            --out "$out/train_${px}_$seed" > "$out/train_${px}_$seed.log" 2>&1
    done
done
# 2. Throughput: the issue's rollout benchmark.
for jobs in 2 3; do
    for px in 224 112; do
        /usr/bin/time -f "%e s wall, %U s user, %S s sys" -o "$out/time_${px}_j$jobs.txt" \
            "$pilot" eval --models "$model" --task stationary --starts 4 --rollouts 1 --jobs "$jobs" \
            --camera-px "$px" --no-gaze-strips --out "$out/bench_${px}_j$jobs" > "$out/bench_${px}_j$jobs.log" 2>&1
    done
done
for d in "$out"/bench_*; do
    [[ -d "$d" ]] && cut -d, -f1-17,19- "$d/results.csv" | md5sum | sed "s|-|$d rows without wall_s|"
done | tee "$out/rows.txt"
# Side measurement (issue 14): a slower mapping, mapping.max_tilt_deg 15 and 17.5 instead of 20,
# from the 112 px camera, heading seed 9000 (compare train_112_9000).
for tilt in 15 17.5; do
    sed "s/^max_tilt_deg = 20.0/max_tilt_deg = $tilt/" config/sitl.toml > "$out/sitl_tilt_$tilt.toml"
    "$pilot" eval --config "$out/sitl_tilt_$tilt.toml" --models "$model" --task stationary --start-set train \
        --starts 24 --rollouts 2 --heading-seed 9000 --seed 7 --camera-px 112 --no-gaze-strips \
        --out "$out/tilt_${tilt}_112_9000" > "$out/tilt_${tilt}_112_9000.log" 2>&1
done
# The Ray campaign's local default (one more worker than the cores) against one per core: the
# shipped GRIL, 24 training starts x 1 rollout, 224 px.
for w in 2 3; do
    rm -rf "$out/campaign_w$w"
    training/.venv/bin/python -m gril_train campaign --out "$out/campaign_w$w" --workers "$w" --no-progress -- \
        --camera-px 224 --models "$model" --task stationary --start-set train --starts 24 --rollouts 1 --heading-seed 9000 \
        --no-gaze-strips > "$out/campaign_w$w.log" 2>&1
done
# 3. Where a 112 px rollout's CPU goes.
if command -v perf > /dev/null; then
    if perf record -F 499 -o "$out/perf.data" "$pilot" eval --models "$model" --task stationary --starts 4 \
        --rollouts 1 --jobs 1 --camera-px 112 --no-gaze-strips --out "$out/eval_perf" > "$out/perf.log" 2>&1; then
        perf report -i "$out/perf.data" --no-children --sort comm,symbol --stdio 2>/dev/null \
            | python3 "$root/reports/2026-12-19-throughput/profile_summary.py" > "$out/profile_112.txt"
    else
        echo "perf record failed, see $out/perf.log" >&2
    fi
    rm -f "$out/perf.data"
fi
python3 "$root/reports/2026-12-22-camera-px/summary.py" "$out" | tee "$out/summary.md"
