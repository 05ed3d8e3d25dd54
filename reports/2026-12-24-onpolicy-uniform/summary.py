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

print("\n| method | round k | on-policy frames from round k's flights / all so far | expert frames | "
      "measuring round k, s | mixed flights, s | training round k + 1, s |")
print("|---|---|---|---|---|---|---|")
for m, name in METHODS:
    for r in loops[m]:
        if not r["train_s"] and not r["measure_s"]:
            continue
        print(f"| {name} | {r['round']} | {r['onpolicy_frames']} / {r['onpolicy_frames_total']} | "
              f"{r['expert_frames'] or '-'} | {r['measure_s'] or '-'} | {r['collect_s'] or '-'} | {r['train_s'] or '-'} |")

# The last round's models on more heading sets (headings.sh writes headings.csv), pooled with
# the loop's own seed-9000 measurement of the same model (same hash).
hp = here / "headings.csv"
if hp.is_file():
    hrows = list(csv.DictReader(open(hp)))
    print("\n| method | round | seed 9000 (loop) | " + " | ".join(f"seed {s}" for s in (9001, 9002, 9003))
          + " | pooled: flights, reached ± SE / collisions / timeouts (%) |")
    print("|---|---|---|---|---|---|---|")
    for m, name in METHODS:
      for k in sorted({int(r["round"]) for r in hrows if r["method"] == m}):
        mine = [r for r in hrows if r["method"] == m and int(r["round"]) == k]
        sets = []
        loop = next((r for r in loops[m] if int(r["round"]) == k and r["train_reached_pct"]), None)
        if loop is not None and loop["model_sha256"] == mine[0]["model_sha256"]:
            n = int(loop["train_rollouts"])
            sets.append((9000, n, round(float(loop["train_reached_pct"]) * n / 100),
                         round(float(loop["train_collision_pct"]) * n / 100), round(float(loop["train_timeout_pct"]) * n / 100)))
        for r in mine:
            assert r["model_sha256"] == mine[0]["model_sha256"], f"{m}: two round-{k} models in headings.csv"
            sets.append((int(r["heading_seed"]), int(r["rollouts"]), int(r["reached"]), int(r["collision"]), int(r["timeout"])))
        by = {s[0]: s for s in sets}
        cell = lambda s: f"{100 * s[2] / s[1]:.1f} / {100 * s[3] / s[1]:.1f} / {100 * s[4] / s[1]:.1f}" if s else "-"
        n, a, c, t = (sum(s[i] for s in sets) for i in range(1, 5))
        se = 100 * math.sqrt((a / n) * (1 - a / n) / n)
        print(f"| {name} | {k} | " + " | ".join(cell(by.get(s)) for s in (9000, 9001, 9002, 9003))
              + f" | {n}: **{100 * a / n:.1f}** ± {se:.1f} / {100 * c / n:.1f} / {100 * t / n:.1f} |")

try:  # the figure needs matplotlib (training/.venv); the tables above do not
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
except ImportError:
    sys.exit(0)
fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
for m, name in METHODS:
    rows = [r for r in loops[m] if r["train_reached_pct"]]
    if not rows:
        continue
    k = [int(r["round"]) for r in rows]
    axes[0].plot(k, [float(r["train_reached_pct"]) for r in rows], "o-", label=name)
    axes[1].plot(k, [float(r["train_collision_pct"]) for r in rows], "o-", label=name)
for ax, what in zip(axes, ("reached", "collisions")):
    ax.set_xlabel("DAgger round (0 = offline model)")
    ax.set_ylabel(f"{what}, % of 48 training-start flights")
    ax.set_xticks(range(rounds + 1))
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
axes[0].legend()
fig.suptitle("The same on-policy protocol for every method (training starts, heading seed 9000)")
fig.tight_layout()
fig.savefig(here / "loops.png", dpi=110)
