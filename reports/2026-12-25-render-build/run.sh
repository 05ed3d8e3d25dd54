#!/usr/bin/env bash
# Issue 15: this build against 2763092 (the commit before): the render's and the camera JPEG
# encoder's instructions per frame, the rollout benchmark alternating the two builds, and where
# a rollout's CPU goes now. Usage:
#   bash reports/2026-12-25-render-build/run.sh BASELINE_DIR [OUT] [PAIRS]     (about 15 min)
# BASELINE_DIR holds three binaries, each built in a git worktree with a target dir other than
# this checkout's, after `find src sim -name '*.rs' -exec touch {} +` there (cargo records a
# workspace member's sources by relative path and mtime: a fresh checkout's older files next to
# a target dir built from another tree look fresh, and its binaries would not be rebuilt):
#   gril-pilot, render_frames   at 2763092: `cargo build --release -p gril-pilot --bin gril-pilot`,
#                               `cargo build --release -p gril-sim --example render_frames`
#   render_frames.oldenc        at 7ac3744 with sim/src/jpeg.rs from 2763092 (the example's `jpeg`
#                               argument is new in 7ac3744): `git show 2763092:sim/src/jpeg.rs >
#                               sim/src/jpeg.rs`, then the render_frames build above
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
cd "$root"
base="$(realpath "${1:?usage: run.sh BASELINE_DIR [OUT] [PAIRS]}")"
out="$(realpath -m "${2:-/tmp/render-build}")"
pairs="${3:-8}"
fig="$root/reports/2026-12-25-render-build/figures"
mkdir -p "$out" "$fig"
cargo build --release -q --workspace --bins
cargo build --release -q -p gril-sim --example render_frames
cp "$base/gril-pilot" "$out/gril-pilot.base"
cp "$base/render_frames" "$out/render_frames.base"
cp "$base/render_frames.oldenc" "$out/render_frames.oldenc"
cp target/release/gril-pilot "$out/gril-pilot.new"
cp target/release/examples/render_frames "$out/render_frames.new"
# Instructions (callgrind Ir) per frame: (REPS r) - (REPS 0) over r x 144 bench poses; the
# digest is FNV-1a over every frame (RGB, or the JPEG bytes with `jpeg`).
if command -v valgrind > /dev/null; then
  cg() { valgrind --tool=callgrind --callgrind-out-file=/dev/null "$@" 2>&1 | grep -E "frames|refs" | tr '\n' ' '; echo; }
  {
    for px in 112 224; do
      reps=3; [ "$px" = 224 ] && reps=1
      for b in base new; do
        echo "render $b $px 0: $(cg "$out/render_frames.$b" "$px" 0)"
        echo "render $b $px $reps: $(cg "$out/render_frames.$b" "$px" "$reps")"
      done
    done
    for b in oldenc new; do
      echo "encode $b 112 plain: $(cg "$out/render_frames.$b" 112 1)"
      echo "encode $b 112 jpeg: $(cg "$out/render_frames.$b" 112 1 jpeg)"
    done
  } > "$fig/callgrind.txt"
  python3 - "$fig/callgrind.txt" <<'PY' >> "$fig/callgrind.txt"
import re, sys
t = open(sys.argv[1]).read()
def ir(label):
    m = re.search(rf"^{re.escape(label)}: .*?refs:\s+([\d,]+)", t, re.M)
    return int(m.group(1).replace(",", ""))
def dig(label):
    return re.search(rf"^{re.escape(label)}: .*?digest (\w+)", t, re.M).group(1)
for px, reps in ((112, 3), (224, 1)):
    per = {b: (ir(f"render {b} {px} {reps}") - ir(f"render {b} {px} 0")) / (reps * 144) for b in ("base", "new")}
    print(f"render {px} px: {per['base'] / 1e6:.3f} M -> {per['new'] / 1e6:.3f} M instructions per frame "
          f"({100 * (per['new'] / per['base'] - 1):+.1f} %), digests {dig(f'render base {px} {reps}')} / {dig(f'render new {px} {reps}')}")
