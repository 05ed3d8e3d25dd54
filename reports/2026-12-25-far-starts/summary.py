#!/usr/bin/env python3
"""Tables of reports/2026-12-25-far-starts: summary.py [RUNS_DIR] copies the judging CSVs of RUNS_DIR
into results/ (judge_<arm>_<set>.csv) and the mixed flights' (mixed_<arm>.csv), then prints reached /
collisions / timeouts per arm, set and task, the far starts' arrivals, and the rule of RULE.md. The
shipped model's rows at 112 px are reports/2026-12-25-camera-112/results/px112_*.csv."""
import csv
import shutil
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
SHIPPED = HERE.parent / "2026-12-25-camera-112" / "results"
SETS = ["train9000", "train9001", "train9002", "holdout9100"]
FAR = {3, 4, 5, 7, 8, 11, 15, 17, 19, 20, 22, 23}
# Training seed 42 (RULE.md) and 43 (added after seed 42 was judged).
ARMS = ["all", "far", "all_s43", "far_s43"]


def rows(p):
    with open(p) as f:
        return list(csv.DictReader(f))


def main():
    res = HERE / "results"
    if len(sys.argv) > 1:
        runs = Path(sys.argv[1])
        res.mkdir(exist_ok=True)
        for p in sorted(runs.glob("judge_*/results.csv")):
            shutil.copy(p, res / f"{p.parent.name}.csv")
        for arm in ("all", "far"):
            p = runs / f"mixed_{arm}_report" / "results.csv"
            if p.is_file():
                shutil.copy(p, res / f"mixed_{arm}.csv")
        p = runs / "onpolicy_report" / "results.csv"
        if p.is_file():
            shutil.copy(p, res / "measure_shipped.csv")
    data = {"shipped": {s: rows(SHIPPED / f"px112_{s}.csv") for s in SETS}}
    for arm in ARMS:
        got = {s: rows(res / f"judge_{arm}_{s}.csv") for s in SETS if (res / f"judge_{arm}_{s}.csv").is_file()}
        if got:
            data[arm] = got
    print("| model | set | stationary reached / collisions / timeouts | moving reached / collisions / timeouts |")
    print("|---|---|---|---|")
    score = {}
    for name, d in data.items():
        for s in SETS + ["all", "far training starts"]:
            if s == "all":
                rs = [r for x in SETS for r in d.get(x, [])]
            elif s == "far training starts":
                rs = [r for x in SETS[:3] for r in d.get(x, []) if int(r["start"]) in FAR]
            else:
                rs = d.get(s, [])
            if not rs:
                continue
            cells = []
            for task in ("stationary", "moving"):
                t = [r for r in rs if r["task"] == task]
                c = {o: sum(r["outcome"] == o for r in t) for o in ("reached", "collision", "timeout")}
                cells.append(f"{c['reached']} / {c['collision']} / {c['timeout']} ({len(t)})")
                if s == "all" and len(d) == len(SETS):
                    score[(name, task)] = c["reached"]
            label = f"**{s}**" if s == "all" else s
            print(f"| {name} | {label} | {cells[0]} | {cells[1]} |")
    for arm in ("all", "far"):
        p = res / f"mixed_{arm}.csv"
        if p.is_file():
            m = rows(p)
            st = sum(r["outcome"] == "reached" for r in m if r["task"] == "stationary")
            mv = sum(r["outcome"] == "reached" for r in m if r["task"] == "moving")
            print(f"\nmixed flights of arm {arm}: {len(m)} flights, reached {st} stationary, {mv} moving")
    if all((a, "stationary") in score for a in ("all", "far")):
        print(f"\nLever (far - all), stationary arrivals over 120: {score[('far', 'stationary')] - score[('all', 'stationary')]:+d}; "
              f"moving: {score[('far', 'moving')] - score[('all', 'moving')]:+d}")
        for sfx in ("_s43",):
            if all((a + sfx, "stationary") in score for a in ("all", "far")):
                print(f"Seed 43 (far - all): stationary {score[('far' + sfx, 'stationary')] - score[('all' + sfx, 'stationary')]:+d}; "
                      f"moving {score[('far' + sfx, 'moving')] - score[('all' + sfx, 'moving')]:+d}")
        ok = [a for a in ARMS if (a, "stationary") in score and score[(a, "stationary")] > 90 and score[(a, "moving")] >= 64]
        if ok:
            best = max(ok, key=lambda a: (score[(a, "stationary")], score[(a, "moving")]))
            print(f"Rule: arm {best} replaces the shipped model (stationary {score[(best, 'stationary')]} > 90, "
                  f"moving {score[(best, 'moving')]} >= 64).")
        else:
            print("Rule: neither arm has more than 90 stationary arrivals with at least 64 moving: the shipped model stays.")


if __name__ == "__main__":
    main()
