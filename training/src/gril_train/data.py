"""Demonstration reader, validation and decoded-frame cache.

Layout (the GRIL reference layout, docs/architecture.md "Demonstrations"):
``<root>/<task>_l<start>/fly<n>/rgb/rgb_<i>.png`` + ``log.csv`` + ``meta.json``, and a dataset
``manifest.json`` at the root. ``log.csv`` starts with the columns
``rgb_addr,gaze_x,gaze_y,act_roll,act_pitch,act_yaw,act_throttle``; extra columns are ignored.
A gaze of -1 (or any coordinate outside [0, 1]) marks an invalid gaze sample: the frame is kept for
the action loss and masked out of every gaze loss.
"""

from __future__ import annotations

import csv
import hashlib
import json
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

log = logging.getLogger(__name__)

REQUIRED_COLUMNS = ("rgb_addr", "gaze_x", "gaze_y", "act_roll", "act_pitch", "act_yaw", "act_throttle")
ACTION_COLUMNS = ("act_roll", "act_pitch", "act_yaw", "act_throttle")
ACTION_ORDER = "roll,pitch,yaw_rate,throttle"
# Actions are normalized stick values; allow a small numeric overshoot before calling a row bad.
ACTION_LIMIT = 1.0 + 1e-3


#: `clearance.csv` (written by `gril-sim clearance` beside log.csv): the expert's look-ahead free
#: distance along each probe, one column per direction relative to the heading (+ = right).
CLEARANCE_DEG = tuple(range(-90, 91, 5))
CLEARANCE_COLUMNS = len(CLEARANCE_DEG)
CLEARANCE_HEADER = tuple(f"clear_m_{d}" for d in CLEARANCE_DEG)
#: The probes' range (perception `fan_range_m`): a clearance is at most this, m.
CLEARANCE_RANGE_M = 20.0


def clearance_columns(half_deg: float) -> np.ndarray:
    """Indices of the clearance probes within +-half_deg of the heading."""
    return np.flatnonzero(np.abs(np.asarray(CLEARANCE_DEG, dtype=np.float64)) <= half_deg + 1e-9)


class DatasetError(ValueError):
    """The demonstration folder is missing, malformed, or has too many invalid rows."""


@dataclass
class Episode:
    """One demonstration trajectory (a ``fly<n>`` folder)."""

    path: Path
    name: str  # relative to the dataset root, e.g. "stationary_l3/fly0"
    frames: list[Path]  # valid rows only
    actions: np.ndarray  # [n, 4] float32 roll, pitch, yaw_rate, throttle
    gaze: np.ndarray  # [n, 2] float32 x (col), y (row) in [0, 1]; NaN where invalid
    gaze_valid: np.ndarray  # [n] bool
    meta: dict
    # [n] float32: the yaw command that was executed at each frame, the source of the turn-memory
    # context. Demonstrations: the expert's act_yaw. On-policy episodes: the `policy_yaw` column
    # where the collection logged it (frames the pilot flew), else act_yaw.
    ctx_yaw: np.ndarray | None = None
    # [n, 2] float32: horizontal velocity in the heading frame (forward, right) / VELOCITY_SCALE_MPS,
    # clamped to +-VELOCITY_CLAMP, from the log's vx, vy, yaw (zeros where the log has none).
    body_vel: np.ndarray | None = None
    # [n, CLEARANCE_COLUMNS] float32: the episode's clearance.csv rows for the valid rows (m);
    # NaN where the episode has none (a training-only auxiliary target).
    clearance: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.ctx_yaw is None:
            self.ctx_yaw = self.actions[:, 2].copy()
        if self.body_vel is None:
            self.body_vel = np.zeros((len(self.frames), 2), dtype=np.float32)
        if self.clearance is None:
            self.clearance = np.full((len(self.frames), CLEARANCE_COLUMNS), np.nan, dtype=np.float32)


@dataclass
class ValidationReport:
    episodes_found: int = 0
    episodes_used: int = 0
    episodes_skipped_failed: int = 0
    rows_total: int = 0
    rows_used: int = 0
    rows_missing_frame: int = 0
    rows_bad_value: int = 0
    gaze_invalid: int = 0
    problems: list[str] = field(default_factory=list)

    def summary(self) -> str:
        return (f"{self.episodes_used}/{self.episodes_found} episodes used "
                f"({self.episodes_skipped_failed} failed skipped), {self.rows_used}/{self.rows_total} rows "
                f"({self.rows_missing_frame} missing frame, {self.rows_bad_value} bad value), "
                f"{self.gaze_invalid} rows with invalid gaze (masked)")


