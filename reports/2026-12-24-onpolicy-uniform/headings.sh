#!/usr/bin/env bash
# Flies each method's round-R model of the uniform protocol from the 24 training starts on three
# more heading sets (seeds 9001-9003; the loops' own measurement is seed 9000), 48 flights per set,
# so the comparison of the last round rests on 192 flights per method instead of 48:
#   reports/2026-12-24-onpolicy-uniform/headings.sh [RUNS_DIR] [ROUND]
# (SEEDS="9001" flies a subset of the sets, METHODS="gril bc" a subset of the methods.)
# The flights are the loop's measurement flights (its recorded loop.json options) with another
# heading seed. Appends one row per (method, set) to headings.csv next to this script (resumable: a finished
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
    for m in ${METHODS:-gril bc cgl agil}; do
        model="$runs/$m/round$round/${m}_int8.onnx"
        [[ -f "$model" ]] || { echo "headings.sh: $model missing (run.sh $runs $round first)" >&2; exit 1; }
        sha="$(sha256sum "$model" | cut -d' ' -f1)"
        out="$runs/headings/${m}_round${round}_seed$seed"
        if [[ ! -f "$out/results.csv" ]]; then
            mkdir -p "$out"
            # The loop's own measurement (task, starts, rollouts, world seed, jobs, search rule, time
            # limit, camera), read from the options it recorded, with only the heading seed changed.
            mapfile -t flags < <(python3 -c '
import json, sys
a = json.load(open(sys.argv[1]))
for f in ["--task", a["task"], "--starts", a["starts"], "--rollouts", a["measure_rollouts"],
          "--seed", a["world_seed"], "--jobs", a["jobs"], "--search-rule", a["search_rule"],
          "--max-time-s", a["max_time_s"], "--camera-px", a["camera_px"]]:
    print(f)' "$runs/$m/loop.json")
            target/release/gril-pilot eval --models "$model" --sha256 "$sha" --start-set train \
                --heading-seed "$seed" --no-gaze-strips "${flags[@]}" --out "$out" > "$out.log" 2>&1
        fi
        grep -q "^$m,$round,$sha,$seed," "$csv" && continue
        count() { tail -n +2 "$out/results.csv" | cut -d, -f7 | grep -cx "$1" || true; }
        n="$(tail -n +2 "$out/results.csv" | wc -l)"
        echo "$m,$round,$sha,$seed,$n,$(count reached),$(count collision),$(count timeout)" | tee -a "$csv"
    done
done
