#!/usr/bin/env python3
"""Prints this report's tables from its copied CSVs (results/):
    python3 reports/2026-12-24-both-tasks/summary.py [RUNS_DIR]
With RUNS_DIR (run.sh's), first copies the flights' results.csv there into results/:
measure_round{r}.csv is the loop's measurement of round r's model (heading seed 9000, flown in the
loop's round r+1 folder), seed9001_round{r}.csv the second heading set, seed9002_round{r}.csv a third
one (rounds 4, 6 and 8, flown after round 6 was chosen); dagger.csv is the loop's."""
from __future__ import annotations

import csv
import math
import shutil
import sys
from collections import Counter
from pathlib import Path

here = Path(__file__).resolve().parent
res = here / "results"


def copy(runs: Path) -> None:
    res.mkdir(exist_ok=True)
    shutil.copy(runs / "loop" / "dagger.csv", res / "dagger.csv")
    for r in range(0, 10):
        m = runs / "loop" / f"round{r + 1}" / "measure" / "results.csv"
        if m.is_file():
            shutil.copy(m, res / f"measure_round{r}.csv")
        for seed in (9001, 9002):
            s = runs / f"seed{seed}_round{r}" / "results.csv"
            if s.is_file():
                shutil.copy(s, res / f"seed{seed}_round{r}.csv")


def rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def cell(rs: list[dict]) -> str:
    n = len(rs)
    if n == 0:
        return "-"
    c = Counter(r["outcome"] for r in rs)
    p = c["reached"] / n
    se = 100 * math.sqrt(p * (1 - p) / n)
    return (f"{100 * p:.1f} ± {se:.1f} / {100 * c['collision'] / n:.1f} / "
            f"{100 * c['timeout'] / n:.1f} ({n})")


def main() -> None:
    if len(sys.argv) > 1:
        copy(Path(sys.argv[1]))
    rounds = sorted({int(p.stem.split("round")[1]) for p in res.glob("*_round*.csv")})
    print("reached ± SE / collisions / timeouts, % (flights), 24 training starts, world 7\n")
    print("| model | set | stationary | moving | both |")
    print("|---|---|---|---|---|")
    for r in rounds:
        name = "round 0 = shipped GRIL" if r == 0 else f"round {r}"
        sets = []
        for label, f in (("9000 (loop)", res / f"measure_round{r}.csv"), ("9001", res / f"seed9001_round{r}.csv")):
            if f.is_file():
                sets.append((label, rows(f)))
        both = [x for _, rs in sets for x in rs]
        if len(sets) > 1:
            sets.append(("both sets", both))
            third = res / f"seed9002_round{r}.csv"
            if third.is_file():
                extra = rows(third)
                sets += [("9002 (after the choice)", extra), ("three sets", both + extra)]
        for label, rs in sets:
            by = lambda t: [x for x in rs if x["task"] == t]  # noqa: E731
            print(f"| {name} | {label} | {cell(by('stationary'))} | {cell(by('moving'))} | {cell(rs)} |")


if __name__ == "__main__":
    main()
