#!/usr/bin/env bash
# Regenerates this report: a reduced Table 1 (the four shipped int8 models and the expert, both
# tasks, evaluation starts 0-2, 1 rollout each, 60 s: 30 lockstep rollouts) flown twice on this
# machine, by `gril-pilot eval --jobs 2` (local/) and by the Ray campaign runner on a local Ray
# with 2 workers (ray/), one after the other; then compares results.csv field by field (wall_s
# aside) and prints both throughputs.
#   bash reports/2026-12-22-ray-campaign/run.sh [OUT]      (OUT default: this folder)
set -euo pipefail
root="$(cd "$(dirname "$0")/../.." && pwd)"
out="$(cd "${1:-$(dirname "$0")}" && pwd)"
cd "$root"
bash training/setup_venv.sh >/dev/null
cargo build --release --bins -q
args=(--camera-px 224 --models models/gril_int8.onnx,models/bc_int8.onnx,models/agil_int8.onnx,models/cgl_int8.onnx --expert
      --task both --starts 3 --rollouts 1 --max-time-s 60)
rm -rf "$out/local" "$out/ray"
./target/release/gril-pilot eval "${args[@]}" --jobs 2 --out "$out/local" > "$out/local.log" 2>&1
training/.venv/bin/python -m gril_train campaign --out "$out/ray" --workers 2 --no-progress -- "${args[@]}" > "$out/ray.log" 2>&1
training/.venv/bin/python - "$out" <<'PY'
import csv, json, sys
from pathlib import Path
out = Path(sys.argv[1])
def rows(d):
    with open(out / d / "results.csv", newline="") as f:
        return [{k: v for k, v in r.items() if k != "wall_s"} for r in csv.DictReader(f)]
a, b = rows("local"), rows("ray")
same = sum(x == y for x, y in zip(a, b))
print(f"results.csv: {len(a)} rows local, {len(b)} rows on Ray, {same} identical field for field (wall_s aside)")
tl = json.loads((out / "local" / "throughput.json").read_text())["throughput"]
c = json.loads((out / "ray" / "campaign.json").read_text())
tr = c["throughput"]
print(f"gril-pilot eval --jobs 2: {tl['simulated_s']:.1f} s simulated in {tl['wall_s']:.1f} s wall: "
      f"{tl['simulated_s'] / tl['wall_s']:.2f}x real time")
print(f"Ray campaign, 2 workers: {tr['simulated_s']:.1f} s simulated in {tr['fly_wall_s']:.1f} s of flying "
      f"({tr['real_time_factor']:.2f}x real time), {tr['wall_s']:.1f} s wall in all "
      f"(Ray start {tr['ray_init_s']:.1f} s, staging, assembly): {tr['simulated_s'] / tr['wall_s']:.2f}x")
PY
