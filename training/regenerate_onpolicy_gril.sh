#!/usr/bin/env bash
# Regenerates the on-policy GRIL models with a context input (reports/2026-12-16-context), step by
# step exactly as they were made, resumable (a step whose output exists is skipped):
#   training/regenerate_onpolicy_gril.sh [RUNS_DIR]        (default training/runs)
#
#  0. demonstrations data/demos (gril-sim demos, 270 episodes, seed 2; dataset 7f39bb84...)
#  1. the offline GRIL (trained on the demonstrations only: the gril_int8.onnx shipped before this
#     one, sha256 e0ae5df3...) is round 0; DAgger rounds 1-3 without a context: RUNS/dagger_gril
#     (reports/2026-12-16-dagger)
#  2. r4ctx:  round 3 fine-tuned with the turn-memory context (gain 1), 40k samples
#  3. its 24 training-start flights, labelled (RUNS/dagger_ctx/round1)
#  4. r4ctx8: round 3 fine-tuned with the turn memory at gain 8, plus step 3's flights
#  5. its flights: pure policy, then with the expert taking over within 2 m of a tree
#     (RUNS/dagger_ctx8/round1)
#  6. r5vel:  r4ctx8 fine-tuned with turn memory + body velocity, plus step 5's flights
#  7. DAgger from r5vel, 2 rounds, expert takeover at 2 m (RUNS/dagger_vel)
#  8. DAgger from step 7's round 1 (the model shipped on 2026-12-16; its weights imported from
#     its fp32 ONNX, as they were on 2026-12-18 when the checkpoint was gone) with the shadow
#     expert's turn-memory search rule, 48 measurement rollouts per round (RUNS/dagger_mem;
#     reports/2026-12-18-memory-rule)
#
# About 5.5 hours on 2 cores (steps 1, 7 and 8 are most of it). Every flight is lockstep SITL on the
# training starts only; the evaluation starts are never used here.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$(cd "$here/.." && pwd)"
cd "$root"
runs="${1:-training/runs}"
py="$here/.venv/bin/python"
pilot="$root/target/release/gril-pilot"
"$here/setup_venv.sh"
cargo build --release --workspace --bins
export RUST_LOG="${RUST_LOG:-warn}"

# 0. Demonstrations.
[[ -f data/demos/manifest.json ]] || target/release/gril-sim demos --task stationary --starts train \
    --episodes 270 --seed 2 --out data/demos

# 1. The offline GRIL (the recipe of training/regenerate_models.sh, written outside models/), then
#    DAgger without context (round 1 with mixed flights, rounds 2-3 without, as it was run).
O="$runs/offline_gril"
[[ -f "$O/gril.json" ]] || "$py" -m gril_train build --method gril --data data/demos --out "$O" --runs "$O/runs" \
    --run-name gril_offline
D="$runs/dagger_gril"
r0=(--round0-model "$O/gril_int8.onnx")
"$py" -m gril_train dagger --camera-px 224 --demos data/demos --out "$D" --rounds 1 --jobs 2 "${r0[@]}"
"$py" -m gril_train dagger --camera-px 224 --demos data/demos --out "$D" --rounds 3 --mixed-rollouts 0 --jobs 2 "${r0[@]}"

ft=(--set train.epochs=1 --set train.sample_budget=0 --set train.max_train_samples=40000 --set train.lr=0.00015)
base=(--data data/demos --data "$D/round1/onpolicy@3" --data "$D/round1/mixed@3" --data "$D/round2/onpolicy@3"
      --data "$D/round3/onpolicy@3")

build() {  # NAME INIT [extra args...]
    local name="$1" init="$2"
    shift 2
    [[ -f "$runs/ctx/$name/gril.json" ]] && return 0
    "$py" -m gril_train build --method gril --out "$runs/ctx/$name" --runs "$runs/ctx/$name/runs" \
        --run-name "gril_$name" --init "$init" "${ft[@]}" "$@"
}

