#!/usr/bin/env python3
"""Where the shipped GRIL's failed flights lose the truck (a diagnostic, no training):
lost_truck.py COLLECTION_DIR prints, for every episode of a labelled collection (`gril-pilot eval
--collect`, pure policy), its outcome, the share of frames with the truck in view, the distance at
the start and the closest, when it was first seen, and the shadow expert's phases over time; then
how many failures had seen the truck before losing it for good. The collection of this report:
run.sh's `diag_holdout` (the shipped model, holdout starts, heading seed 9100, stationary).
With a second argument PNG (needs matplotlib: training/.venv/bin/python) it also plots the failed
flights' tracks, coloured by the shadow expert's phase, thick where the truck is in view."""
import collections
import csv
import json
import sys
from pathlib import Path


def main():
    d = Path(sys.argv[1])
    man = json.loads((d / "manifest.json").read_text())
    fails = collections.Counter()
    print("| episode | outcome | truck in view | start / closest distance, m | first seen, s | phases (from s) |")
    print("|---|---|---|---|---|---|")
    for e in man["episodes"]:
        with open(d / e["dir"] / "log.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        vis = sum(r["target_visible"] == "1" for r in rows) / len(rows)
        d0 = float(rows[0]["truck_dist_m"])
        dmin = min(float(r["truck_dist_m"]) for r in rows)
        first = next((float(r["t_s"]) for r in rows if r["target_visible"] == "1"), None)
        segs, prev = [], None
        for r in rows:
            if r["phase"] != prev:
                segs.append(f"{r['phase']} {float(r['t_s']):.0f}")
                prev = r["phase"]
        out = e["outcome"]
        print(f"| {e['dir']} | {out} | {vis:.2f} | {d0:.0f} / {dmin:.0f} | "
              f"{'-' if first is None else f'{first:.1f}'} | {', '.join(segs[:10])} |")
        if out != "reached":
            kind = "timeout" if out == "timeout" else "collision"
            fails[(kind, "seen" if first is not None else "never seen")] += 1
    print()
    for (kind, seen), n in sorted(fails.items()):
        print(f"{kind}, truck {seen}: {n}")
    if len(sys.argv) > 2:
        plot(d, [e for e in man["episodes"] if e["outcome"] != "reached"], Path(sys.argv[2]))


def plot(d, episodes, png):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    colour = {"takeoff": "k", "search": "tab:blue", "explore": "tab:purple", "approach": "tab:green",
              "final": "tab:cyan"}
    cols = 4
    rows_n = (len(episodes) + cols - 1) // cols
    fig, axs = plt.subplots(rows_n, cols, figsize=(4 * cols, 4 * rows_n), squeeze=False)
    for ax in axs.flat:
        ax.axis("off")
    for ax, e in zip(axs.flat, episodes):
        ax.axis("on")
        with open(d / e["dir"] / "log.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        east = [float(r["y"]) for r in rows]
        north = [float(r["x"]) for r in rows]
        for i in range(len(rows) - 1):
            ax.plot(east[i:i + 2], north[i:i + 2], color=colour.get(rows[i]["phase"], "grey"),
                    lw=2.5 if rows[i]["target_visible"] == "1" else 0.8)
        for i in range(0, len(rows), 150):
            ax.annotate(f"{float(rows[i]['t_s']):.0f} s", (east[i], north[i]), fontsize=7)
        ax.plot(float(rows[0]["truck_y"]), float(rows[0]["truck_x"]), "*", color="gold", ms=14, mec="k")
        ax.plot(east[0], north[0], "ko")
        ax.set_title(f"{e['dir']}: {e['outcome']}", fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_xlabel("east, m")
        ax.set_ylabel("north, m")
    handles = [plt.Line2D([], [], color=c, label=k) for k, c in colour.items()]
    fig.legend(handles=handles, loc="lower center", ncol=len(handles),
               title="shadow expert's phase (thick: truck in view; star: truck; dot: start)")
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(png, dpi=70)


if __name__ == "__main__":
    main()