@dataclass
class Dataset:
    root: Path
    dataset_id: str
    sha256: str
    episodes: list[Episode]
    report: ValidationReport

    @property
    def n_frames(self) -> int:
        return sum(len(e.frames) for e in self.episodes)


def _parse_float(s: str) -> float:
    return float(s.strip())


def _is_failed(root: Path, ep_dir: Path, meta: dict) -> bool:
    rel_parts = ep_dir.relative_to(root).parts
    if "failed" in rel_parts:
        return True
    if meta.get("on_policy") is True:
        # On-policy (DAgger) episodes: the labels are the shadow expert's whatever the learned
        # pilot's flight ended in, so a crashed rollout is usable data, not a failed demonstration.
        return False
    success = meta.get("success")
    return success is False


def _resolve_frame(ep_dir: Path, addr: str) -> Path | None:
    addr = addr.strip()
    if not addr:
        return None
    p = Path(addr)
    candidates = [p] if p.is_absolute() else [ep_dir / p, ep_dir / "rgb" / p.name]
    for c in candidates:
        if c.is_file():
            return c
    return None


def read_episode(root: Path, ep_dir: Path, report: ValidationReport) -> Episode | None:
    """Read and validate one episode; invalid rows are dropped and counted in ``report``."""
    name = str(ep_dir.relative_to(root))
    meta_path = ep_dir / "meta.json"
    meta: dict = {}
    if meta_path.is_file():
        try:
            meta = json.loads(meta_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DatasetError(f"{meta_path}: not valid JSON: {e}") from e
        if not isinstance(meta, dict):
            raise DatasetError(f"{meta_path}: expected a JSON object")
    log_path = ep_dir / "log.csv"
    try:
        with log_path.open(newline="") as f:
            reader = csv.reader(f)
            try:
                header = [h.strip() for h in next(reader)]
            except StopIteration:
                raise DatasetError(f"{log_path}: empty file (no header)") from None
            missing = [c for c in REQUIRED_COLUMNS if c not in header]
            if missing:
                raise DatasetError(f"{log_path}: missing columns {missing}; header is {header}")
            idx = {c: header.index(c) for c in REQUIRED_COLUMNS}
            for c in ("policy_yaw", "executed", "yaw", "t_s", "vx", "vy"):
                if c in header:
                    idx[c] = header.index(c)
            rows = list(reader)
    except UnicodeDecodeError as e:
        raise DatasetError(f"{log_path}: not UTF-8 text: {e}") from e

    clear_rows = read_clearance(ep_dir, report)
    clearance: list[np.ndarray] = []
    data_row = -1
    frames: list[Path] = []
    actions: list[list[float]] = []
    gaze: list[list[float]] = []
    valid: list[bool] = []
    ctx_yaw: list[float] = []
    by_policy: list[bool] = []  # executed by the learned pilot, with no policy_yaw logged
    heading: list[float] = []
    times: list[float] = []
    body_vel: list[list[float]] = []
    for line_no, row in enumerate(rows, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        data_row += 1
        report.rows_total += 1
        if len(row) < len(header):
            report.rows_bad_value += 1
            report.problems.append(f"{log_path}:{line_no}: {len(row)} fields, header has {len(header)}")
            continue
        try:
            act = [_parse_float(row[idx[c]]) for c in ACTION_COLUMNS]
            gx, gy = _parse_float(row[idx["gaze_x"]]), _parse_float(row[idx["gaze_y"]])
        except ValueError:
            report.rows_bad_value += 1
            report.problems.append(f"{log_path}:{line_no}: non-numeric action or gaze")
            continue
        if not all(math.isfinite(a) and abs(a) <= ACTION_LIMIT for a in act):
            report.rows_bad_value += 1
            report.problems.append(f"{log_path}:{line_no}: action {act} not finite or outside [-1, 1]")
            continue
        frame = _resolve_frame(ep_dir, row[idx["rgb_addr"]])
        if frame is None:
            report.rows_missing_frame += 1
            report.problems.append(f"{log_path}:{line_no}: frame {row[idx['rgb_addr']]!r} not found")
            continue
        g_ok = math.isfinite(gx) and math.isfinite(gy) and 0.0 <= gx <= 1.0 and 0.0 <= gy <= 1.0
        if not g_ok:
            report.gaze_invalid += 1
        executed = act[2]
        policy_flew = meta.get("on_policy") is True and ("executed" not in idx or row[idx["executed"]].strip() != "expert")
        derive = False
        if policy_flew:
            py = math.nan
            if "policy_yaw" in idx:
                try:
                    py = _parse_float(row[idx["policy_yaw"]])
                except ValueError:
                    pass
            if math.isfinite(py):
                executed = py
            else:
                derive = "yaw" in idx and "t_s" in idx
        hd, ts = math.nan, math.nan
        if "yaw" in idx and "t_s" in idx:
            try:
                hd, ts = _parse_float(row[idx["yaw"]]), _parse_float(row[idx["t_s"]])
            except ValueError:
                derive = False
        bv = [0.0, 0.0]
        if "vx" in idx and "vy" in idx and math.isfinite(hd):
            try:
                bv = body_velocity(_parse_float(row[idx["vx"]]), _parse_float(row[idx["vy"]]), hd)
            except ValueError:
                pass
        body_vel.append(bv)
        clearance.append(clear_rows[data_row] if clear_rows is not None and data_row < len(clear_rows)
                         else np.full(CLEARANCE_COLUMNS, np.nan, dtype=np.float32))
        frames.append(frame)
        ctx_yaw.append(executed)
        by_policy.append(derive)
        heading.append(hd)
        times.append(ts)
        actions.append([max(-1.0, min(1.0, a)) for a in act])
        gaze.append([gx, gy] if g_ok else [math.nan, math.nan])
        valid.append(g_ok)
    _yaw_from_heading(ctx_yaw, by_policy, heading, times)
    if clear_rows is not None and len(clear_rows) != data_row + 1:
        report.problems.append(f"{ep_dir / 'clearance.csv'}: {len(clear_rows)} rows, log.csv has {data_row + 1}; "
                               "not used (run `gril-sim clearance --force`)")
        clearance = [np.full(CLEARANCE_COLUMNS, np.nan, dtype=np.float32)] * len(frames)
    report.rows_used += len(frames)
    if not frames:
        report.problems.append(f"{ep_dir}: no usable rows")
        return None
    return Episode(path=ep_dir, name=name, frames=frames,
                   actions=np.asarray(actions, dtype=np.float32),
                   gaze=np.asarray(gaze, dtype=np.float32),
                   gaze_valid=np.asarray(valid, dtype=bool), meta=meta,
                   ctx_yaw=np.asarray(ctx_yaw, dtype=np.float32),
                   body_vel=np.asarray(body_vel, dtype=np.float32).reshape(-1, 2),
                   clearance=np.asarray(clearance, dtype=np.float32).reshape(-1, CLEARANCE_COLUMNS))


def read_clearance(ep_dir: Path, report: ValidationReport) -> np.ndarray | None:
    """The episode's ``clearance.csv`` as [rows, CLEARANCE_COLUMNS] float32 (m), or None when it
    has none. A file with another header, or a row count unlike log.csv's, is not used (counted
    in ``report.problems``): the clearances are an optional training-only target."""
    path = ep_dir / "clearance.csv"
    if not path.is_file():
        return None
    try:
        with path.open(newline="") as f:
            lines = [ln for ln in f.read().splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as e:
        report.problems.append(f"{path}: unreadable, not used: {e}")
        return None
    header = tuple(h.strip() for h in lines[0].split(",")) if lines else ()
    if header != CLEARANCE_HEADER:
        report.problems.append(f"{path}: header is not {CLEARANCE_HEADER[0]}..{CLEARANCE_HEADER[-1]}, not used")
        return None
    try:
        a = np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]], dtype=np.float32)
    except ValueError:
        report.problems.append(f"{path}: non-numeric value, not used")
        return None
    if a.size == 0:
        return np.zeros((0, CLEARANCE_COLUMNS), dtype=np.float32)
    if a.ndim != 2 or a.shape[1] != CLEARANCE_COLUMNS:
        report.problems.append(f"{path}: rows of {a.shape[-1]} values, expected {CLEARANCE_COLUMNS}, not used")
        return None
    return a


