#!/usr/bin/env bash
# The full test suite, from a fresh clone: installs what it needs, then runs every test.
#   Rust: unit tests, property tests, SITL tests (hil_tests/) against the simulated flight stack,
#         in release (inference and rendering are 10-100x slower unoptimized).
#   Python: the training pipeline (training/tests) and the interoperability checks that use
#         real third-party MAVLink tooling (pymavlink): hil_tests/*.py.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TERM_COLOR=never
jobs="${CARGO_BUILD_JOBS:-$(nproc)}"

echo "== python venv (training + pymavlink), installed once and reused =="
bash training/setup_venv.sh
export GRIL_PYTHON="$PWD/training/.venv/bin/python"
# The Ray campaign tests (training/tests/test_campaign.py) must run here, not skip.
export GRIL_CAMPAIGN_TEST=1

echo "== build (release) =="
cargo build --release --workspace --bins -j "$jobs"

echo "== rust tests =="
cargo test --release --workspace -j "$jobs" -- --test-threads=2

echo "== python tests =="
"$GRIL_PYTHON" -m pytest -p no:cacheprovider training/tests hil_tests
