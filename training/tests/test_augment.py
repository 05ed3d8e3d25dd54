"""Appendix B augmentation and the episode split."""

import numpy as np

from gril_train.augment import (Samples, augment_train, episode_samples, flipped, gather_images, split_episodes,
                                undersample_zero_yaw)


def _samples(n, yaw, valid=None):
    rng = np.random.default_rng(3)
    act = rng.uniform(-1, 1, (n, 4)).astype(np.float32)
    act[:, 2] = yaw
    gaze = rng.uniform(0, 1, (n, 2)).astype(np.float32)
    valid = np.ones(n, bool) if valid is None else valid
    gaze[~valid] = np.nan
    return Samples(np.arange(n), np.zeros(n, bool), act, gaze, valid, np.zeros(n, np.int64))


def test_flip_negates_roll_and_yaw_keeps_pitch_throttle_mirrors_gaze():
    s = _samples(10, np.linspace(-1, 1, 10), valid=np.array([True] * 8 + [False] * 2))
    f = flipped(s)
    np.testing.assert_array_equal(f.action[:, 0], -s.action[:, 0])
    np.testing.assert_array_equal(f.action[:, 1], s.action[:, 1])
    np.testing.assert_array_equal(f.action[:, 2], -s.action[:, 2])
    np.testing.assert_array_equal(f.action[:, 3], s.action[:, 3])
    np.testing.assert_allclose(f.gaze[:8, 0], 1.0 - s.gaze[:8, 0], atol=1e-7)
    np.testing.assert_array_equal(f.gaze[:8, 1], s.gaze[:8, 1])
    assert np.all(np.isnan(f.gaze[8:])) and not f.gaze_valid[8:].any()
    assert f.flip.all() and not s.flip.any()
    np.testing.assert_array_equal(f.frame, s.frame)


def test_flipped_image_is_mirrored_and_gaze_still_on_blob():
    frames = np.zeros((1, 8, 10, 3), np.uint8)
    frames[0, 2, 1] = (255, 0, 0)  # pixel at column 1 -> gaze_x = (1 + 0.5) / 10
    s = Samples(np.array([0]), np.array([False]), np.zeros((1, 4), np.float32),
                np.array([[0.15, 2.5 / 8]], np.float32), np.array([True]), np.array([0]))
    f = flipped(s)
    img = gather_images(frames, f, np.array([0]))[0]
    assert tuple(img[2, 8]) == (255, 0, 0) and img[2, 1].sum() == 0
    col = int(f.gaze[0, 0] * 10)
    assert col == 8
    both = Samples.concat([s, f])
    imgs = gather_images(frames, both, np.array([1, 0]))
    assert tuple(imgs[0, 2, 8]) == (255, 0, 0) and tuple(imgs[1, 2, 1]) == (255, 0, 0)


def test_undersampling_rejects_exactly_90_percent_of_zero_yaw_only():
    yaw = np.zeros(1000, np.float32)
    yaw[:200] = np.linspace(0.1, 1.0, 200)
    s = _samples(1000, yaw)
    u = undersample_zero_yaw(s, 0.9, 1e-3, seed=5)
    zero_kept = int((np.abs(u.action[:, 2]) <= 1e-3).sum())
    assert zero_kept == 80  # 800 zero-yaw samples, 720 rejected
    assert int((np.abs(u.action[:, 2]) > 1e-3).sum()) == 200
    u2 = undersample_zero_yaw(s, 0.9, 1e-3, seed=5)
    np.testing.assert_array_equal(u.frame, u2.frame)  # seeded
    u3 = undersample_zero_yaw(s, 0.9, 1e-3, seed=6)
    assert not np.array_equal(u.frame, u3.frame)


def test_augment_flips_first_then_undersamples():
    yaw = np.array([0.0] * 50 + [0.5] * 10, np.float32)
    s = _samples(60, yaw)
    a = augment_train(s, flip=True, reject_fraction=0.9, eps=1e-3, seed=0)
    # 120 after flipping: 100 zero-yaw -> 10 kept; 20 nonzero (10 at +0.5, 10 at -0.5)
    assert len(a) == 30
    assert int((a.action[:, 2] > 0).sum()) == 10 and int((a.action[:, 2] < 0).sum()) == 10
    assert int(a.flip.sum()) == 10 + int((a.flip & (a.action[:, 2] == 0)).sum())


def test_split_is_by_episode_and_seeded(demo_root):
    from gril_train.data import load_dataset
    ds = load_dataset(demo_root)
    tr, va = split_episodes(len(ds.episodes), 0.34, seed=0)
    assert set(tr).isdisjoint(va) and sorted(tr + va) == list(range(len(ds.episodes))) and len(va) == 2
    assert (tr, va) == split_episodes(len(ds.episodes), 0.34, seed=0)
    s_tr, s_va = episode_samples(ds, tr), episode_samples(ds, va)
    assert set(s_tr.frame).isdisjoint(s_va.frame)
    assert set(np.unique(s_va.episode)) == set(va)