#: The pilot's yaw rate at a yaw action of 1 (config `mapping.max_yaw_rate_dps`, default 90): how
#: an on-policy episode without a logged `policy_yaw` turns its measured heading rate into the
#: yaw command the learned pilot executed.
DEFAULT_MAX_YAW_RATE_DPS = 90.0


#: Velocity that maps to 1.0 in the body-velocity context (src/policy/context.rs), m/s.
VELOCITY_SCALE_MPS = 4.0
#: Largest magnitude of a scaled velocity context value.
VELOCITY_CLAMP = 2.0


def body_velocity(vn_mps: float, ve_mps: float, yaw_rad: float) -> list[float]:
    """NED horizontal velocity in the heading frame (forward, right), scaled and clamped: the
    pilot's ``context::body_velocity``. Non-finite input gives zeros."""
    if not (math.isfinite(vn_mps) and math.isfinite(ve_mps) and math.isfinite(yaw_rad)):
        return [0.0, 0.0]
    s, c = math.sin(yaw_rad), math.cos(yaw_rad)
    k = lambda v: max(-VELOCITY_CLAMP, min(VELOCITY_CLAMP, v / VELOCITY_SCALE_MPS))  # noqa: E731
    return [k(vn_mps * c + ve_mps * s), k(-vn_mps * s + ve_mps * c)]


