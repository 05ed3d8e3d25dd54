#!/usr/bin/env bash
# Side-by-side speed of two builds, interleaved so that a shared machine's drift hits both alike:
#   reports/2026-12-24-render-rows/run.sh BASELINE_BIN_DIR [OUT_DIR] [PAIRS]
# BASELINE_BIN_DIR holds gril-pilot and gril-sim built from an older commit (this report: 67a5f3d).
# 1. render 224 x 224 on one core (`gril-sim bench`, 300 frames), PAIRS x 2 runs per build: medians
#    and the frame digests (equal digests: the same frames, bit for bit);
# 2. the rollout benchmark (4 evaluation starts x 1 rollout, stationary, lockstep, 2 jobs), PAIRS
#    runs per build: real time per core and CPU per frame from each run's throughput.json, and the
#    md5 of results.csv without wall_s (equal: the same flights, field for field).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
base="${1:?usage: $0 BASELINE_BIN_DIR [OUT_DIR] [PAIRS]}"
out="${2:-/tmp/render_rows}"
pairs="${3:-6}"
cd "$root"
cargo build --release --workspace --bins
mkdir -p "$out"
export RUST_LOG=warn
bins=("$base" "$root/target/release")
tag() { [[ "$1" == "$base" ]] && echo base || echo new; }
{ grep -m1 "model name" /proc/cpuinfo; nproc; uptime; } > "$out/machine.txt"
: > "$out/render.txt"
for k in $(seq $((2 * pairs))); do
    for b in "${bins[@]}"; do
        line="$("$b/gril-sim" bench --frames 300 --sim-seconds 1)"
        line="${line%%$'\n'*}"
        echo "$(tag "$b") $line" >> "$out/render.txt"
    done
done
for k in $(seq "$pairs"); do
    for b in "${bins[@]}"; do
        d="$out/eval_$(tag "$b")_$k"
        rm -rf "$d"
        "$b/gril-pilot" eval --camera-px 224 --models models/gril_int8.onnx --task stationary --starts 4 --rollouts 1 \
            --jobs 2 --no-gaze-strips --out "$d" > "$d.log" 2>&1
    done
done
for d in "$out"/eval_*_*/; do
    cut -d, -f1-17,19- "$d/results.csv" | md5sum | sed "s|-|$(basename "$d") rows without wall_s|"
done > "$out/rows.txt"
python3 - "$out" <<'PY' | tee "$out/summary.txt"
import json, pathlib, re, statistics, sys
out = pathlib.Path(sys.argv[1])
fps = {}
digests = {}
for line in (out / "render.txt").read_text().splitlines():
    who, rest = line.split(" ", 1)
    fps.setdefault(who, []).append(float(re.search(r": ([0-9.]+) frames/s on one core", rest).group(1)))
    m = re.search(r"frame digest ([0-9a-f]+)", rest)
    digests.setdefault(who, set()).add(m.group(1) if m else "-")
for who in ("base", "new"):
    v = sorted(fps[who])
    print(f"render 224x224, one core, {who}: median {statistics.median(v):.1f} frames/s over {len(v)} runs "
          f"(min {v[0]:.1f}, max {v[-1]:.1f}); digest {', '.join(sorted(digests[who]))}")
for who in ("base", "new"):
    pc, ms = [], []
    for f in sorted(out.glob(f"eval_{who}_*/throughput.json")):
        t = json.loads(f.read_text())["throughput"]
        pc.append(t["simulated_s"] / t["wall_s"] / t["cpus"])
        ms.append(1e3 * t["cpu_s"] / t["frames"])
    print(f"rollout benchmark, {who}: real time per core {' / '.join(f'{x:.2f}' for x in pc)} "
          f"(median {statistics.median(pc):.2f}x), CPU per frame median {statistics.median(ms):.2f} ms")
rows = {l.split()[0] for l in (out / "rows.txt").read_text().splitlines()}
print(f"results.csv rows without wall_s: {len(rows)} distinct md5 over all runs")
PY
