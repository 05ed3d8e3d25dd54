#!/usr/bin/env bash
# Regenerates this report: (1) tools/bench_compare.sh (tract f32 / int8, onnxruntime f32 / int8,
# one thread) into OUT/bench_compare; (2) the int8 rewrite of commit BEFORE (default 0ce1c07, the
# head before this work) against this tree's, interleaved with onnxruntime int8, ROUNDS rounds on
# the same ONNX files (OUT/interleaved.jsonl, summary on stdout); (3) the shipped model in the
# pilot's own benchmark, before and after (OUT/pilot_bench_{before,after}.txt).
#   bash reports/2026-12-22-int8-kernels/run.sh [OUT] [BEFORE]        (about 15 minutes)
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
out="$(mkdir -p "${1:-$(dirname "$0")}" && cd "${1:-$(dirname "$0")}" && pwd)"
before="${2:-0ce1c07}"
rounds="${ROUNDS:-3}"
cd "$root"
bash training/setup_venv.sh >/dev/null
py="$root/training/.venv/bin/python"

RUNS=200 REPEAT=3 bash tools/bench_compare.sh "$out/bench_compare" > "$out/bench_compare.log" 2>&1 || { cat "$out/bench_compare.log"; exit 1; }

# The BEFORE binaries, built from a worktree into this target directory (only the workspace's
# own crates rebuild), copied aside; then this tree's, after a touch (cargo would otherwise keep
# the worktree's binary in target/release: the two builds share a fingerprint).
# BEFORE_BINS=DIR (with tract_bench and gril-pilot of BEFORE) skips that build.
mkdir -p "$out/bin"
if [ -n "${BEFORE_BINS:-}" ]; then
  cp "$BEFORE_BINS/tract_bench" "$out/bin/tract_bench_before"
  cp "$BEFORE_BINS/gril-pilot" "$out/bin/gril-pilot_before"
else
  wt="$(mktemp -d)/before"
  git worktree add -q --detach "$wt" "$before"
  (cd "$wt" && CARGO_TARGET_DIR="$root/target" cargo build -q --release --example tract_bench --bin gril-pilot)
  cp target/release/examples/tract_bench "$out/bin/tract_bench_before"
  cp target/release/gril-pilot "$out/bin/gril-pilot_before"
  git worktree remove --force "$wt"
  touch src/lib.rs src/main.rs
fi
cargo build -q --release --example tract_bench --bin gril-pilot
cp target/release/examples/tract_bench "$out/bin/tract_bench_after"
cp target/release/gril-pilot "$out/bin/gril-pilot_after"
grep -q GrilQResidualAdd "$out/bin/tract_bench_after" || { echo "the after binary is not this tree's"; exit 1; }

: > "$out/interleaved.jsonl"
bc="$out/bench_compare"
for r in $(seq "$rounds"); do
  for m in gril_0.5_96:96 gril_1_224:224; do
    tag="${m%%:*}"; px="${m##*:}"
    for who in before after; do
      "$out/bin/tract_bench_$who" "$bc/${tag}_int8.onnx" --mode int8 --runs 300 --frames "$bc/frames_$px.npy" \
        | sed "s/^{/{\"round\":$r,\"tag\":\"$tag\",\"who\":\"$who\",/" >> "$out/interleaved.jsonl"
    done
    "$py" tools/ort_bench.py "$bc/${tag}_int8.onnx" --runs 300 --frames "$bc/frames_$px.npy" \
      | sed "s/^{/{\"round\":$r,\"tag\":\"$tag\",\"who\":\"ort\",/" >> "$out/interleaved.jsonl"
  done
done
for who in before after; do
  "$out/bin/gril-pilot_$who" bench --model models/gril_int8.onnx --frames 1000 > "$out/pilot_bench_$who.txt" 2>&1
done
rm -rf "$out/bin" "$bc"/*.onnx "$bc"/*.npy
"$py" - "$out/interleaved.jsonl" <<'PY'
import json, statistics, sys
rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
for tag in dict.fromkeys(r["tag"] for r in rows):
    p = {w: [r["p50_ms"] for r in rows if r["tag"] == tag and r["who"] == w] for w in ("before", "after", "ort")}
    m = {w: statistics.median(v) for w, v in p.items()}
    cells = " | ".join(" / ".join(f"{x:.3f}" for x in p[w]) for w in ("before", "after", "ort"))
    print(f"| {tag} | {cells} | {m['before'] / m['ort']:.2f}x | {m['after'] / m['ort']:.2f}x |")
PY