def _yaw_from_heading(ctx_yaw: list[float], by_policy: list[bool], heading: list[float], times: list[float],
                      max_yaw_rate_dps: float = DEFAULT_MAX_YAW_RATE_DPS) -> None:
    """For frames the learned pilot flew in an episode that did not log its yaw command, estimate
    that command from the heading's rate to the next frame (in place)."""
    n = len(ctx_yaw)
    for i in range(n):
        if not by_policy[i]:
            continue
        j = i + 1 if i + 1 < n else i - 1
        if j < 0 or not (math.isfinite(heading[i]) and math.isfinite(heading[j])):
            continue
        dt = times[j] - times[i]
        if dt == 0 or not math.isfinite(dt):
            continue
        dyaw = (heading[j] - heading[i] + math.pi) % (2 * math.pi) - math.pi
        ctx_yaw[i] = max(-1.0, min(1.0, math.degrees(dyaw / dt) / max_yaw_rate_dps))


def _manifest_identity(root: Path, episodes: list[Episode]) -> tuple[str, str]:
    """Dataset id and sha256 from ``manifest.json``; without one, hash the logs and frame sizes."""
    man = root / "manifest.json"
    if man.is_file():
        try:
            m = json.loads(man.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DatasetError(f"{man}: not valid JSON: {e}") from e
        if not isinstance(m, dict):
            raise DatasetError(f"{man}: expected a JSON object")
        sha = None
        for key in ("sha256", "content_sha256", "content_hash", "hash"):
            v = m.get(key)
            if isinstance(v, str) and v:
                sha = v.removeprefix("sha256:")
                break
        if sha is None:
            sha = hashlib.sha256(man.read_bytes()).hexdigest()
            log.warning("%s has no sha256/content_hash field; using the manifest file's own hash", man)
        ds_id = None
        for key in ("id", "dataset_id", "name"):
            v = m.get(key)
            if isinstance(v, str) and v:
                ds_id = v
                break
        return ds_id or root.name, sha
    h = hashlib.sha256()
    for ep in episodes:
        h.update(ep.name.encode())
        h.update((ep.path / "log.csv").read_bytes())
        for fr in ep.frames:
            h.update(f"{fr.name}:{fr.stat().st_size}".encode())
    log.warning("%s has no manifest.json; dataset hash computed from logs and frame sizes", root)
    return root.name, h.hexdigest()


def find_episode_dirs(root: Path) -> list[Path]:
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dirnames.sort()
        if "log.csv" in filenames:
            out.append(Path(dirpath))
    return sorted(out)


def load_dataset(root: str | Path, include_failed: bool = False,
                 max_bad_row_fraction: float = 0.05) -> Dataset:
    """Read every episode under ``root``, validate it, and return the usable data."""
    root = Path(root).resolve()
    if not root.is_dir():
        raise DatasetError(f"dataset folder not found: {root}")
    report = ValidationReport()
    episodes: list[Episode] = []
    for ep_dir in find_episode_dirs(root):
        report.episodes_found += 1
        meta_path = ep_dir / "meta.json"
        meta = {}
        if meta_path.is_file():
            try:
                meta = json.loads(meta_path.read_text())
            except (json.JSONDecodeError, UnicodeDecodeError) as e:
                raise DatasetError(f"{meta_path}: not valid JSON: {e}") from e
        if not include_failed and _is_failed(root, ep_dir, meta if isinstance(meta, dict) else {}):
            report.episodes_skipped_failed += 1
            continue
        ep = read_episode(root, ep_dir, report)
        if ep is not None:
            episodes.append(ep)
    report.episodes_used = len(episodes)
    if not episodes:
        raise DatasetError(f"no usable episodes under {root} ({report.summary()})")
    bad = report.rows_missing_frame + report.rows_bad_value
    if report.rows_total and bad / report.rows_total > max_bad_row_fraction:
        shown = "; ".join(report.problems[:5])
        raise DatasetError(f"{bad}/{report.rows_total} rows invalid (> {max_bad_row_fraction:.0%}) in {root}: "
                           f"{shown}")
    for p in report.problems[:20]:
        log.warning("%s", p)
    ds_id, sha = _manifest_identity(root, episodes)
    log.info("dataset %s: %s", ds_id, report.summary())
    return Dataset(root=root, dataset_id=ds_id, sha256=sha, episodes=episodes, report=report)


def decode_frame(path: Path, height_px: int, width_px: int) -> np.ndarray:
    """Decode an image to uint8 RGB [H, W, 3] at the training size (bilinear, antialiased)."""
    try:
        with Image.open(path) as im:
            im = im.convert("RGB")
            if im.size != (width_px, height_px):
                im = im.resize((width_px, height_px), Image.Resampling.BILINEAR)
            return np.asarray(im, dtype=np.uint8)
    except OSError as e:
        raise DatasetError(f"cannot decode frame {path}: {e}") from e


def frame_cache(ds: Dataset, height_px: int, width_px: int, cache_dir: str | Path,
                progress: bool = False) -> np.ndarray:
    """All frames of ``ds`` (episode order) decoded into one uint8 [N, H, W, 3] ``.npy`` memmap.

    The cache key covers the dataset hash, the frame list and the resolution, so a changed dataset
    or size builds a new cache; a complete cache is reused read-only.
    """
    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    key = hashlib.sha256()
    key.update(f"{ds.sha256}|{height_px}x{width_px}|bilinear|".encode())
    for ep in ds.episodes:
        for fr in ep.frames:
            key.update(str(fr.relative_to(ds.root)).encode())
            key.update(b"\0")
    digest = key.hexdigest()[:16]
    path = cache_dir / f"frames_{ds.dataset_id}_{height_px}x{width_px}_{digest}.npy"
    done = path.with_suffix(".done")
    n = ds.n_frames
    if path.is_file() and done.is_file():
        arr = np.load(path, mmap_mode="r")
        if arr.shape == (n, height_px, width_px, 3) and arr.dtype == np.uint8:
            return arr
        log.warning("cache %s has shape %s, expected %s; rebuilding", path, arr.shape, (n, height_px, width_px, 3))
    tmp = path.with_suffix(".tmp.npy")
    arr = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=(n, height_px, width_px, 3))
    frames = [fr for ep in ds.episodes for fr in ep.frames]
    it = frames
    if progress:
        from tqdm import tqdm
        it = tqdm(frames, desc="decode frames", unit="frame")
    for i, fr in enumerate(it):
        arr[i] = decode_frame(fr, height_px, width_px)
    arr.flush()
    del arr
    os.replace(tmp, path)
    done.write_text(json.dumps({"dataset": ds.dataset_id, "sha256": ds.sha256, "frames": n}))
    return np.load(path, mmap_mode="r")


