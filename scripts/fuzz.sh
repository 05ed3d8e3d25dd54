#!/usr/bin/env bash
# Coverage-guided fuzzing of every parser that reads outside input (fuzz/, cargo-fuzz +
# libFuzzer, AddressSanitizer): the link's receive path, the MJPEG + JPEG camera path, the config
# loader, the model loader, and the simulator's MAVLink input.
#
#   bash scripts/fuzz.sh                 # every target for 30 s (the short run CI can call)
#   bash scripts/fuzz.sh 3600 link_rx    # one target for an hour
#   FUZZ_RUNS=10000000 bash scripts/fuzz.sh 3600   # each target for 10 M executions or an hour,
#                                                  # whichever comes first
#   FUZZ_TIMEOUT_S=30 ...                          # per-input hang limit (default 10 s)
#
# Needs a nightly toolchain (rustup) and cargo-fuzz (`cargo install cargo-fuzz`, installed here
# when missing); without nightly it says so and exits 0. Seeds: fuzz/corpus/<target>/ (committed);
# what a run adds goes to fuzz/corpus_new/<target>/ (not committed); a crash is written to
# fuzz/artifacts/<target>/ and the script exits non-zero: commit the reproducer as a regression
# seed (fuzz/regressions/<target>/, replayed by every run) and fix it. Per-target limits
# (-max_len, memory) are below; a report line per target gives executions, exec/s, coverage.
set -euo pipefail
cd "$(dirname "$0")/.."
seconds="${1:-30}"
runs="${FUZZ_RUNS:--1}"
# Seconds one input may take before libFuzzer calls it a hang (raise it on a machine busy with
# other work: a starved nice-19 fuzzer once timed out on an input that takes 0.9 s under ASan).
timeout_s="${FUZZ_TIMEOUT_S:-10}"
shift || true
targets=("$@")
[ ${#targets[@]} -eq 0 ] && targets=(link_rx mjpeg_frame config_toml model_onnx sim_fc_input)

if ! rustup toolchain list 2>/dev/null | grep -q nightly; then
    echo "fuzz: no nightly toolchain (rustup toolchain install nightly): skipped"
    exit 0
fi
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked
CARGO_BUILD_JOBS="${CARGO_BUILD_JOBS:-$(nproc)}" cargo +nightly fuzz build

declare -A max_len=([link_rx]=8192 [mjpeg_frame]=65536 [config_toml]=8192 [model_onnx]=16384 [sim_fc_input]=8192)
status=0
for t in "${targets[@]}"; do
    seeds="fuzz/corpus/$t"
    work="fuzz/corpus_new/$t"
    regress="fuzz/regressions/$t"
    mkdir -p "$work" "$regress" "fuzz/artifacts/$t"
    # Every committed crash reproducer must pass first.
    if compgen -G "$regress/*" >/dev/null; then
        cargo +nightly fuzz run "$t" "$regress"/* -- -runs=1 >/dev/null 2>&1 || { echo "fuzz: $t: a regression seed fails again"; status=1; }
    fi
    log="fuzz/artifacts/$t/last_run.log"
    set +e
    cargo +nightly fuzz run "$t" "$work" "$seeds" -- \
        -max_total_time="$seconds" -runs="$runs" -max_len="${max_len[$t]}" -rss_limit_mb=2048 -malloc_limit_mb=1024 \
        -timeout="$timeout_s" -print_final_stats=1 -artifact_prefix="fuzz/artifacts/$t/" >"$log" 2>&1
    rc=$?
    set -e
    execs=$(grep -o 'stat::number_of_executed_units: *[0-9]*' "$log" | grep -o '[0-9]*$' || echo "?")
    speed=$(grep -o 'stat::average_exec_per_sec: *[0-9]*' "$log" | grep -o '[0-9]*$' || echo "?")
    cov=$(grep -o 'cov: [0-9]*' "$log" | tail -1 | grep -o '[0-9]*' || echo "?")
    if [ $rc -eq 0 ]; then
        echo "fuzz: $t: $(grep -o 'Done [0-9]* runs in [0-9]* second' "$log" | grep -o '[0-9]* second' || echo "${seconds} s limit"), $execs executions ($speed/s), coverage $cov edges, 0 crashes"
    else
        echo "fuzz: $t: FAILED after $execs executions (rc $rc); see $log and fuzz/artifacts/$t/"
        grep -m3 -E "panicked|ERROR: |SUMMARY" "$log" || true
        status=1
    fi
done
exit $status
