#!/usr/bin/env bash
# Regenerates this report's figures (about 25 min on 2 cores: a second, C-only build of the pilot):
#   reports/2026-12-23-frame-path/run.sh [OUT]          (default /tmp/frame-path)
# Needs nasm (Debian: apt install nasm) for the SIMD build.
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
cd "$here/../.."
out="$(realpath -m "${1:-/tmp/frame-path}")"
mkdir -p "$out"
command -v nasm >/dev/null || { echo "run.sh: nasm is needed for the SIMD build (apt install nasm)" >&2; exit 1; }
# The same code without libjpeg-turbo's SIMD: a `nasm` that says it is version 0.x makes
# mozjpeg-sys's build skip the SIMD paths, as a machine without nasm does.
shim="$(mktemp -d)"
printf '#!/bin/sh\necho "NASM version 0.0"\n' > "$shim/nasm"
chmod +x "$shim/nasm"
cbuild() { PATH="$shim:$PATH" CARGO_TARGET_DIR="$out/target-c" "$@"; }
cargo build --release -p gril-pilot --bin gril-pilot
cbuild cargo build --release -p gril-pilot --bin gril-pilot
# 1. The same decoded bits on both builds (the recorded digests).
cargo test --release -p gril-pilot --lib scaled_decode_bits 2>&1 | tee "$out/bits_simd.log"
cbuild cargo test --release -p gril-pilot --lib scaled_decode_bits 2>&1 | tee "$out/bits_c.log"
# 2. The pilot's own stages (shipped GRIL, 640x480 JPEG, quality 85), the two builds alternating.
for i in 1 2 3; do
    for b in target "$out/target-c"; do
        echo "== $b"
        "$b/release/gril-pilot" bench --model models/gril_int8.onnx --frames 1000
    done
done 2>&1 | tee "$out/pilot_bench.log"
# 3. libjpeg-turbo alone at 1/1, 1/2, 1/4 and 1/8 scale, qualities 85 and 70, both builds.
cargo bench -p gril-pilot --bench stages -- 'libjpeg_turbo|decode/' --warm-up-time 1 --measurement-time 3 \
    2>&1 | tee "$out/criterion_simd.log"
cbuild cargo bench -p gril-pilot --bench stages -- 'libjpeg_turbo|decode/' --warm-up-time 1 --measurement-time 3 \
    2>&1 | tee "$out/criterion_c.log"
# 4. Where the C build's instructions go at 1/4 and 1/8 scale.
bench="$(ls -t "$out"/target-c/release/deps/stages-* | grep -v '\.d$' | head -n 1)"
for s in 4 8; do
    valgrind --tool=callgrind --callgrind-out-file="$out/cg_1_$s.out" "$bench" \
        --bench "libjpeg_turbo_640x480_q85/1_$s\$" --profile-time 3 >/dev/null 2>&1
    callgrind_annotate "$out/cg_1_$s.out" | sed -n '/file:function/,$p' | head -25 > "$out/callgrind_c_build_scale_1_$s.txt"
done
echo "figures in $out"
