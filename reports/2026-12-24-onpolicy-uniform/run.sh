#!/usr/bin/env bash
# The same on-policy protocol for all four methods (issue 14: "the same protocol for all four
# methods, so the comparison stays fair"), resumable, breadth-first (every method finishes round r
# before any starts round r + 1, so wherever it stops the four rows are comparable):
#   reports/2026-12-24-onpolicy-uniform/run.sh [RUNS_DIR] [ROUNDS]
# Round 0 of each method is its offline model of Table 1's paper-protocol group, all four trained
# at a03d204 with the same recipe on the same 270-episode demonstrations: models/offline/, whose
# hashes tests/shipped_models.rs checks against its MODELS.md (the loops record each round's
# hash in dagger.csv). Every round then uses the final recipe
# of the shipped GRIL's lineage (training/regenerate_onpolicy_gril.sh step 8), unchanged per method:
#   48 measurement flights (24 training starts x 2, heading seed 9000), 24 mixed flights with the
#   expert taking over within 2 m of a tree (beta 0), the shadow expert's turn-memory search labels,
#   the context turn_memory+body_velocity at gain 8; round 1 trains from scratch on the
#   demonstrations + the on-policy data (116,000 samples, the offline budget), later rounds
#   fine-tune the previous round's weights (40,000 samples, lr 1.5e-4); on-policy sets weigh 3.
# Needs data/demos (gril-sim demos --task stationary --starts train --episodes 270 --seed 2).
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
runs="$(realpath -m "${1:-$repo/../exp/uniform}")"
rounds="${2:-3}"
cd "$repo"
bash training/setup_venv.sh
cargo build --release --workspace --bins
py=training/.venv/bin/python
export RUST_LOG="${RUST_LOG:-warn}"
[[ -f data/demos/manifest.json ]] || target/release/gril-sim demos --task stationary --starts train \
    --episodes 270 --seed 2 --out data/demos
recipe=(--measure-rollouts 2 --mixed-rollouts 1 --beta0 0.0 --takeover-clearance-m 2.0
        --search-rule turn-memory --set model.context=turn_memory+body_velocity --set model.context_gain=8)
for r in $(seq 1 "$rounds"); do
    for m in gril bc cgl agil; do
        echo "== $(date -u +%H:%M:%S) $m: rounds 1-$r =="
        "$py" -m gril_train dagger --camera-px 224 --method "$m" --demos data/demos --out "$runs/$m" --rounds "$r" \
            --round0-model "models/offline/${m}_int8.onnx" "${recipe[@]}"
    done
done
echo "loops: $runs/{gril,bc,cgl,agil}/dagger.csv"
