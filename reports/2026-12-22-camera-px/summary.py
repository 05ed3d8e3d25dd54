"""Summarizes run.sh's output folder: closed-loop outcomes and throughput per camera size."""
import collections
import csv
import re
import sys
from pathlib import Path

out = Path(sys.argv[1])
print("| camera | heading seed | reached | collision | timeout | rows agreeing with 224 px |")
print("|---|---|---|---|---|---|")
tot = collections.defaultdict(collections.Counter)
for px in (224, 112, 96):
    for seed in (9000, 9001):
        d = out / f"train_{px}_{seed}"
        if not (d / "results.csv").exists():
            continue
        rows = list(csv.DictReader(open(d / "results.csv")))
        ref = {(r["start"], r["rollout"]): r["outcome"]
               for r in csv.DictReader(open(out / f"train_224_{seed}" / "results.csv"))}
        agree = sum(ref.get((r["start"], r["rollout"])) == r["outcome"] for r in rows)
        c = collections.Counter(r["outcome"] for r in rows)
        tot[px].update(c)
        print(f"| {px} | {seed} | {c['reached']} | {c['collision']} | {c['timeout']} | {agree} of {len(rows)} |")
for px, c in tot.items():
    n = sum(c.values())
    print(f"| {px} | both | {c['reached']} of {n} | {c['collision']} | {c['timeout']} | |")
print()
print("| camera | jobs | throughput line |")
print("|---|---|---|")
for jobs in (2, 3):
    for px in (224, 112):
        log = out / f"bench_{px}_j{jobs}.log"
        if log.exists():
            m = re.search(r"throughput: (.*)", log.read_text())
            print(f"| {px} | {jobs} | {m.group(1) if m else '?'} |")
