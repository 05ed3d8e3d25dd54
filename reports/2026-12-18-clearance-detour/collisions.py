"""Where the collisions of a measurement happened: for every collision rollout in each
results.csv, the expert's look-ahead clearances (gril-sim clearance) along its trajectory, 2, 1
and 0.5 s before the collision: the least clearance and its direction, the least within the
camera's +-45 degrees, and straight ahead. Usage (repository root):

    training/.venv/bin/python reports/2026-12-18-clearance-detour/collisions.py NAME=MEASURE_DIR ...
"""
import csv
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

DEG = np.arange(-90, 91, 5)
VISIBLE = np.abs(DEG) <= 45


def main(args: list[str]) -> None:
    tmp = Path(tempfile.mkdtemp(prefix="gril_coll_"))
    sets = dict(a.split("=", 1) for a in args)
    for name, d in sets.items():
        for r in csv.DictReader(open(Path(d, "results.csv"))):
            if r["outcome"] != "collision":
                continue
            ep = tmp / name / f"s{r['start']}_r{r['rollout']}"
            ep.mkdir(parents=True)
            rows = list(csv.DictReader(open(Path(d, r["trajectory"]))))
            with open(ep / "log.csv", "w") as f:
                f.write("rgb_addr,t_s,x,y,z,yaw\n")
                for q in rows:
                    f.write(f",{q['t_s']},{q['north_m']},{q['east_m']},{q['down_m']},{q['yaw_rad']}\n")
    subprocess.run(["target/release/gril-sim", "clearance", str(tmp)], check=True, capture_output=True)
    for name in sets:
        ahead = 0
        eps = sorted((tmp / name).glob("*"))
        print(f"== {name}: {len(eps)} collisions")
        for ep in eps:
            c = np.loadtxt(ep / "clearance.csv", delimiter=",", skiprows=1, ndmin=2)
            t = np.loadtxt(ep / "log.csv", delimiter=",", skiprows=1, usecols=(1, 2, 3), ndmin=2)
            end = t[-1, 0]
            i1 = np.searchsorted(t[:, 0], end - 1.0)
            i2 = min(i1 + 5, len(t) - 1)
            speed = np.hypot(*(t[i2, 1:3] - t[i1, 1:3])) / max(t[i2, 0] - t[i1, 0], 1e-3)
            cells = []
            for dt in (2.0, 1.0, 0.5):
                row = c[np.searchsorted(t[:, 0], end - dt)]
                j = int(np.argmin(row))
                cells.append(f"T-{dt}: least {row.min():4.1f} m at {DEG[j]:+3d} deg, in view {row[VISIBLE].min():4.1f}, ahead {row[18]:4.1f}")
            row1 = c[i1]
            ahead += row1[VISIBLE].min() < row1.min() + 0.3
            print(f"{ep.name:8s} {speed:.1f} m/s | " + " | ".join(cells))
        print(f"{ahead} of {len(eps)}: the obstacle was in the camera's view 1 s before")
    shutil.rmtree(tmp)


if __name__ == "__main__":
    main(sys.argv[1:])