# --- Several dataset roots (DAgger aggregation) -------------------------------------------------


@dataclass(frozen=True)
class DataRoot:
    """One dataset root and its repetition weight (its training samples are repeated ``weight`` times)."""

    path: Path
    weight: int = 1


def _parse_one(text: str) -> DataRoot:
    text = text.strip()
    if "@" in text and not Path(text).exists():
        path, _, w = text.rpartition("@")
        try:
            weight = int(w)
        except ValueError:
            raise DatasetError(f"dataset spec {text!r}: weight after '@' must be an integer >= 1") from None
        if weight < 1:
            raise DatasetError(f"dataset spec {text!r}: weight must be >= 1, got {weight}")
        if not path:
            raise DatasetError(f"dataset spec {text!r}: no path before '@'")
        return DataRoot(Path(path), weight)
    return DataRoot(Path(text), 1)


def parse_data_specs(data) -> list[DataRoot]:
    """Dataset roots from ``PATH``, ``PATH@K``, comma-separated lists of them, or a list of any of
    these (strings, ``Path`` objects, ``DataRoot``). A ``Path`` object is taken literally (weight 1);
    a string that names an existing folder is taken literally too, even with ``@`` or ``,`` in it.
    The same folder twice is refused (give it a weight instead)."""
    items = data if isinstance(data, (list, tuple)) else [data]
    roots: list[DataRoot] = []
    for it in items:
        if isinstance(it, DataRoot):
            roots.append(it)
        elif isinstance(it, Path):
            roots.append(DataRoot(it, 1))
        elif isinstance(it, str):
            parts = [it] if Path(it).exists() else [s for s in it.split(",") if s.strip()]
            roots.extend(_parse_one(s) for s in parts)
        else:
            raise DatasetError(f"dataset spec {it!r}: expected a path string")
    if not roots:
        raise DatasetError("no dataset root given")
    seen: dict[Path, Path] = {}
    for r in roots:
        key = r.path.resolve()
        if key in seen:
            raise DatasetError(f"dataset root {r.path} given twice (use {r.path}@K to weight it)")
        seen[key] = r.path
    return roots


