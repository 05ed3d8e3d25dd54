"""Reader validation and the frame cache."""

import json
import shutil

import numpy as np
import pytest

from demo_fixture import HEADER, make_dataset
from gril_train.data import DatasetError, frame_cache, load_dataset


def test_reads_layout_skips_failed_and_masks_invalid_gaze(demo_root):
    ds = load_dataset(demo_root)
    assert ds.dataset_id == "testdemo" and len(ds.sha256) == 64
    assert ds.report.episodes_found == 8 and ds.report.episodes_skipped_failed == 2
    assert len(ds.episodes) == 6 and all("failed" not in e.name and "fly99" not in e.name for e in ds.episodes)
    ep = ds.episodes[0]
    assert ep.actions.shape == (12, 4) and ep.gaze.shape == (12, 2)
    # every 5th row has gaze -1 -> invalid, NaN, still used for actions
    assert not ep.gaze_valid[0] and ep.gaze_valid[1] and np.isnan(ep.gaze[0]).all()
    assert ds.report.gaze_invalid == 6 * 3
    assert len(load_dataset(demo_root, include_failed=True).episodes) == 8


def test_missing_frames_and_bad_rows_are_dropped_and_counted(tmp_path):
    root = make_dataset(tmp_path / "ds", n_episodes=2, n_frames=40, size=16, with_failed=False)
    ep = sorted(root.rglob("log.csv"))[0]
    lines = ep.read_text().splitlines()
    (ep.parent / "rgb" / "rgb_3.png").unlink()
    lines[5] = lines[5].replace(",0.5,", ",abc,", 1)  # non-numeric pitch
    lines[6] = "rgb/rgb_5.png,0.5,0.5,0.1,0.2,7.0,0.1,0,0,0,0,0,1"  # yaw out of range
    ep.write_text("\n".join(lines) + "\n")
    ds = load_dataset(root)
    assert ds.report.rows_missing_frame == 1 and ds.report.rows_bad_value == 2
    assert ds.report.rows_used == 80 - 3
    with pytest.raises(DatasetError, match="rows invalid"):
        load_dataset(root, max_bad_row_fraction=0.01)


def test_clear_errors_for_bad_layouts(tmp_path):
    with pytest.raises(DatasetError, match="not found"):
        load_dataset(tmp_path / "nope")
    ep = tmp_path / "a" / "t_l0" / "fly0"
    ep.mkdir(parents=True)
    (ep / "log.csv").write_text("rgb_addr,gaze_x\nx.png,0.1\n")
    with pytest.raises(DatasetError, match="missing columns"):
        load_dataset(tmp_path / "a")
    (ep / "log.csv").write_text(HEADER + "\n")
    with pytest.raises(DatasetError, match="no usable episodes"):
        load_dataset(tmp_path / "a")


def test_frame_cache_is_uint8_at_training_size_and_reused(demo_root, tmp_path):
    ds = load_dataset(demo_root)
    arr = frame_cache(ds, 32, 24, tmp_path)
    assert arr.shape == (ds.n_frames, 32, 24, 3) and arr.dtype == np.uint8
    files = sorted(p.name for p in tmp_path.glob("*.npy"))
    assert len(files) == 1
    mtime = (tmp_path / files[0]).stat().st_mtime_ns
    again = frame_cache(ds, 32, 24, tmp_path)
    assert (tmp_path / files[0]).stat().st_mtime_ns == mtime
    np.testing.assert_array_equal(arr[5], again[5])
    # yellow blob survives the resize
    assert (arr[0, :, :, 0] > 150).any()
