"""Episode split and the appendix-B augmentation (flipped copy, then zero-yaw undersampling).

Samples are index records into the frame cache (frame index + a flip flag), so the flipped copy
costs no extra storage: the image is mirrored when a batch is gathered.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .data import CLEARANCE_COLUMNS, Dataset

# Action components: 0 roll, 1 pitch, 2 yaw_rate, 3 throttle.
FLIP_ACTION_SIGN = np.array([-1.0, 1.0, -1.0, 1.0], dtype=np.float32)
# Context columns: turn memory, forward velocity, right velocity (a mirror turns left into right).
CONTEXT_COLUMNS = 3
FLIP_CONTEXT_SIGN = np.array([-1.0, 1.0, -1.0], dtype=np.float32)


@dataclass
class Samples:
    """A set of training samples: frame index, flip flag, targets, gaze mask, episode index."""

    frame: np.ndarray  # [n] int64 index into the frame cache
    flip: np.ndarray  # [n] bool, image to be mirrored left-right
    action: np.ndarray  # [n, 4] float32
    gaze: np.ndarray  # [n, 2] float32 (NaN where invalid)
    gaze_valid: np.ndarray  # [n] bool
    episode: np.ndarray  # [n] int64 episode index in the dataset
    # [n, CONTEXT_COLUMNS] float32: turn memory (-1, 0, +1), forward and right body velocity
    # (scaled); zeros when absent. A model uses the first `context_dim` columns.
    context: np.ndarray | None = None
    # [n, CLEARANCE_COLUMNS] float32: the expert's look-ahead clearance per probe (m, -90..+90
    # degrees), NaN where the episode has no clearance.csv. A training-only target.
    clearance: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.context is None:
            self.context = np.zeros((len(self.frame), CONTEXT_COLUMNS), dtype=np.float32)
        if self.clearance is None:
            self.clearance = np.full((len(self.frame), CLEARANCE_COLUMNS), np.nan, dtype=np.float32)

    def __len__(self) -> int:
        return int(self.frame.shape[0])

    def subset(self, idx: np.ndarray) -> "Samples":
        return Samples(self.frame[idx], self.flip[idx], self.action[idx], self.gaze[idx],
                       self.gaze_valid[idx], self.episode[idx], self.context[idx], self.clearance[idx])

    @staticmethod
    def concat(parts: list["Samples"]) -> "Samples":
        return Samples(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                         ("frame", "flip", "action", "gaze", "gaze_valid", "episode", "context", "clearance")))


def turn_memory(yaw: np.ndarray, threshold: float) -> np.ndarray:
    """The `turn_memory` context of every frame of one episode: at frame i, the sign of the last
    yaw command before i (frames 0..i-1) whose magnitude exceeded ``threshold``; 0 before any.

    This is what the pilot feeds the model (src/policy/context.rs computes the same from its own
    outputs), so the training frames carry the memory the flight will give them."""
    yaw = np.asarray(yaw, dtype=np.float32)
    out = np.zeros(len(yaw), dtype=np.float32)
    mem = 0.0
    for i in range(len(yaw)):
        out[i] = mem
        if abs(yaw[i]) > threshold:
            mem = 1.0 if yaw[i] > 0 else -1.0
    return out


def episode_samples(ds: Dataset, episode_ids: list[int], context_threshold: float = 0.25) -> Samples:
    """Unaugmented samples of the given episodes (frame indices follow the cache order), with the
    turn-memory context of each frame (from the episode's executed yaw, :attr:`Episode.ctx_yaw`)."""
    offsets = np.cumsum([0] + [len(e.frames) for e in ds.episodes])
    parts = []
    for i in episode_ids:
        ep = ds.episodes[i]
        n = len(ep.frames)
        parts.append(Samples(frame=np.arange(offsets[i], offsets[i] + n, dtype=np.int64),
                             flip=np.zeros(n, dtype=bool), action=ep.actions.copy(), gaze=ep.gaze.copy(),
                             gaze_valid=ep.gaze_valid.copy(), episode=np.full(n, i, dtype=np.int64),
                             context=np.column_stack([turn_memory(ep.ctx_yaw, context_threshold),
                                                      ep.body_vel]).astype(np.float32),
                             clearance=ep.clearance.copy()))
    if not parts:
        return Samples(np.zeros(0, np.int64), np.zeros(0, bool), np.zeros((0, 4), np.float32),
                       np.zeros((0, 2), np.float32), np.zeros(0, bool), np.zeros(0, np.int64),
                       np.zeros((0, CONTEXT_COLUMNS), np.float32), np.zeros((0, CLEARANCE_COLUMNS), np.float32))
    return Samples.concat(parts)


def split_episodes(n_episodes: int, val_fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Split episode indices (not frames) into train and validation, seeded.

    At least one validation episode when there are two or more episodes and val_fraction > 0.
    """
    order = np.random.default_rng(seed).permutation(n_episodes)
    n_val = int(round(val_fraction * n_episodes))
    if val_fraction > 0 and n_episodes >= 2:
        n_val = min(max(n_val, 1), n_episodes - 1)
    else:
        n_val = 0
    val = sorted(int(i) for i in order[:n_val])
    train = sorted(int(i) for i in order[n_val:])
    return train, val


def flipped(s: Samples) -> Samples:
    """Horizontally mirrored copy: gaze_x -> 1 - gaze_x, roll and yaw negated, pitch/throttle kept,
    the turn memory and the rightward velocity negated (a mirrored left turn is a right turn), the
    clearance profile reversed (the probe at +a degrees becomes the one at -a)."""
    gaze = s.gaze.copy()
    gaze[:, 0] = np.where(s.gaze_valid, 1.0 - gaze[:, 0], np.nan)
    return Samples(frame=s.frame.copy(), flip=~s.flip, action=s.action * FLIP_ACTION_SIGN, gaze=gaze,
                   gaze_valid=s.gaze_valid.copy(), episode=s.episode.copy(),
                   context=s.context * FLIP_CONTEXT_SIGN, clearance=s.clearance[:, ::-1].copy())


def undersample_zero_yaw(s: Samples, reject_fraction: float, eps: float, seed: int) -> Samples:
    """Reject ``reject_fraction`` of the zero-yaw samples (|yaw| <= eps), chosen at random, seeded.

    Exactly round(reject_fraction * n_zero) samples are dropped; nonzero-yaw samples are all kept.
    """
    zero = np.flatnonzero(np.abs(s.action[:, 2]) <= eps)
    n_reject = int(round(reject_fraction * len(zero)))
    rejected = np.random.default_rng(seed).choice(zero, size=n_reject, replace=False) if n_reject else []
    keep = np.ones(len(s), dtype=bool)
    keep[np.asarray(rejected, dtype=np.int64)] = False
    return s.subset(np.flatnonzero(keep))


def augment_train(s: Samples, flip: bool, reject_fraction: float, eps: float, seed: int) -> Samples:
    """Appendix B in order: flipped copy of every trajectory, then zero-yaw undersampling."""
    both = Samples.concat([s, flipped(s)]) if flip else s
    return undersample_zero_yaw(both, reject_fraction, eps, seed)


def gather_images(frames: np.ndarray, s: Samples, idx: np.ndarray) -> np.ndarray:
    """uint8 [b, H, W, 3] images for samples ``idx``, mirrored where the sample is flipped."""
    order = np.argsort(s.frame[idx], kind="stable")  # sorted reads are kinder to a memmap
    fr = s.frame[idx][order]
    imgs = np.empty((len(idx),) + frames.shape[1:], dtype=np.uint8)
    imgs[order] = frames[fr]
    fl = s.flip[idx]
    if fl.any():
        imgs[fl] = imgs[fl][:, :, ::-1, :]
    return imgs
