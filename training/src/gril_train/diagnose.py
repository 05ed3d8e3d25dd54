"""Offline diagnosis of shipped policies on the held-out validation episodes (issue 6: why a policy
does or does not fly).

    python -m gril_train diagnose --data DIR --models models/gril_fp32.onnx,... --out FILE.md

For every model (run with onnxruntime on the same uint8 frames the pilot would feed it) and every
expert phase (takeoff, search, explore, approach, final, from the demonstrations' ``phase``
column) it reports the action MSE per component next to the variance of the expert's actions in
that phase (a model that only predicts the mean scores MSE = variance), the correlation between
predicted and expert yaw rate, and the mean predicted vs expert pitch (forward speed).

It also measures how much of the expert's yaw the image could explain at all: on frames where the
truck is visible, a linear fit of the yaw stick on the truck's horizontal image position (from the
log's ``truck_img_x``), and on the yellow-pixel centroid of the model-sized frame. A low R^2 means
the demonstrator's yaw is mostly driven by what the image does not show (route memory, hysteresis,
hand delay), which bounds what any reactive image-to-action policy can imitate.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from .config import Config
from .train import Prepared, prepare_data

COMPONENTS = ("roll", "pitch", "yaw_rate", "throttle")


def _phases(p: Prepared, data_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per validation sample: phase, truck visible, truck image x (NaN if not visible)."""
    phase, vis, tx, _ = _columns(p, data_dir)
    return phase, vis, tx


