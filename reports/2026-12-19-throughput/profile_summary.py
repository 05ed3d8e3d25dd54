#!/usr/bin/env python3
"""Buckets a `perf report --no-children --sort comm,symbol --stdio` listing into the stages of a
lockstep rollout (render, JPEG encode, JPEG decode, resize, inference, ...), in % of all samples.
Usage: perf report -i perf.data --no-children --sort comm,symbol --stdio | profile_summary.py"""
import re
import sys

BUCKETS = [
    ("model load + int8 rewrite", r"weights_to_i8_grid|rewrite_|ModelPatch|eval_order|prop_consts|into_compact|declutter|Optimizer|tract_onnx::|prost::"),
    ("render", r"gril_sim::render::|Terrain::raymarch|trace_truck|trace_obstacles|World::static_hit|ground_normal|hypot"),
    ("JPEG encode (sim)", r"jpeg::encoder|gril_sim::jpeg::|roundf|transform::fdct"),
    ("JPEG decode (pilot)", r"zune_jpeg|mozjpeg|jpeg_|decode_mcu|idct|ycbcr_to_rgb"),
    ("resize (pilot)", r"camera::resize|horizontal_fixed|vertical_fixed"),
    ("inference", r"gril_pilot::int8|avx2_mmm|fma_mmm|tract_|mmm_|ChannelLut|DequantizeLinear|QIm2col|SimpleState"),
    ("physics + flight stack", r"gril_sim::fc::|gril_sim::vehicle::"),
    ("memory copy/alloc", r"memmove|memset|memcpy|malloc|_int_free|cfree|_int_malloc"),
    ("kernel (sockets, scheduling)", r"\[k\]"),
]

def main():
    totals = {name: 0.0 for name, _ in BUCKETS}
    other = 0.0
    for line in sys.stdin:
        m = re.match(r"\s+([0-9.]+)%\s+(\S+)\s+(.*)", line)
        if not m:
            continue
        pct, sym = float(m.group(1)), m.group(3)
        for name, pat in BUCKETS:
            if re.search(pat, sym):
                totals[name] += pct
                break
        else:
            other += pct
    for name, _ in BUCKETS:
        print(f"{name:32s} {totals[name]:6.1f} %")
    print(f"{'other':32s} {other:6.1f} %")

if __name__ == "__main__":
    main()
