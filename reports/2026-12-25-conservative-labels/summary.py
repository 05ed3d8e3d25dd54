#!/usr/bin/env python3
"""Tables of reports/2026-12-25-conservative-labels: summary.py [RUNS_DIR] copies the judging CSVs
of RUNS_DIR into results/ (judge_<arm>_<set>.csv) and the collections' (cons_<set>.csv), then
prints reached / collisions / timeouts per model, set and task, the lever's difference on each
training seed and the rule of RULE.md. The shipped model's rows at 112 px are
reports/2026-12-25-camera-112/results/px112_*.csv, the `cosine` control's
reports/2026-12-25-onpolicy-share/results/judge_cosine*_*.csv."""
import csv
import shutil
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
SHIPPED = HERE.parent / "2026-12-25-camera-112" / "results"
SHARE = HERE.parent / "2026-12-25-onpolicy-share" / "results"
SETS = ["train9000", "train9001", "train9002", "holdout9100"]
CONTROLS = ["cosine", "cosine_s43", "bnonly"]
ARMS = ["conscos", "conscos_s43", "memcos", "memcos_s43", "calcos", "calbn"]
# Each lever against its control (RULE.md and its addenda).
PAIRS = [("conscos", "cosine"), ("conscos_s43", "cosine_s43"), ("memcos", "cosine"), ("memcos_s43", "cosine_s43"),
         ("calcos", "cosine"), ("calbn", "bnonly")]
# Addendum 2: the shipped weights with the turn memory starting at +1 / -1 on engage.
TM = ["tm+1", "tm-1"]
COLLECTIONS = [f"{p}_onpolicy" for p in ("cons", "mem")] + [f"{p}_mixed_{hs}" for p in ("cons", "mem")
                                                             for hs in (101, 102, 103, 104, 105)]


def rows(p):
    with open(p) as f:
        return list(csv.DictReader(f))


def counts(rs, task):
    t = [r for r in rs if r["task"] == task]
    c = {o: sum(r["outcome"] == o for r in t) for o in ("reached", "collision", "timeout")}
    return c, len(t)


def main():
    res = HERE / "results"
    if len(sys.argv) > 1:
        runs = Path(sys.argv[1])
        res.mkdir(exist_ok=True)
        for p in sorted(runs.glob("judge_*/results.csv")):
            shutil.copy(p, res / f"{p.parent.name}.csv")
        for name in COLLECTIONS:
            p = runs / f"{name}_report" / "results.csv"
            if p.is_file():
                shutil.copy(p, res / f"{name}.csv")
    data = {"shipped": {s: rows(SHIPPED / f"px112_{s}.csv") for s in SETS}}
    for arm in CONTROLS:
        data[arm] = {s: rows(SHARE / f"judge_{arm}_{s}.csv") for s in SETS}
    for arm in ARMS + TM:
        got = {s: rows(res / f"judge_{arm}_{s}.csv") for s in SETS if (res / f"judge_{arm}_{s}.csv").is_file()}
        if got:
            data[arm] = got
    print("| model | set | stationary reached / collisions / timeouts | moving reached / collisions / timeouts |")
    print("|---|---|---|---|")
    score = {}
    for name, d in data.items():
        for s in SETS + ["all"]:
            rs = [r for x in SETS for r in d.get(x, [])] if s == "all" else d.get(s, [])
            if not rs:
                continue
            cells = []
            for task in ("stationary", "moving"):
                c, n = counts(rs, task)
                cells.append(f"{c['reached']} / {c['collision']} / {c['timeout']} ({n})")
                if s == "all" and len(d) == len(SETS):
                    score[(name, task)] = c["reached"]
            label = f"**{s}**" if s == "all" else s
            print(f"| {name} | {label} | {cells[0]} | {cells[1]} |")
    print()
    for name in COLLECTIONS:
        p = res / f"{name}.csv"
        if p.is_file():
            m = rows(p)
            st, _ = counts(m, "stationary")
            mv, _ = counts(m, "moving")
            print(f"collection {name}: {len(m)} flights; stationary {st['reached']} / {st['collision']} / "
                  f"{st['timeout']}, moving {mv['reached']} / {mv['collision']} / {mv['timeout']}")
    print()
    for arm, ctl in PAIRS:
        if (arm, "stationary") in score:
            print(f"{arm} - {ctl}: stationary {score[(arm, 'stationary')] - score[(ctl, 'stationary')]:+d}, "
                  f"moving {score[(arm, 'moving')] - score[(ctl, 'moving')]:+d}")
    for arm in TM:
        if (arm, "stationary") in score:
            print(f"{arm} - shipped: stationary {score[(arm, 'stationary')] - score[('shipped', 'stationary')]:+d}, "
                  f"moving {score[(arm, 'moving')] - score[('shipped', 'moving')]:+d}")
    unbiased(data)
    judged = [a for a in ARMS + TM if (a, "stationary") in score]
    if judged:
        ok = [a for a in judged if score[(a, "stationary")] > 90 and score[(a, "moving")] >= 64]
        if ok:
            best = max(ok, key=lambda a: (score[(a, "stationary")], score[(a, "moving")]))
            print(f"Rule: {best} replaces the shipped model (stationary {score[(best, 'stationary')]} > 90, "
                  f"moving {score[(best, 'moving')]} >= 64).")
        else:
            print(f"Rule ({len(judged)} of {len(ARMS + TM)} models judged): none has more than 90 stationary arrivals "
                  "with at least 64 moving: the shipped model stays.")


def unbiased(data):
    """Arrivals on the judging sets that did not choose the shipped model against those that did:
    reports/2026-12-24-both-tasks chose it (its round 6) on heading sets 9000 and 9001 of the
    training starts, so its figures there are biased upwards; 9002 and the holdout starts are not.
    Every fine-tune of the onpolicy-share report is listed too (its results/)."""
    share = dict(data)
    for p in sorted(SHARE.glob("judge_*_holdout9100.csv")):
        arm = p.name[len("judge_"):-len("_holdout9100.csv")]
        if arm not in share and all((SHARE / f"judge_{arm}_{s}.csv").is_file() for s in SETS):
            share[arm] = {s: rows(SHARE / f"judge_{arm}_{s}.csv") for s in SETS}
    print()
    print("| model | stationary, 9000 + 9001 (chose the shipped model) | stationary, 9002 + holdout | "
          "moving, 9000 + 9001 | moving, 9002 + holdout |")
    print("|---|---|---|---|---|")
    for name, d in share.items():
        if len(d) != len(SETS):
            continue
        cells = []
        for task in ("stationary", "moving"):
            for sets in (("train9000", "train9001"), ("train9002", "holdout9100")):
                c, n = counts([r for x in sets for r in d[x]], task)
                cells.append(f"{c['reached']} / {n}")
        print(f"| {name} | {' | '.join(cells)} |")


if __name__ == "__main__":
    main()
