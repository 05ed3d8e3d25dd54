#!/usr/bin/env bash
# Side-by-side latency of GRIL-shaped models, float and int8, in tract and onnxruntime (issue 7).
#
#   tools/bench_compare.sh [OUT_DIR]
#
# For each size in $SIZES (width:pixels; default the shipped 0.5 @ 96 and the paper's 1.0 @ 224) it
# exports a GRIL-shaped model with random (seeded) weights, quantizes it with the training
# pipeline's recipe (training/src/gril_train/quantize.py, [quant] of configs/default.toml, plus
# $QUANT_SET overrides), then times, on the same files and the same synthetic frames, one thread:
#   onnxruntime f32, onnxruntime int8 (tools/ort_bench.py),
#   tract f32 (as tract-onnx imports it, and with gril_pilot::int8's input table), tract int8 QDQ
#   as tract-onnx imports it, tract int8 with gril_pilot::int8's rewrite (examples/tract_bench.rs).
# Each measurement is repeated $REPEAT times ($RUNS runs after warm-up each); the table gives the
# median p50 (and p90) in ms. Env: RUNS=200 REPEAT=3 SIZES="0.5:96 1.0:224"
# QUANT_SET="quant.per_channel=false".
set -euo pipefail

ROOT="$(cd "$(dirname "$0")/.." && pwd)"
OUT="${1:-/tmp/gril_bench_compare}"
RUNS="${RUNS:-200}"
REPEAT="${REPEAT:-3}"
SIZES="${SIZES:-0.5:96 1.0:224}"
QUANT_SET="${QUANT_SET:-quant.per_channel=false}"
PY="$ROOT/training/.venv/bin/python"
TB="$ROOT/target/release/examples/tract_bench"
mkdir -p "$OUT"
RES="$OUT/results.jsonl"
: > "$RES"

(cd "$ROOT" && cargo build --release --example tract_bench >&2)

{
  echo "cpu: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2- | sed 's/^ //')"
  echo "cores: $(nproc)  features: $(grep -m1 '^flags' /proc/cpuinfo | tr ' ' '\n' | grep -E '^(avx2|fma|avx512f|avx512_vnni|avx_vnni|amx_int8|amx_bf16)$' | tr '\n' ' ')"
  echo "load average at start: $(cut -d' ' -f1-3 /proc/loadavg)"
  echo "onnxruntime $("$PY" -c 'import onnxruntime; print(onnxruntime.__version__)'), tract-onnx $(grep -A1 'name = "tract-onnx"' "$ROOT/Cargo.lock" | sed -n 's/version = "\(.*\)"/\1/p')"
  echo "recipe overrides: $QUANT_SET"
} | tee "$OUT/machine.txt"

for spec in $SIZES; do
  width="${spec%%:*}"; size="${spec##*:}"
  tag="gril_$("$PY" -c "print(f'{float($width):g}')")_${size}"
  set_args=()
  for s in $QUANT_SET; do set_args+=(--set "$s"); done
  "$PY" "$ROOT/tools/bench_models.py" --size "$size" --width "$width" --out "$OUT" "${set_args[@]}" \
    > "$OUT/${tag}_make.json"
  fp="$OUT/${tag}_fp32.onnx"; q8="$OUT/${tag}_int8.onnx"; frames="$OUT/frames_${size}.npy"
  for r in $(seq "$REPEAT"); do
    for m in "$fp" "$q8"; do
      "$PY" "$ROOT/tools/ort_bench.py" "$m" --runs "$RUNS" --frames "$frames" \
        | sed "s/^{/{\"tag\":\"$tag\",\"repeat\":$r,/" >> "$RES"
    done
    "$TB" "$fp" --mode both --runs "$RUNS" --frames "$frames" \
      | sed "s/^{/{\"tag\":\"$tag\",\"repeat\":$r,\"kind\":\"fp32\",/" >> "$RES"
    "$TB" "$q8" --mode both --runs "$RUNS" --frames "$frames" --reference "$fp" \
      | sed "s/^{/{\"tag\":\"$tag\",\"repeat\":$r,\"kind\":\"int8\",/" >> "$RES"
  done
  echo "load average after $tag: $(cut -d' ' -f1-3 /proc/loadavg)" | tee -a "$OUT/machine.txt"
