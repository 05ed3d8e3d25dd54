#!/usr/bin/env bash
# Flies each method's round-R model of the uniform protocol from the 24 training starts on three
# more heading sets (seeds 9001-9003; the loops' own measurement is seed 9000), 48 flights per set,
# so the comparison of the last round rests on 192 flights per method instead of 48:
#   reports/2026-12-24-onpolicy-uniform/headings.sh [RUNS_DIR] [ROUND]
# (SEEDS="9001" flies a subset of the sets.)
# Appends one row per (method, set) to headings.csv next to this script (resumable: a finished
# flight folder is not flown again); the flights themselves stay in RUNS_DIR/headings/.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/../.." && pwd)"
runs="$(realpath -m "${1:-$repo/../exp/uniform}")"
round="${2:-3}"
cd "$repo"
cargo build --release --bin gril-pilot
export RUST_LOG="${RUST_LOG:-warn}"
csv="$here/headings.csv"
[[ -f "$csv" ]] || echo "method,round,model_sha256,heading_seed,rollouts,reached,collision,timeout" > "$csv"
for seed in ${SEEDS:-9001 9002 9003}; do
    for m in gril bc cgl agil; do
        model="$runs/$m/round$round/${m}_int8.onnx"
        [[ -f "$model" ]] || { echo "headings.sh: $model missing (run.sh $runs $round first)" >&2; exit 1; }
        sha="$(sha256sum "$model" | cut -d' ' -f1)"
        out="$runs/headings/${m}_round${round}_seed$seed"
        if [[ ! -f "$out/results.csv" ]]; then
            mkdir -p "$out"
            target/release/gril-pilot eval --models "$model" --sha256 "$sha" --task stationary \
                --start-set train --starts 24 --rollouts 2 --heading-seed "$seed" --seed 7 --jobs 3 \
                --no-gaze-strips --max-time-s 60 --search-rule turn-memory --out "$out" > "$out.log" 2>&1
        fi
        grep -q "^$m,$round,$sha,$seed," "$csv" && continue
        count() { tail -n +2 "$out/results.csv" | cut -d, -f7 | grep -cx "$1" || true; }
        n="$(tail -n +2 "$out/results.csv" | wc -l)"
        echo "$m,$round,$sha,$seed,$n,$(count reached),$(count collision),$(count timeout)" | tee -a "$csv"
    done
done
