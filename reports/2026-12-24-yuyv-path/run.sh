#!/usr/bin/env bash
# The pilot's frame path on a raw YUYV camera against an MJPEG one (issue 15):
#   reports/2026-12-24-yuyv-path/run.sh [OUT]   (default: figures/ next to this script)
# Three alternating runs of `gril-pilot bench` on the same 16 synthetic 640x480 scenes, shipped
# GRIL int8 (96 x 96 input): JPEG (quality 85, 1/4 DCT scale), YUYV with the 4x4 box
# (camera.jpeg_dct_min_ratio = 3, the default) and YUYV converted in full (ratio 0: what the
# V4L2 source did before).
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
out="$(realpath -m "${1:-$here/figures}")"
cd "$here/../.."
cargo build --release --bin gril-pilot
mkdir -p "$out"
bench() { target/release/gril-pilot bench --model models/gril_int8.onnx "$@"; }
for i in 1 2 3; do
    bench --frames 1000 --input jpeg > "$out/jpeg_$i.txt" 2>&1
    bench --frames 1000 --input yuyv > "$out/yuyv_box_$i.txt" 2>&1
    bench --frames 300 --input yuyv --jpeg-dct-min-ratio 0 > "$out/yuyv_full_$i.txt" 2>&1
done
rm -f "$out/summary.txt"
for f in "$out"/{jpeg,yuyv_box,yuyv_full}_*.txt; do
    printf '%-16s' "$(basename "$f" .txt)"
    grep -E '^  (decode|resize|inference) +[0-9]' "$f" | awk '{printf "  %s p50 %s ms", $1, $3}'
    echo
done | tee "$out/summary.txt"