done

"$PY" - "$RES" "$OUT" <<'EOF'
import json, statistics, sys
from pathlib import Path
res = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
out = Path(sys.argv[2])
def med(rows, key):
    v = [r[key] for r in rows if r.get(key) is not None]
    return statistics.median(v) if v else float("nan")
def pick(tag, engine, model_kind, mode=None):
    rows = []
    for r in res:
        if r["tag"] != tag or r["engine"] != engine:
            continue
        kind = r.get("kind") or ("int8" if r["model"].endswith("_int8.onnx") else "fp32")
        if kind != model_kind or (mode and r.get("mode") != mode):
            continue
        rows.append(r)
    return rows
print()
print("| model | tract f32 | tract f32 (input table) | tract int8 (QDQ as imported) | tract int8 (gril_pilot::int8) | onnxruntime f32 | onnxruntime int8 | tract f32 / int8 | tract f32 (table) / int8 | tract int8 / ort int8 |")
print("|---|---|---|---|---|---|---|---|---|---|")
acc_lines, mem_lines = [], []
for tag in dict.fromkeys(r["tag"] for r in res):
    tf = pick(tag, "tract", "fp32", "plain"); tt = pick(tag, "tract", "fp32", "int8"); tq = pick(tag, "tract", "int8", "plain")
    tr = pick(tag, "tract", "int8", "int8"); of = pick(tag, "onnxruntime", "fp32"); oq = pick(tag, "onnxruntime", "int8")
    cell = lambda rows: f"{med(rows, 'p50_ms'):.2f} ({med(rows, 'p90_ms'):.2f})"
    print(f"| {tag} | {cell(tf)} | {cell(tt)} | {cell(tq)} | {cell(tr)} | {cell(of)} | {cell(oq)} | "
          f"{med(tf, 'p50_ms') / med(tr, 'p50_ms'):.2f}x | {med(tt, 'p50_ms') / med(tr, 'p50_ms'):.2f}x | "
          f"{med(tr, 'p50_ms') / med(oq, 'p50_ms'):.2f}x |")
    mem_lines.append(f"{tag}: load ms tract f32 {med(tf, 'load_ms'):.0f}, tract int8 rewrite {med(tr, 'load_ms'):.0f}, "
                     f"ort int8 {med(oq, 'load_ms'):.0f}; peak RSS MiB tract f32 {med(tf, 'peak_rss_mib'):.0f}, "
                     f"tract int8 (process loaded QDQ + rewritten + float reference) {med(tr, 'peak_rss_mib'):.0f}, "
                     f"ort int8 {med(oq, 'peak_rss_mib'):.0f}; rewrite: {tr[0]['rewrite'] if tr else '-'}")
    make = json.loads((out / f"{tag}_make.json").read_text())
    e = make["ort_int8_vs_float"]
    d = tr[0]["max_abs_diff_vs_ref"] if tr else None
    s = tr[0]["ref_std"] if tr else None
    acc_lines.append(f"{tag}: int8 vs float on {int(e['frames'])} frames: onnxruntime max|d| action "
                     f"{e['action_max_abs_diff']:.4f} (mean {e['action_mean_abs_diff']:.4f}), gaze "
                     f"{e['gaze_max_abs_diff']:.4f} (mean {e['gaze_mean_abs_diff']:.4f}); tract rewrite max|d| "
                     f"action {d[0] if d else float('nan'):.4f}, gaze {d[1] if d else float('nan'):.4f}; "
                     f"float outputs' spread over frames (std) action {s[0] if s else float('nan'):.4f}, gaze {s[1] if s else float('nan'):.4f}")
print()
print("p50 (p90) ms, medians over repeats, one thread.")
for l in mem_lines + acc_lines:
    print("- " + l)
EOF
