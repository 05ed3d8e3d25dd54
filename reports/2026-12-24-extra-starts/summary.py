#!/usr/bin/env python3
"""Prints this report's tables from its copied CSVs (results/):
    python3 reports/2026-12-24-extra-starts/summary.py [RUNS_DIR]
With RUNS_DIR (run.sh's), first copies the flights' results.csv there into results/:
measure_round{r}.csv is the loop's measurement of round r's model (training starts, heading seed
9000, flown in the loop's round r+1 folder; round 0's is the loop's round 1 measurement),
seed9001_round{r}.csv the second heading set on the training starts, holdout_round{r}.csv the 24
held-out training-region starts (2 rollouts, heading seed 9100), mixedflights_loop{r}.csv the mixed
collection flights from the extra starts of loop round r (round r-1's model, expert takeover);
dagger.csv is the loop's.
The choice's score is the stationary arrivals over all three sets (96 flights), ties broken by
the moving arrivals over the same sets, then by the earlier round."""
from __future__ import annotations

import importlib.util
import shutil
import sys
from pathlib import Path

here = Path(__file__).resolve().parent
# The table cells are the both-tasks report's (reached ± SE / collisions / timeouts).
_spec = importlib.util.spec_from_file_location("both_tasks_summary", here.parent / "2026-12-24-both-tasks" / "summary.py")
_both = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_both)
rows, cell = _both.rows, _both.cell
res = here / "results"
SETS = (("train 9000 (loop)", "measure"), ("train 9001", "seed9001"), ("holdout 9100 (x2)", "holdout"))


def copy(runs: Path) -> None:
    res.mkdir(exist_ok=True)
    shutil.copy(runs / "loop" / "dagger.csv", res / "dagger.csv")
    for r in range(0, 10):
        m = runs / "loop" / f"round{r + 1}" / "measure" / "results.csv"
        if m.is_file():
            shutil.copy(m, res / f"measure_round{r}.csv")
        mixed = runs / "loop" / f"round{r + 1}" / "mixed_report" / "results.csv"
        if mixed.is_file():  # the mixed flights from the extra starts of loop round r+1 (round r's model)
            shutil.copy(mixed, res / f"mixedflights_loop{r + 1}.csv")
        for name in ("seed9001", "holdout"):
            s = runs / f"{name}_round{r}" / "results.csv"
            if s.is_file():
                shutil.copy(s, res / f"{name}_round{r}.csv")


def reached(rs: list[dict], task: str) -> int:
    return sum(1 for r in rs if r["task"] == task and r["outcome"] == "reached")


def main() -> None:
    if len(sys.argv) > 1:
        copy(Path(sys.argv[1]))
    rounds = sorted({int(p.stem.split("round")[1]) for p in res.glob("*_round*.csv")})
    print("reached ± SE / collisions / timeouts, % (flights), world 7\n")
    print("| model | set | stationary | moving | both |")
    print("|---|---|---|---|---|")
    scores = []
    for r in rounds:
        name = "round 0 = shipped GRIL" if r == 0 else f"round {r}"
        sets = [(label, rows(res / f"{stem}_round{r}.csv")) for label, stem in SETS
                if (res / f"{stem}_round{r}.csv").is_file()]
        if len(sets) == len(SETS):
            every = [x for _, rs in sets for x in rs]
            sets.append(("all three", every))
            scores.append((r, reached(every, "stationary"), reached(every, "moving"), len(every) // 2))
        for label, rs in sets:
            by = lambda t: [x for x in rs if x["task"] == t]  # noqa: E731
            print(f"| {name} | {label} | {cell(by('stationary'))} | {cell(by('moving'))} | {cell(rs)} |")
    print("\nscore: arrivals over the three sets (stationary, then moving)\n")
    print("| model | stationary | moving |")
    print("|---|---|---|")
    for r, s, m, n in scores:
        print(f"| round {r} | {s} of {n} | {m} of {n} |")
    new = [x for x in scores if x[0] > 0]
    if new and scores[0][0] == 0:
        best = max(new, key=lambda x: (x[1], x[2], -x[0]))
        base = scores[0]
        ok = best[1] > base[1] and best[2] >= best[3] // 2
        print(f"\nbest new round: {best[0]} ({best[1]} stationary, {best[2]} moving); "
              f"{'replaces' if ok else 'does not replace'} round 0 ({base[1]}, {base[2]})")


if __name__ == "__main__":
    main()
