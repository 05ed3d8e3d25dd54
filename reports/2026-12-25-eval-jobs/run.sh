#!/usr/bin/env bash
# Issue 15's real-time factor as an evaluation runs: the shipped GRIL, 48 lockstep rollouts
# (the 24 training starts x 2, stationary, 112 px, heading seed 9000), with --jobs 2 (the
# rollout benchmark's) and --jobs 3 (`gril-pilot eval`'s default on 2 cores: one more than
# the cores), alternating, PAIRS times. Prints each run's throughput line and an md5 of its
# results.csv rows without the wall-time column (the same flights whatever the job count).
#   bash reports/2026-12-25-eval-jobs/run.sh [OUT] [PAIRS]     (default /tmp/eval-jobs, 3 pairs)
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
cd "$root"
out="$(realpath -m "${1:-/tmp/eval-jobs}")"
pairs="${2:-3}"
cargo build --release -q --workspace --bins
export RUST_LOG="${RUST_LOG:-warn}"
m=models/gril_int8.onnx
mkdir -p "$out"
for p in $(seq 1 "$pairs"); do
  for j in 2 3; do
    d="$out/p${p}_j$j"
    rm -rf "$d"
    target/release/gril-pilot eval --models "$m" --sha256 "$(sha256sum "$m" | cut -d' ' -f1)" --task stationary \
        --start-set train --starts 24 --rollouts 2 --heading-seed 9000 --no-gaze-strips --jobs "$j" \
        --out "$d" > "$d.log" 2>&1
    rows="$(python3 -c "
import csv, hashlib, sys
r = list(csv.DictReader(open(sys.argv[1])))
print(hashlib.md5(repr(sorted(tuple((k, v) for k, v in x.items() if k != 'wall_s') for x in r)).encode()).hexdigest()[:8])
" "$d/results.csv")"
    echo "pair $p jobs $j rows $rows $(grep '^throughput' "$d.log")"
  done
done
