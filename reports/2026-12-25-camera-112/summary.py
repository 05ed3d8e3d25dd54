#!/usr/bin/env python3
"""Tables of reports/2026-12-25-camera-112 from OUT (run.sh's folder), or from the copies in results/.

summary.py [OUT]: copies OUT's results.csv files into results/ (px<N>_<set>.csv), then prints, per
camera and set, reached / collisions / timeouts per task; the outcomes that agree between the two
cameras flight for flight; and whether the 224 px flights repeat the rows that judged the shipped
model in reports/2026-12-24-both-tasks and 2026-12-24-extra-starts (field by field, wall time, the
model's path and the trajectory file aside)."""
import csv
import shutil
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPORTS = HERE.parent
SETS = ["train9000", "train9001", "train9002", "holdout9100"]
# The rows that judged the shipped GRIL at 224 px (the same model file, sha256 7befc877...).
REFERENCE_224 = {
    "train9000": REPORTS / "2026-12-24-both-tasks/results/measure_round6.csv",
    "train9001": REPORTS / "2026-12-24-extra-starts/results/seed9001_round0.csv",
    "train9002": REPORTS / "2026-12-24-both-tasks/results/seed9002_round6.csv",
    "holdout9100": REPORTS / "2026-12-24-extra-starts/results/holdout_round0.csv",
}
IGNORED = {"model", "wall_s", "trajectory"}


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def key(r):
    return (r["task"], int(r["start"]), int(r["rollout"]))


def counts(rs, task):
    t = [r for r in rs if r["task"] == task]
    n = len(t)
    c = {o: sum(r["outcome"] == o for r in t) for o in ("reached", "collision", "timeout")}
    return n, c


def main():
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else None
    res = HERE / "results"
    if out is not None:
        res.mkdir(exist_ok=True)
        for p in sorted(out.glob("px*_*/results.csv")):
            shutil.copy(p, res / f"{p.parent.name}.csv")
    data = {}
    for p in sorted(res.glob("px*_*.csv")):
        px, s = p.stem.split("_", 1)
        data.setdefault(int(px[2:]), {})[s] = rows(p)
    if 224 not in data:
        data[224] = {s: rows(p) for s, p in REFERENCE_224.items()}
        print("(224 px: the committed rows of the reports that judged the shipped model)\n")
    print("| camera | set | flights per task | stationary reached / collisions / timeouts | moving reached / collisions / timeouts |")
    print("|---|---|---|---|---|")
    tot = {}
    for px in sorted(data, reverse=True):
        for s in SETS + ["all"]:
            rs = [r for x in SETS for r in data[px].get(x, [])] if s == "all" else data[px].get(s)
            if not rs:
                continue
            cells = []
            for task in ("stationary", "moving"):
                n, c = counts(rs, task)
                cells.append(f"{c['reached']} / {c['collision']} / {c['timeout']}")
                if s == "all":
                    tot[(px, task)] = (c["reached"], n)
            n = len(rs) // 2
            name = f"**{s}**" if s == "all" else s
            print(f"| {px} | {name} | {n} | {cells[0]} | {cells[1]} |")
    complete = all(s in data.get(px, {}) for px in (112, 224) for s in SETS)
    if not complete:
        print("\n(not every set is flown at both cameras yet: the rule is not applied)")
    if complete:
        print("\nRule (RULE.md): 112 px becomes the default if, in each task, its arrivals are at least 224 px's minus 7.")
        ok = True
        for task in ("stationary", "moving"):
            a, n = tot[(112, task)]
            b, _ = tot[(224, task)]
            ok &= a >= b - 7
            print(f"- {task}: 112 px {a} of {n}, 224 px {b} of {n}: {'met' if a >= b - 7 else 'not met'}")
        print(f"- 112 px {'becomes' if ok else 'does not become'} the default.")
        agree = total = 0
        for s in SETS:
            a = {key(r): r["outcome"] for r in data[112].get(s, [])}
            b = {key(r): r["outcome"] for r in data[224].get(s, [])}
            for k in a.keys() & b.keys():
                total += 1
                agree += a[k] == b[k]
        print(f"\nOutcomes equal flight for flight between the cameras: {agree} of {total}.")
    if 224 in data and all(s in data[224] for s in SETS) and (res / "px224_train9000.csv").exists():
        same = diff = 0
        for s in SETS:
            ref = {key(r): r for r in rows(REFERENCE_224[s])}
            for r in data[224][s]:
                q = ref.get(key(r))
                if q is not None and all(r[f] == q[f] for f in r if f not in IGNORED):
                    same += 1
                else:
                    diff += 1
        print(f"224 px flown again here: {same} rows equal to the reports' rows field for field, {diff} not.")


if __name__ == "__main__":
    main()