enc = {b: (ir(f"encode {b} 112 jpeg") - ir(f"encode {b} 112 plain")) / 144 for b in ("oldenc", "new")}
print(f"JPEG encode 112 px (quality 90): {enc['oldenc'] / 1e6:.3f} M -> {enc['new'] / 1e6:.3f} M instructions per frame "
      f"({100 * (enc['new'] / enc['oldenc'] - 1):+.1f} %), digests {dig('encode oldenc 112 jpeg')} / {dig('encode new 112 jpeg')}")
PY
fi
# 4 evaluation starts x 1 rollout, stationary, the shipped GRIL, 112 px, 2 jobs: the two builds
# one after the other, PAIRS times; context switches by perf stat where perf is there.
stat=(); command -v perf > /dev/null && stat=(perf stat -e task-clock,context-switches -x,)
for i in $(seq 1 "$pairs"); do
  for b in base new; do
    d="$out/${b}_$i"; rm -rf "$d"
    cmd=("$out/gril-pilot.$b" eval --camera-px 112 --models models/gril_int8.onnx --task stationary
         --starts 4 --rollouts 1 --jobs 2 --no-gaze-strips --out "$d")
    if ((${#stat[@]})); then
      RUST_LOG=error "${stat[@]}" -o "$d.stat" "${cmd[@]}" 2>&1 | grep throughput | sed "s|^|$b $i |"
      grep context-switches "$d.stat" | cut -d, -f1 | sed "s|^|$b $i context switches |"
    else
      RUST_LOG=error "${cmd[@]}" 2>&1 | grep throughput | sed "s|^|$b $i |"
    fi
  done
done > "$fig/ab_rollouts.txt"
for d in "$out"/base_* "$out"/new_*; do
  [ -d "$d" ] && cut -d, -f1-17,19- "$d/results.csv" | md5sum | sed "s|-|$(basename "$d")|"
done >> "$fig/ab_rollouts.txt"
python3 - "$fig/ab_rollouts.txt" <<'PY' | tee -a "$fig/ab_rollouts.txt"
import re, statistics, sys
t = open(sys.argv[1]).read()
for b in ("base", "new"):
    ms = [float(x) for x in re.findall(rf"^{b} \d+ .*?([0-9.]+) ms CPU per frame", t, re.M)]
    pc = [float(x) for x in re.findall(rf"^{b} \d+ .*?([0-9.]+)x per core", t, re.M)]
    fr = [int(x) for x in re.findall(rf"^{b} \d+ .*?\((\d+) frames\)", t, re.M)]
    cs = [int(x) for x in re.findall(rf"^{b} \d+ context switches (\d+)", t, re.M)]
    line = (f"{b}: CPU per frame median {statistics.median(ms):.2f} ms ({min(ms):.2f}-{max(ms):.2f}), "
            f"real time per core median {statistics.median(pc):.2f}x ({min(pc):.2f}-{max(pc):.2f}), {len(ms)} runs")
    if cs and len(cs) == len(fr):
        line += f", context switches per frame median {statistics.median(c / f for c, f in zip(cs, fr)):.1f}"
    print(line)
PY
# Where a rollout's CPU goes now (1 job).
if command -v perf > /dev/null; then
  perf record -F 1999 -g -o "$out/perf.data" "$out/gril-pilot.new" eval --camera-px 112 --models models/gril_int8.onnx \
      --task stationary --starts 4 --rollouts 1 --jobs 1 --no-gaze-strips --out "$out/perf_eval" > /dev/null 2>&1
  perf report -i "$out/perf.data" --no-children --sort sym --stdio -g none 2>/dev/null \
      | grep -v '^#' | grep '%' | sed -n 1,40p > "$fig/profile_112.txt"
  perf report -i "$out/perf.data" --no-children --sort comm --stdio -g none 2>/dev/null \
      | grep -v '^#' | grep '%' > "$fig/profile_112_threads.txt"
fi
