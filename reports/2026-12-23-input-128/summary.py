#!/usr/bin/env python3
"""Prints this report's table from the copied CSVs:  python3 reports/2026-12-23-input-128/summary.py
(round r's rows at heading seed 9000 are round{r}_training_starts.csv, at 900x round{r}_seed900x.csv;
the shipped model's rows at 9001 are reports/2026-12-18-loss-weights/paired_seed9001)."""
import csv
import math
from collections import Counter
from pathlib import Path

here = Path(__file__).resolve().parent
SEEDS = (9000, 9001, 9002, 9003)


def rows(p: Path, model: str | None = None):
    if not p.is_file():
        return None
    return {(r["start"], r["rollout"]): r["outcome"] for r in csv.DictReader(open(p))
            if model is None or r["model"] == model}


def sets(r: int):
    out = {}
    for s in SEEDS:
        if s == 9000:
            p = here / f"round{r}_training_starts.csv"
        elif s == 9001 and r == 0:
            out[s] = rows(here.parent / "2026-12-18-loss-weights/paired_seed9001/results.csv", "models/gril_int8.onnx")
            continue
        else:
            p = here / f"round{r}_seed{s}.csv"
        got = rows(p)
        if got is not None:
            out[s] = got
    return out


print("| model | " + " | ".join(f"seed {s}: R / C / T" for s in SEEDS) + " | all: reached, collisions of n |")
print("|---|" + "---|" * (len(SEEDS) + 1))
for r in range(6):
    ss = sets(r)
    if not ss:
        continue
    cells, tot_r, tot_c, n = [], 0, 0, 0
    for s in SEEDS:
        if s in ss:
            c = Counter(ss[s].values())
            cells.append(f"{c['reached']} / {c['collision']} / {c['timeout']}")
            tot_r, tot_c, n = tot_r + c["reached"], tot_c + c["collision"], n + len(ss[s])
        else:
            cells.append("-")
    p = tot_r / n
    se = 100 * math.sqrt(p * (1 - p) / n)
    name = "round 0 = shipped (96 px)" if r == 0 else f"round {r} (128 px)"
    print(f"| {name} | " + " | ".join(cells) + f" | {tot_r} ({100 * p:.1f} ± {se:.1f} %), {tot_c} of {n} |")
