#!/usr/bin/env python3
"""Where the shadow expert's labels and the shipped GRIL's own actions differ, on the shipped
model's measurement flights (the far report's `onpolicy` set: training starts, heading set 9000,
the pure policy flew every frame): label_gap.py FAR_RUNS_DIR (reports/2026-12-25-far-starts' RUNS_DIR,
with onpolicy/ and onpolicy_report/flightlogs/). Each labelled frame is matched to the pilot's
tick that answered it (by capture time); the gap is label - policy per stick, by the flight's
outcome and the expert's phase, stationary task. Prints a markdown table."""
import csv
import glob
import os
import statistics as st
import sys
from collections import defaultdict


def num(x):
    try:
        return float(x)
    except ValueError:
        return None


def main():
    runs = sys.argv[1]
    res = {(r["task"], r["start"], r["rollout"]): r["outcome"]
           for r in csv.DictReader(open(os.path.join(runs, "onpolicy_report", "results.csv")))}
    axes = (("act_roll", "act_roll"), ("act_pitch", "act_pitch"), ("act_yaw", "act_yaw_rate"), ("act_throttle", "act_throttle"))
    gaps = defaultdict(lambda: defaultdict(list))
    for ep in sorted(glob.glob(os.path.join(runs, "onpolicy", "stationary_l*", "fly*"))):
        start = ep.split("_l")[-1].split(os.sep)[0]
        outcome = res.get(("stationary", start, "0"), "?").split(":")[0]
        ticks = glob.glob(os.path.join(runs, "onpolicy_report", "flightlogs", f"m0_gril_int8_stationary_s{start}_r0_*.ticks.csv"))
        if not ticks:
            continue
        by_ms = {round(num(r["frame_capture_s"]) * 1000): r for r in csv.DictReader(open(ticks[0]))
                 if num(r["frame_capture_s"]) is not None}
        for r in csv.DictReader(open(os.path.join(ep, "log.csv"))):
            if r["phase"] == "takeoff":
                continue
            t = round(float(r["t_s"]) * 1000)
            k = by_ms.get(t) or by_ms.get(t - 1) or by_ms.get(t + 1)
            if k is None:
                continue
            d = [(num(r[a]), num(k[b])) for a, b in axes]
            if any(x is None or y is None for x, y in d):
                continue
            g = gaps[(outcome, r["phase"])]
            for (a, _), (x, y) in zip(axes, d):
                g[a].append(x - y)
    print("| outcome | expert phase | frames | roll | pitch | yaw | throttle |")
    print("|---|---|---|---|---|---|---|")
    for (outcome, phase), g in sorted(gaps.items()):
        cells = [f"{st.mean(g[a]):+.3f} / {st.mean(abs(v) for v in g[a]):.3f}" for a, _ in axes]
        print(f"| {outcome} | {phase} | {len(g['act_roll'])} | " + " | ".join(cells) + " |")
    print("\nEach cell: mean / mean absolute of label - policy (normalized sticks, +-1 full scale).")


if __name__ == "__main__":
    main()
