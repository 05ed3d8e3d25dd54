#!/usr/bin/env python3
"""Where the shipped GRIL's failed flights lose the truck (a diagnostic, no training):
lost_truck.py COLLECTION_DIR prints, for every episode of a labelled collection (`gril-pilot eval
--collect`, pure policy), its outcome, the share of frames with the truck in view, the distance at
the start and the closest, when it was first seen, and the shadow expert's phases over time; then
how many failures had seen the truck before losing it for good. The collection of this report:
run.sh's `diag_holdout` (the shipped model, holdout starts, heading seed 9100, stationary)."""
import collections
import csv
import json
import sys
from pathlib import Path


def main():
    d = Path(sys.argv[1])
    man = json.loads((d / "manifest.json").read_text())
    fails = collections.Counter()
    print("| episode | outcome | truck in view | start / closest distance, m | first seen, s | phases (from s) |")
    print("|---|---|---|---|---|---|")
    for e in man["episodes"]:
        with open(d / e["dir"] / "log.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        vis = sum(r["target_visible"] == "1" for r in rows) / len(rows)
        d0 = float(rows[0]["truck_dist_m"])
        dmin = min(float(r["truck_dist_m"]) for r in rows)
        first = next((float(r["t_s"]) for r in rows if r["target_visible"] == "1"), None)
        segs, prev = [], None
        for r in rows:
            if r["phase"] != prev:
                segs.append(f"{r['phase']} {float(r['t_s']):.0f}")
                prev = r["phase"]
        out = e["outcome"]
        print(f"| {e['dir']} | {out} | {vis:.2f} | {d0:.0f} / {dmin:.0f} | "
              f"{'-' if first is None else f'{first:.1f}'} | {', '.join(segs[:10])} |")
        if out != "reached":
            kind = "timeout" if out == "timeout" else "collision"
            fails[(kind, "seen" if first is not None else "never seen")] += 1
    print()
    for (kind, seen), n in sorted(fails.items()):
        print(f"{kind}, truck {seen}: {n}")


if __name__ == "__main__":
    main()
