"""A tiny generator of the demonstration layout for tests.

``<root>/<task>_l<start>/fly<n>/rgb/rgb_<i>.png`` + ``log.csv`` + ``meta.json``, and ``manifest.json``.
Each frame is noise with a yellow blob (the "truck"); gaze is on the blob; yaw steers toward it
(exactly 0 when the blob is near the centre column), roll follows yaw, pitch and throttle constant.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
from PIL import Image

HEADER = "rgb_addr,gaze_x,gaze_y,act_roll,act_pitch,act_yaw,act_throttle,t_s,x,y,z,yaw,target_visible"


def blob_image(rng: np.random.Generator, size: int, bx: float, by: float) -> np.ndarray:
    img = rng.integers(30, 90, size=(size, size, 3), dtype=np.uint8)
    img[size // 2:, :, 1] += 40  # greenish ground
    yy, xx = np.mgrid[0:size, 0:size]
    r = max(2, size // 10)
    m = (xx - bx * size) ** 2 + (yy - by * size) ** 2 <= r * r
    img[m] = (230, 200, 20)
    return img


def write_episode(ep_dir: Path, rng: np.random.Generator, n_frames: int, size: int, success: bool = True,
                  invalid_gaze_every: int = 5, start: int = 0) -> None:
    (ep_dir / "rgb").mkdir(parents=True, exist_ok=True)
    rows = [HEADER]
    bx = rng.uniform(0.15, 0.85)
    by = rng.uniform(0.35, 0.65)
    for i in range(n_frames):
        Image.fromarray(blob_image(rng, size, bx, by)).save(ep_dir / "rgb" / f"rgb_{i}.png")
        yaw = float(np.clip((bx - 0.5) * 3.0, -1, 1))
        if abs(bx - 0.5) < 0.08:
            yaw = 0.0
        roll = 0.3 * yaw
        gx, gy = (bx, by) if (invalid_gaze_every == 0 or i % invalid_gaze_every) else (-1.0, -1.0)
        rows.append(f"rgb/rgb_{i}.png,{gx:.6f},{gy:.6f},{roll:.6f},0.5,{yaw:.6f},0.1,{0.1 * i:.2f},0,0,-10,0,1")
        bx = float(np.clip(bx - 0.08 * yaw + rng.normal(0, 0.02), 0.05, 0.95))
    (ep_dir / "log.csv").write_text("\n".join(rows) + "\n")
    (ep_dir / "meta.json").write_text(json.dumps({"seed": int(rng.integers(1 << 30)), "start": start,
                                                  "success": success}))


def make_dataset(root: Path, n_episodes: int = 6, n_frames: int = 12, size: int = 48, seed: int = 0,
                 with_failed: bool = True) -> Path:
    rng = np.random.default_rng(seed)
    root.mkdir(parents=True, exist_ok=True)
    for e in range(n_episodes):
        write_episode(root / f"stationary_l{e % 3}" / f"fly{e}", rng, n_frames, size, start=e % 3)
    if with_failed:
        write_episode(root / "stationary_l0" / "fly99", rng, n_frames, size, success=False)
        write_episode(root / "failed" / "stationary_l1" / "fly0", rng, n_frames, size)
    h = hashlib.sha256()
    for p in sorted(root.rglob("log.csv")):
        h.update(p.read_bytes())
    (root / "manifest.json").write_text(json.dumps({"id": "testdemo", "sha256": h.hexdigest()}))
    return root
