#!/usr/bin/env python3
"""Tables of reports/2026-12-25-onpolicy-share: summary.py [RUNS_DIR] copies the judging CSVs of
RUNS_DIR into results/ (judge_<arm>_<set>.csv) and the new mixed flights' (mixed_<seed>.csv), then
prints reached / collisions / timeouts per model, set and task, the lever's differences on both
training seeds and the rule of RULE.md. The shipped model's rows at 112 px are
reports/2026-12-25-camera-112/results/px112_*.csv, the `all` arm's
reports/2026-12-25-far-starts/results/judge_all*_*.csv."""
import csv
import shutil
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
SHIPPED = HERE.parent / "2026-12-25-camera-112" / "results"
FAR = HERE.parent / "2026-12-25-far-starts" / "results"
SETS = ["train9000", "train9001", "train9002", "holdout9100"]
ARMS = ["big", "nodemos", "big_s43", "nodemos_s43"]
# The diagnostics (RULE.md): addendum 1's bnonly (lr 1e-12) and addendum 3's frozen0 (lr 1e-12,
# BatchNorm frozen).
DIAG = ["bnonly", "frozen0"]
# The second addendum's lever: the `big` fine-tune with train.freeze_bn.
FROZEN = ["frozen", "frozen_s43"]
# The fourth addendum's lever: the `big` fine-tune at lr 3e-5.
SMALL = ["small", "small_s43"]
# The fifth addendum's lever: `big` and `small` on the six sets collected at the 224 px camera.
CAM224 = ["big224", "small224"]
# The sixth addendum's lever: `big` with a 125-step warm-up and a cosine decay.
COSINE = ["cosine", "cosine_s43"]
# The seventh addendum's lever: `cosine` on the six sets' failed flights only.
FAILED = ["failcos"]
# The models the rule applies to (RULE.md): the two arms, addendum 1's bnonly, addendum 2's
# frozen and addendum 4's small; addendum 3's frozen0 is a control (the shipped model's own
# function, re-quantized).
RULED = ARMS + ["bnonly"] + FROZEN + SMALL + CAM224 + COSINE + FAILED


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
        for hs in (102, 103, 104, 105):
            p = runs / f"mixed_{hs}_report" / "results.csv"
            if p.is_file():
                shutil.copy(p, res / f"mixed_{hs}.csv")
    data = {"shipped": {s: rows(SHIPPED / f"px112_{s}.csv") for s in SETS}}
    for arm in ("all", "all_s43"):
        data[arm] = {s: rows(FAR / f"judge_{arm}_{s}.csv") for s in SETS}
    for arm in ARMS + DIAG + FROZEN + SMALL + CAM224 + COSINE + FAILED:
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
                t = [r for r in rs if r["task"] == task]
                c = {o: sum(r["outcome"] == o for r in t) for o in ("reached", "collision", "timeout")}
                cells.append(f"{c['reached']} / {c['collision']} / {c['timeout']} ({len(t)})")
                if s == "all" and len(d) == len(SETS):
                    score[(name, task)] = c["reached"]
            label = f"**{s}**" if s == "all" else s
            print(f"| {name} | {label} | {cells[0]} | {cells[1]} |")
    for hs in (102, 103, 104, 105):
        p = res / f"mixed_{hs}.csv"
        if p.is_file():
            m = rows(p)
            st = sum(r["outcome"] == "reached" for r in m if r["task"] == "stationary")
            mv = sum(r["outcome"] == "reached" for r in m if r["task"] == "moving")
            print(f"\nmixed flights, heading seed {hs}: {len(m)} flights, reached {st} stationary, {mv} moving")
    print()
    for sfx, seed in (("", 42), ("_s43", 43)):
        for a, b in (("big", "all"), ("nodemos", "big"), ("frozen", "big"), ("small", "big"),
                     ("big224", "big"), ("small224", "small"), ("cosine", "big"),
                     ("failcos", "cosine")):
            if (a + sfx, "stationary") in score and (b + sfx, "stationary") in score:
                print(f"Seed {seed}, {a} - {b}: stationary {score[(a + sfx, 'stationary')] - score[(b + sfx, 'stationary')]:+d}, "
                      f"moving {score[(a + sfx, 'moving')] - score[(b + sfx, 'moving')]:+d}")
    for d in DIAG:
        if (d, "stationary") in score:
            print(f"{d} - shipped: stationary {score[(d, 'stationary')] - score[('shipped', 'stationary')]:+d}, "
                  f"moving {score[(d, 'moving')] - score[('shipped', 'moving')]:+d}")
    judged = [a for a in RULED if (a, "stationary") in score]
    if judged:
        ok = [a for a in judged if score[(a, "stationary")] > 90 and score[(a, "moving")] >= 64]
        if ok:
            best = max(ok, key=lambda a: (score[(a, "stationary")], score[(a, "moving")]))
            print(f"Rule: {best} replaces the shipped model (stationary {score[(best, 'stationary')]} > 90, "
                  f"moving {score[(best, 'moving')]} >= 64).")
        else:
            print(f"Rule ({len(judged)} of {len(RULED)} models judged): none has more than 90 stationary arrivals "
                  "with at least 64 moving: the shipped model stays.")


if __name__ == "__main__":
    main()
