#!/usr/bin/env python3
"""Stationary-task arrivals by start geometry (a diagnostic: nothing is chosen by it):
    python3 reports/2026-12-24-extra-starts/geometry.py LABEL=SET:RESULTS_CSV [...]
SET is the start set the flights flew (train, eval, extra, holdout); the start positions come from
`target/release/gril-sim starts --set SET` (world 7), each rollout's heading from its results.csv.
Splits: the truck farther than 65 m or not; the sun within 40 deg of the initial heading or not;
the truck more than 120 deg off the heading (behind) or within 60 deg (ahead)."""
from __future__ import annotations

import csv
import io
import math
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SUN_AZ_RAD = math.radians(120.0)  # WorldConfig::sun_azimuth_deg


def starts(set_name: str) -> dict[int, tuple[float, float]]:
    out = subprocess.run([str(ROOT / "target/release/gril-sim"), "starts", "--set", set_name],
                         check=True, capture_output=True, text=True).stdout
    return {int(r["index"]): (float(r["north_m"]), float(r["east_m"])) for r in csv.DictReader(io.StringIO(out))}


def wrap_deg(a: float) -> float:
    return (math.degrees(a) + 180.0) % 360.0 - 180.0


def flights(set_name: str, results: Path) -> list[dict]:
    pos = starts(set_name)
    out = []
    with open(results, newline="") as f:
        for r in csv.DictReader(f):
            if r["task"] != "stationary":
                continue
            n, e = pos[int(r["start"])]
            h = float(r["heading_rad"])
            out.append({"dist_m": math.hypot(n, e), "truck_off_deg": wrap_deg(math.atan2(-e, -n) - h),
                        "sun_off_deg": wrap_deg(SUN_AZ_RAD - h), "reached": r["outcome"] == "reached"})
    return out


def rate(fs: list[dict]) -> str:
    return f"{sum(f['reached'] for f in fs)}/{len(fs)}" if fs else "-"


def main() -> None:
    print("| flights | all | truck > 65 m | <= 65 m | sun ahead (< 40 deg) | not | truck behind (> 120 deg) | ahead (< 60 deg) |")
    print("|---|---|---|---|---|---|---|---|")
    for arg in sys.argv[1:]:
        label, spec = arg.split("=", 1)
        set_name, path = spec.split(":", 1)
        fs = flights(set_name, Path(path))
        sel = lambda p: [f for f in fs if p(f)]  # noqa: E731
        print(f"| {label} | {rate(fs)} | {rate(sel(lambda f: f['dist_m'] > 65))} | {rate(sel(lambda f: f['dist_m'] <= 65))} | "
              f"{rate(sel(lambda f: abs(f['sun_off_deg']) < 40))} | {rate(sel(lambda f: abs(f['sun_off_deg']) >= 40))} | "
              f"{rate(sel(lambda f: abs(f['truck_off_deg']) > 120))} | {rate(sel(lambda f: abs(f['truck_off_deg']) < 60))} |")


if __name__ == "__main__":
    main()