def combined_identity(parts: list[tuple[str, str, int]]) -> tuple[str, str]:
    """(dataset id, sha256) of an aggregate of (id, sha256, weight) roots, independent of their order.

    One root of weight 1 keeps its own identity. Otherwise the sha256 is that of the sorted
    ``id:sha256:weight`` lines joined by newlines, and the id joins the sorted ids with ``+``
    (``@K`` appended where the weight is not 1)."""
    if len(parts) == 1 and parts[0][2] == 1:
        return parts[0][0], parts[0][1]
    lines = sorted(f"{i}:{s}:{w}" for i, s, w in parts)
    sha = hashlib.sha256("\n".join(lines).encode()).hexdigest()
    ids = "+".join(i if w == 1 else f"{i}@{w}" for i, _, w in sorted(parts))
    return ids, sha


class ConcatFrames:
    """Read-only concatenation of several frame caches (memmaps) along the frame axis.

    Supports what the training code does with a frame array: ``shape``, ``dtype``, ``len`` and
    indexing by an int, a slice, an integer array or a boolean mask."""

    def __init__(self, parts: list[np.ndarray]) -> None:
        if not parts:
            raise ValueError("ConcatFrames needs at least one part")
        tail = parts[0].shape[1:]
        if any(p.shape[1:] != tail or p.dtype != parts[0].dtype for p in parts):
            raise ValueError("frame caches differ in frame shape or dtype")
        self.parts = parts
        self.offsets = np.cumsum([0] + [len(p) for p in parts])
        self.shape = (int(self.offsets[-1]),) + tuple(tail)
        self.dtype = parts[0].dtype
        self.ndim = len(self.shape)

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, idx):
        n = self.shape[0]
        if isinstance(idx, (int, np.integer)):
            i = int(idx) + (n if int(idx) < 0 else 0)
            if not 0 <= i < n:
                raise IndexError(f"frame index {idx} out of range for {n} frames")
            k = int(np.searchsorted(self.offsets, i, side="right")) - 1
            return self.parts[k][i - self.offsets[k]]
        if isinstance(idx, slice):
            idx = np.arange(n)[idx]
        idx = np.asarray(idx)
        if idx.dtype == bool:
            if idx.shape != (n,):
                raise IndexError(f"boolean mask of shape {idx.shape} for {n} frames")
            idx = np.flatnonzero(idx)
        if idx.dtype.kind not in "iu":
            raise IndexError(f"unsupported frame index of dtype {idx.dtype}")
        flat = idx.reshape(-1).astype(np.int64)
        flat = np.where(flat < 0, flat + n, flat)
        if flat.size and (flat.min() < 0 or flat.max() >= n):
            raise IndexError(f"frame index out of range for {n} frames")
        out = np.empty((flat.size,) + self.shape[1:], dtype=self.dtype)
        which = np.searchsorted(self.offsets, flat, side="right") - 1
        for k in np.unique(which):
            m = which == k
            out[m] = self.parts[k][flat[m] - self.offsets[k]]
        return out.reshape(idx.shape + self.shape[1:])

    def __array__(self, dtype=None, copy=None):
        arr = np.concatenate([np.asarray(p) for p in self.parts])
        return arr if dtype is None else arr.astype(dtype)
