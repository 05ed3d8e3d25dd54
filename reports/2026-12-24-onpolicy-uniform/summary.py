#!/usr/bin/env python3
"""Prints this report's loop table from the copied CSVs:
    python3 reports/2026-12-24-onpolicy-uniform/summary.py [RUNS_DIR]
(each method's `dagger.csv` is copied here as `<method>_dagger.csv`; with RUNS_DIR, read from the
loops themselves, `RUNS_DIR/<method>/dagger.csv`). A round's figures are its model's 48 flights from
the 24 training starts (heading seed 9000); SE is the binomial standard error of the reached rate."""
import csv
import math
import sys
from pathlib import Path

here = Path(__file__).resolve().parent
METHODS = [("gril", "GRIL"), ("bc", "BC"), ("cgl", "BC+CGL"), ("agil", "AGIL")]


def load(m: str):
    p = Path(sys.argv[1]) / m / "dagger.csv" if len(sys.argv) > 1 else here / f"{m}_dagger.csv"
    return list(csv.DictReader(open(p))) if p.is_file() else []


loops = {m: load(m) for m, _ in METHODS}
rounds = max((int(r["round"]) for rows in loops.values() for r in rows), default=-1)
print("| round | " + " | ".join(f"{name}: reached / collisions / timeouts (%)" for _, name in METHODS) + " |")
print("|---|" + "---|" * len(METHODS))
for k in range(rounds + 1):
    cells = []
    for m, _ in METHODS:
        row = next((r for r in loops[m] if int(r["round"]) == k), None)
        if row is None or not row["train_reached_pct"]:
            cells.append("-")
            continue
        n = int(row["train_rollouts"])
        p = float(row["train_reached_pct"]) / 100
        se = 100 * math.sqrt(p * (1 - p) / n)
        cells.append(f"**{100 * p:.1f}** ± {se:.1f} / {row['train_collision_pct']} / {row['train_timeout_pct']}")
    print(f"| {k} | " + " | ".join(cells) + " |")

print("\n| method | round | on-policy frames (new / total) | expert frames | measure s | mixed s | train s |")
print("|---|---|---|---|---|---|---|")
for m, name in METHODS:
    for r in loops[m]:
        if not r["train_s"] and not r["measure_s"]:
            continue
        print(f"| {name} | {r['round']} | {r['onpolicy_frames']} / {r['onpolicy_frames_total']} | "
              f"{r['expert_frames'] or '-'} | {r['measure_s'] or '-'} | {r['collect_s'] or '-'} | {r['train_s'] or '-'} |")