def _columns(p: Prepared, data_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per validation sample: phase, truck visible, truck image x (NaN if not visible), gaze
    pattern (``target``, ``motion_leading``, ``obstacle``, ``blink``, ...)."""
    phase, vis, tx, pat = [], [], [], []
    for name in p.val_episodes:
        ep = next(e for e in p.ds.episodes if e.name == name)
        keep = {f.name for f in ep.frames}
        with open(data_dir / name / "log.csv", newline="") as f:
            for r in csv.DictReader(f):
                if Path(r["rgb_addr"]).name not in keep:
                    continue
                phase.append(r.get("phase", ""))
                v = r.get("target_visible", "0") == "1"
                vis.append(v)
                tx.append(float(r.get("truck_img_x", "nan")) if v else np.nan)
                pat.append(r.get("gaze_pattern", ""))
    return np.array(phase), np.array(vis), np.array(tx, dtype=np.float64), np.array(pat)


def predict_gaze(model_path: str, frames: np.ndarray, contexts: np.ndarray | None = None) -> np.ndarray | None:
    """The model's ``gaze`` output per frame ([n, 2], x and y in [0, 1]), None without one."""
    from .export import ort_outputs, ort_session
    sess = ort_session(model_path)
    if "gaze" not in [o.name for o in sess.get_outputs()]:
        return None
    return ort_outputs(sess, frames, contexts)["gaze"].astype(np.float32)


def gaze_table(models: list[str], frames: np.ndarray, gaze: np.ndarray, valid: np.ndarray, pattern: np.ndarray,
               mean_fixation: np.ndarray, width_px: int = 224) -> list[str]:
    """Markdown rows: mean gaze error (pixels at ``width_px``) of each gaze model, of the image
    centre and of the mean training fixation, per gaze pattern. A head that beats neither
    baseline predicts nothing about where the pilot looks."""
    rows = ["| model | gaze pattern | frames | model error (px @224) | centre (0.5, 0.5) | mean fixation | "
            "model better than both |", "|---|---|---|---|---|---|---|"]
    for path in models:
        pred = predict_gaze(path, frames)
        if pred is None:
            continue
        for pt in ["all"] + sorted(set(pattern[valid]) - {""}):
            k = valid & ((pattern == pt) if pt != "all" else True)
            if k.sum() < 2:
                continue
            err = lambda g: float(np.linalg.norm((g - gaze[k]) * width_px, axis=1).mean())  # noqa: E731
            em, ec, ef = err(pred[k]), err(np.array([0.5, 0.5])), err(mean_fixation)
            rows.append(f"| `{path}` | {pt} | {k.sum()} | {em:.1f} | {ec:.1f} | {ef:.1f} | "
                        f"{'yes' if em < min(ec, ef) else 'no'} |")
    return rows


def _r2(x: np.ndarray, y: np.ndarray) -> float:
    if len(x) < 3 or np.var(y) == 0:
        return float("nan")
    a = np.c_[x, np.ones(len(x))]
    coef = np.linalg.lstsq(a, y, rcond=None)[0]
    return float(1.0 - np.mean((y - a @ coef) ** 2) / np.var(y))


def yellow_centroid_x(frames: np.ndarray, min_px: int = 3) -> np.ndarray:
    """Horizontal centroid (0..1) of truck-yellow pixels per uint8 [n, H, W, 3] frame (NaN if
    fewer than ``min_px``)."""
    f = frames.astype(np.int16)
    m = (f[..., 0] > 150) & (f[..., 1] > 120) & (f[..., 2] < 90) & (f[..., 0] - f[..., 2] > 100)
    cnt = m.sum(axis=(1, 2))
    xs = (np.arange(frames.shape[2]) + 0.5) / frames.shape[2]
    cx = (m * xs[None, None, :]).sum(axis=(1, 2)) / np.maximum(cnt, 1)
    return np.where(cnt >= min_px, cx, np.nan)


def predict(model_path: str, frames: np.ndarray, contexts: np.ndarray | None = None) -> np.ndarray:
    """The model's ``action`` per frame; a context model gets ``contexts`` (the frames' turn memory)."""
    from .export import ort_outputs
    return ort_outputs(model_path, frames, contexts)["action"].astype(np.float32)


def diagnose(data_dir: str | Path, models: list[str], cfg: Config, out_md: str | Path) -> str:
    data_dir = Path(data_dir)
    p = prepare_data(data_dir, cfg)
    s = p.val
    frames = p.frames[s.frame]
    act = s.action
    phase, vis, tx, pattern = _columns(p, data_dir)
    if len(phase) != len(s):
        raise RuntimeError(f"phase column has {len(phase)} rows for {len(s)} validation samples")
    lines = ["# Offline diagnosis on the validation episodes", "",
             f"Dataset `{p.ds.dataset_id}`: {len(p.val_episodes)} held-out episodes, {len(s)} frames "
             f"({cfg.data.height_px}x{cfg.data.width_px}, unaugmented). Regenerate with "
             "`training/.venv/bin/python -m gril_train diagnose --data DIR --models ... --out FILE`.", "",
             "## How much of the expert's yaw the image explains", ""]
    yaw = act[:, 2]
    m = vis & np.isfinite(tx)
    cx = yellow_centroid_x(frames)
    mc = np.isfinite(cx)
    lines += [f"- Frames with the truck visible: {m.mean() * 100:.0f}%; zero yaw stick on "
              f"{np.mean(yaw == 0) * 100:.0f}% of all frames.",
              f"- Yaw vs truck image x (log's projection), truck visible: R^2 = {_r2(tx[m] - 0.5, yaw[m]):.3f}, "
              f"corr = {np.corrcoef(tx[m], yaw[m])[0, 1]:.3f} (n = {m.sum()}).",
              f"- Yaw vs yellow-pixel centroid of the {cfg.data.width_px} px frame: "
              f"R^2 = {_r2(cx[mc] - 0.5, yaw[mc]):.3f} (n = {mc.sum()}).", ""]
    for lo, hi in ((0.0, 0.05), (0.05, 0.1), (0.1, 0.2), (0.2, 0.5)):
        k = m & (np.abs(tx - 0.5) >= lo) & (np.abs(tx - 0.5) < hi)
        if k.sum() == 0:
            continue
        sg = np.sign(tx[k] - 0.5) * yaw[k]
        lines.append(f"- Truck {lo:.2f}-{hi:.2f} of the width off centre (n = {k.sum()}): expert yaws "
                     f"toward it {np.mean(sg > 0) * 100:.0f}%, not at all {np.mean(sg == 0) * 100:.0f}%, "
                     f"away {np.mean(sg < 0) * 100:.0f}%.")
    lines += ["", "## Per model and phase", "",
              "MSE per component next to the expert's variance in that phase (predicting the phase mean "
              "scores MSE = variance); yaw corr: correlation of predicted and expert yaw; pitch: mean "
              "expert / predicted pitch stick (forward speed).", "",
              "| model | phase | frames | MSE roll / pitch / yaw / thr | variance roll / pitch / yaw / thr "
              "| yaw corr | pitch expert / pred |", "|---|---|---|---|---|---|---|"]
    for path in models:
        pred = predict(path, frames, s.context)
        for ph in ["all"] + sorted(set(phase)):
            k = np.ones(len(s), bool) if ph == "all" else phase == ph
            if k.sum() < 2:
                continue
            mse = ((pred[k] - act[k]) ** 2).mean(0)
            var = act[k].var(0)
            c = (np.corrcoef(pred[k, 2], act[k, 2])[0, 1]
                 if act[k, 2].std() > 0 and pred[k, 2].std() > 0 else float("nan"))
            lines.append(f"| `{path}` | {ph} | {k.sum()} | "
                         f"{' / '.join(f'{v:.4f}' for v in mse)} | {' / '.join(f'{v:.4f}' for v in var)} | "
                         f"{c:.2f} | {act[k, 1].mean():.3f} / {pred[k, 1].mean():.3f} |")
    tr_valid = p.train.gaze_valid
    mean_fix = (np.nanmean(p.train.gaze[tr_valid], axis=0) if tr_valid.any() else np.array([0.5, 0.5]))
    g_rows = gaze_table(models, frames, s.gaze, s.gaze_valid, pattern, mean_fix)
    if len(g_rows) > 2:
        lines += ["", "## Gaze head against constant baselines", "",
                  f"Mean distance (pixels in the 224 px frame) between predicted and recorded gaze on the "
                  f"validation frames with a valid gaze sample, per gaze pattern of the demonstrator, next to "
                  f"the image centre and the mean fixation of the training split "
                  f"({mean_fix[0]:.3f}, {mean_fix[1]:.3f}).", ""] + g_rows
    text = "\n".join(lines) + "\n"
    out_md = Path(out_md)
    out_md.parent.mkdir(parents=True, exist_ok=True)
    out_md.write_text(text)
    return text