fly() {  # MODEL OUT DATA ROLLOUT_HEADING_SEED BETA TAKEOVER_M NOTE
    [[ -f "$3/manifest.json" ]] && return 0
    local sha
    sha="$(sha256sum "$1" | cut -d' ' -f1)"
    "$pilot" eval --camera-px 224 --models "$(realpath "$1")" --sha256 "$sha" --task stationary --start-set train --starts 24 \
        --rollouts 1 --heading-seed "$4" --seed 7 --jobs 2 --no-gaze-strips --out "$(realpath -m "$2")" \
        --collect "$(realpath -m "$3")" --beta "$5" --takeover-clearance-m "$6" --collect-note "$7"
}

# 2-3. Turn memory at gain 1 and its flights.
build r4ctx "$D/round3/runs/gril_round3/best.pt" "${base[@]}" --set model.context=turn_memory --set model.context_gain=1
C="$runs/dagger_ctx/round1"
fly "$runs/ctx/r4ctx/gril_int8.onnx" "$C/measure" "$C/onpolicy" 9000 0.0 0.0 "round 1: measure round 0"

# 4-5. Gain 8, then pure and takeover flights.
build r4ctx8 "$D/round3/runs/gril_round3/best.pt" "${base[@]}" --data "$C/onpolicy@3" \
    --set model.context=turn_memory --set model.context_gain=8
C8="$runs/dagger_ctx8/round1"
fly "$runs/ctx/r4ctx8/gril_int8.onnx" "$C8/measure" "$C8/onpolicy" 9000 0.0 0.0 "round 1: measure round 0"
fly "$runs/ctx/r4ctx8/gril_int8.onnx" "$C8/mixed_report" "$C8/mixed" 101 0.0 2.0 "round 1: mixed, beta 0.0"

# 6. Turn memory + body velocity.
build r5vel "$runs/ctx/r4ctx8/runs/gril_r4ctx8/best.pt" "${base[@]}" --data "$C/onpolicy@3" \
    --data "$C8/onpolicy@3" --data "$C8/mixed@3" --set model.context=turn_memory+body_velocity --set model.context_gain=8

# 7. DAgger from r5vel.
"$py" -m gril_train dagger --camera-px 224 --method gril --demos data/demos --out "$runs/dagger_vel" --rounds 2 \
    --round0-model "$runs/ctx/r5vel/gril_int8.onnx" --round0-init "$runs/ctx/r5vel/runs/gril_r5vel/best.pt" \
    --mixed-rollouts 1 --beta0 0.0 --takeover-clearance-m 2.0 \
    --set model.context=turn_memory+body_velocity --set model.context_gain=8 \
    --extra-data "$D/round1/onpolicy" --extra-data "$D/round1/mixed" --extra-data "$D/round2/onpolicy" \
    --extra-data "$D/round3/onpolicy" --extra-data "$C/onpolicy" --extra-data "$C8/onpolicy" \
    --extra-data "$C8/mixed" --jobs 2
# 8. Turn-memory search labels from the 2026-12-16 shipped model on.
[[ -f "$runs/shipped_gril_import/best.pt" ]] || "$py" -m gril_train import-onnx "$runs/dagger_vel/round1/gril_fp32.onnx" \
    --data data/demos --out "$runs/shipped_gril_import"
"$py" -m gril_train dagger --camera-px 224 --method gril --demos data/demos --out "$runs/dagger_mem" --rounds 3 \
    --round0-model "$runs/dagger_vel/round1/gril_int8.onnx" --round0-init "$runs/shipped_gril_import/best.pt" \
    --measure-rollouts 2 --mixed-rollouts 1 --beta0 0.0 --takeover-clearance-m 2.0 --search-rule turn-memory \
    --set model.context=turn_memory+body_velocity --set model.context_gain=8 --jobs 2
echo "models: $runs/ctx/{r4ctx,r4ctx8,r5vel}/gril_int8.onnx, $runs/dagger_vel/round{1,2}/gril_int8.onnx, $runs/dagger_mem/round{1,2,3}/gril_int8.onnx"
echo "ship one: $py -m gril_train ship --record $runs/dagger_vel/round1/gril.json --made-by '...'"
