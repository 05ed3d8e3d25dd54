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

# The venv install (pip: mostly download and unpacking, about 2 minutes cold) runs beside the
# Rust builds below, which need all the CPU; nothing before the tests uses it. Its output is
# printed when it is waited for.
echo "== python venv (training + pymavlink), installed once and reused: beside the builds =="
venv_log="$(mktemp)"
bash training/setup_venv.sh >"$venv_log" 2>&1 &
venv_pid=$!
trap 'kill "$venv_pid" 2>/dev/null || true' EXIT
wait_venv() {
    local rc=0
    wait "$venv_pid" || rc=$?
    echo "== python venv (training + pymavlink): its install log =="
    cat "$venv_log"
    rm -f "$venv_log"
    if (( rc != 0 )); then
        echo "test.sh: the training venv could not be set up (exit $rc)" >&2
        exit 1
    fi
}
export GRIL_PYTHON="$PWD/training/.venv/bin/python"
# The Ray campaign tests (training/tests/test_campaign.py) must run here, not skip.
export GRIL_CAMPAIGN_TEST=1

echo "== deployment build (release, no simulator: what a companion computer runs) =="
# Built first: the workspace build below then links the simulator build of the same binary, which
# the tests use (the dependencies are shared; this costs about a minute for gril-pilot itself).
cargo build --release -p gril-pilot --no-default-features --features jpeg-dct-scaling --bin gril-pilot -j "$jobs"

echo "== build (release) =="
cargo build --release --workspace --bins -j "$jobs"

wait_venv
trap - EXIT

echo "== rust tests =="
# Every test binary is built once, then the scenarios against real ArduCopter SITL
# (hil_tests/ardupilot.rs: three real-time processes per flight, mostly waiting on the wall
# clock, about 7 minutes) run beside the rest of the suite instead of after it. Without an
# ArduCopter SITL build they skip with a message, as before.
cargo test --release --workspace -j "$jobs" --no-run
ap_bin="$(cargo test --release -p gril-pilot --test ardupilot --no-run --message-format=json 2>/dev/null \
    | "$GRIL_PYTHON" -c 'import json, sys
for line in sys.stdin:
    m = json.loads(line)
    t = m.get("target") or {}
    if m.get("executable") and t.get("name") == "ardupilot" and t.get("kind") == ["test"]:
        print(m["executable"])')"
[[ -x "$ap_bin" ]] || { echo "test.sh: the ardupilot test binary was not found" >&2; exit 1; }
ap_log="$(mktemp)"
"$ap_bin" --test-threads=1 >"$ap_log" 2>&1 &
ap_pid=$!
trap 'kill "$ap_pid" 2>/dev/null || true' EXIT
# The rest: every library, binary, integration and doc test of the workspace but that binary.
mapfile -t others < <(cargo metadata --format-version 1 --no-deps \
    | "$GRIL_PYTHON" -c 'import json, sys
for p in json.load(sys.stdin)["packages"]:
    for t in p["targets"]:
        if t["kind"] == ["test"] and t["name"] != "ardupilot":
            print("--test=" + t["name"])')
rc=0
cargo test --release --workspace -j "$jobs" --lib --bins "${others[@]}" -- --test-threads=2 || rc=$?
cargo test --release --workspace -j "$jobs" --doc -- --test-threads=2 || rc=$?
if (( rc != 0 )); then
    echo "test.sh: rust tests failed (exit $rc)" >&2
    exit 1
fi

echo "== python tests =="
"$GRIL_PYTHON" -m pytest -p no:cacheprovider training/tests hil_tests

ap_rc=0
wait "$ap_pid" || ap_rc=$?
trap - EXIT
echo "== rust tests: real ArduCopter SITL (hil_tests/ardupilot.rs, run beside the above) =="
cat "$ap_log"
rm -f "$ap_log"
if (( ap_rc != 0 )); then
    echo "test.sh: the real ArduCopter SITL scenarios failed (exit $ap_rc)" >&2
    exit 1
fi
