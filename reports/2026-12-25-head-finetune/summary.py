#!/usr/bin/env python3
"""Tables of reports/2026-12-25-head-finetune from its runs directory: arrivals, collisions and
timeouts of each judged model on the fresh flights (training starts 9003-9005, held-out 9101),
per task; copies every judged flight's results.csv into results/.
    python3 reports/2026-12-25-head-finetune/summary.py RUNS_DIR"""
import csv
import shutil
import sys
from pathlib import Path

MODELS = ["prev", "calbn", "heads", "heads_s43", "heads_hi", "heads_cons", "heads_cons_nd", "heads_anchor"]
SETS = ["train9003", "train9004", "train9005", "holdout9101"]
here = Path(__file__).resolve().parent
runs = Path(sys.argv[1] if len(sys.argv) > 1 else here.parents[2] / "exp" / "heads")


def rows(name):
    out = []
    for s in SETS:
        p = runs / f"judge_{name}_{s}" / "results.csv"
        if not p.is_file():
            return None
        dst = here / "results" / f"{name}_{s}.csv"
        dst.parent.mkdir(exist_ok=True)
        shutil.copyfile(p, dst)
        with p.open() as f:
            out += [dict(r, set=s) for r in csv.DictReader(f)]
    return out


def tally(rs, task, sets=SETS):
    sel = [r for r in rs if r["task"] == task and r["set"] in sets]
    c = {"reached": 0, "collision": 0, "timeout": 0}
    for r in sel:
        k = "collision" if r["outcome"].startswith("collision") else r["outcome"]
        c[k] = c.get(k, 0) + 1
    return len(sel), c


lines = ["| model | stationary: reached / collision / timeout (of 120) | moving: reached / collision / timeout |"
         " training starts only, stationary / moving reached (of 72) | held-out only (of 48) |",
         "|---|---|---|---|---|"]
for name in MODELS:
    rs = rows(name)
    if rs is None:
        continue
    cells = []
    for task in ("stationary", "moving"):
        n, c = tally(rs, task)
        cells.append(f"{c['reached']} / {c['collision']} / {c['timeout']}" + ("" if n == 120 else f" (n={n})"))
    tr = [tally(rs, t, SETS[:3])[1]["reached"] for t in ("stationary", "moving")]
    ho = [tally(rs, t, SETS[3:])[1]["reached"] for t in ("stationary", "moving")]
    lines.append(f"| `{name}` | {cells[0]} | {cells[1]} | {tr[0]} / {tr[1]} | {ho[0]} / {ho[1]} |")
print("\n".join(lines))
