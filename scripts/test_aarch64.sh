#!/usr/bin/env bash
# The pilot's library tests built for aarch64 (the ARM companion computers' architecture) and run
# under qemu-aarch64 user emulation, on an x86_64 machine: the int8 kernels (the `sdot` pointwise
# kernel and the portable paths), the recorded output bits of the shipped model (the same bits as
# on x86), every library test.
#   bash scripts/test_aarch64.sh [extra cargo test args]      (cold: about 13 min on 2 cores)
# Installs what it needs when missing: Debian's gcc-aarch64-linux-gnu, libc6-dev-arm64-cross and
# qemu-user (apt-get, as root) and the Rust target (rustup). Not part of .ci/run (too long cold).
set -euo pipefail
cd "$(dirname "$0")/.."
need=()
command -v aarch64-linux-gnu-gcc >/dev/null || need+=(gcc-aarch64-linux-gnu libc6-dev-arm64-cross)
command -v qemu-aarch64 >/dev/null || need+=(qemu-user)
if [ ${#need[@]} -gt 0 ]; then
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}"
fi
rustup target list --installed | grep -q '^aarch64-unknown-linux-gnu$' || rustup target add aarch64-unknown-linux-gnu
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_RUNNER="qemu-aarch64 -L /usr/aarch64-linux-gnu"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target/aarch64}"
# A deployment build: no simulator; the DCT-scaled JPEG decoder (libjpeg-turbo, built by the
# cross C compiler) included. First on an emulated CPU with the dot-product extension (qemu's
# "max": the int8 pointwise op's `sdot` kernel against the portable path and the recorded bits),
# then the int8 tests again on a Cortex-A72 (Raspberry Pi 4: no dot product, portable paths).
args=(--release --target aarch64-unknown-linux-gnu -p gril-pilot --no-default-features --features jpeg-dct-scaling --lib)
# The deployment binary itself (what a companion computer runs), built without the simulator.
cargo build --release --target aarch64-unknown-linux-gnu -p gril-pilot --no-default-features \
    --features jpeg-dct-scaling --bin gril-pilot
target_bin="$CARGO_TARGET_DIR/aarch64-unknown-linux-gnu/release/gril-pilot"
QEMU_CPU=max qemu-aarch64 -L /usr/aarch64-linux-gnu "$target_bin" --version
QEMU_CPU=max cargo test "${args[@]}" "$@"
QEMU_CPU=cortex-a72 cargo test "${args[@]}" -- int8::
