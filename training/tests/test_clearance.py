"""Training-only clearance targets (issue 14): clearance.csv beside log.csv (from `gril-sim
clearance`), read row for row, mirrored by the flip, an auxiliary head that is not exported,
and the near-obstacle weighting of the action loss."""

import json

import numpy as np
import onnx
import torch

from demo_fixture import make_dataset
from gril_train.augment import Samples, flipped
from gril_train.cli import main
from gril_train.config import load_config
from gril_train.data import CLEARANCE_COLUMNS, CLEARANCE_HEADER, ValidationReport, clearance_columns, read_episode
from gril_train.export import check_contract
from gril_train.models import build_model
from gril_train.train import MethodLoss, build_run_model

TINY = ["data.height_px=32", "data.width_px=32", "data.val_fraction=0.34",
        "model.width_mult=0.35", "model.extra_conv_channels=[8, 8]", "model.head_hidden=8",
        "train.epochs=1", "train.batch_size=4", "train.max_steps_per_epoch=2", "train.progress=false",
        "train.max_val_samples=8", "quant.calibration_frames=4", "quant.compare_frames=4"]


def _write_clearance(ep_dir, rows):
    lines = [",".join(CLEARANCE_HEADER)] + [",".join(f"{v:.3f}" for v in r) for r in rows]
    (ep_dir / "clearance.csv").write_text("\n".join(lines) + "\n")


def _episode_dir(root):
    return sorted(p.parent for p in root.rglob("log.csv") if "failed" not in p.parts)[0]


def test_clearances_follow_the_log_rows_and_a_mismatched_file_is_not_used(tmp_path):
    root = make_dataset(tmp_path / "ds", n_episodes=1, n_frames=5, size=16, with_failed=False)
    ep_dir = _episode_dir(root)
    rows = [np.full(CLEARANCE_COLUMNS, 20.0) for _ in range(5)]
    rows[2] = np.arange(CLEARANCE_COLUMNS, dtype=float)
    _write_clearance(ep_dir, rows)
    # A missing frame drops log row 1: the clearances stay aligned with the rows kept.
    (ep_dir / "rgb" / "rgb_1.png").unlink()
    ep = read_episode(root, ep_dir, ValidationReport())
    assert ep.clearance.shape == (4, CLEARANCE_COLUMNS)
    np.testing.assert_array_equal(ep.clearance[1], np.arange(CLEARANCE_COLUMNS))
    # Without the file: NaN (no target). With a short file: not used, and said so.
    (ep_dir / "clearance.csv").unlink()
    assert np.isnan(read_episode(root, ep_dir, ValidationReport()).clearance).all()
    _write_clearance(ep_dir, rows[:3])
    rep = ValidationReport()
    assert np.isnan(read_episode(root, ep_dir, rep).clearance).all()
    assert any("clearance.csv" in p and "not used" in p for p in rep.problems), rep.problems


def test_the_flip_mirrors_the_clearance_profile():
    c = np.arange(2 * CLEARANCE_COLUMNS, dtype=np.float32).reshape(2, -1)
    s = Samples(frame=np.arange(2), flip=np.zeros(2, bool), action=np.zeros((2, 4), np.float32),
                gaze=np.zeros((2, 2), np.float32), gaze_valid=np.ones(2, bool), episode=np.zeros(2, np.int64),
                clearance=c)
    np.testing.assert_array_equal(flipped(s).clearance, c[:, ::-1])
    np.testing.assert_array_equal(Samples.concat([s, s.subset(np.array([1]))]).clearance[2], c[1])
    # The probe straight ahead stays where it is; +-45 degrees are 19 probes.
    assert len(clearance_columns(45.0)) == 19 and CLEARANCE_HEADER[18] == "clear_m_0"


def test_near_obstacle_samples_weigh_more_and_the_aux_loss_masks_missing_targets():
    cfg = load_config(None, overrides=["loss.near_weight=3", "loss.near_m=2.0", "loss.clearance_lambda=0.5"])
    crit = MethodLoss("bc", cfg)
    pred = torch.zeros(2, 4)
    target = torch.tensor([[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.5, 0.0]])
    far, near = np.full(CLEARANCE_COLUMNS, 20.0), np.full(CLEARANCE_COLUMNS, 20.0)
    near[18] = 1.0  # a trunk 1 m straight ahead
    b = {"action": target, "clearance": torch.tensor(np.stack([far, near]), dtype=torch.float32)}
    per = (target ** 2 * torch.tensor(cfg.loss.action_weights)).sum(dim=1)
    torch.testing.assert_close(crit.action_loss(pred, b), (per[0] + 3 * per[1]) / 4)
    b["clearance"][1] = float("nan")  # no clearance: weight 1
    torch.testing.assert_close(crit.action_loss(pred, b), per.mean())
    out = {"clearance": torch.full((2, 19), 0.5)}
    loss = crit.clearance_loss(out, b)  # row 1 has no target: only row 0 (all 20 m -> 1.0) counts
    torch.testing.assert_close(loss, torch.tensor(0.25))


def test_the_aux_head_trains_inits_fresh_and_is_not_exported(tmp_path, monkeypatch):
    import gril_train.pipeline as pl
    monkeypatch.setattr(pl, "SHIPPED_MODELS_DIR", tmp_path / "shipped_models")
    data = make_dataset(tmp_path / "demos", n_episodes=4, n_frames=6, size=32, seed=0, with_failed=False)
    rng = np.random.default_rng(0)
    for log in data.rglob("log.csv"):
        n = len(log.read_text().strip().splitlines()) - 1
        _write_clearance(log.parent, rng.uniform(0, 20, (n, CLEARANCE_COLUMNS)))
    out = tmp_path / "m"
    sets = [x for kv in TINY + [f"data.cache_dir={tmp_path / 'cache'}", "loss.clearance_lambda=0.5",
                                "loss.near_weight=2"] for x in ("--set", kv)]
    assert main(["build", "--method", "gril", "--data", str(data), "--out", str(out), "--runs",
                 str(tmp_path / "runs"), "--run-name", "clr", *sets]) == 0
    rec = json.loads((out / "gril.json").read_text())
    assert np.isfinite(rec["val"]["clearance_mse"])
    # The onboard contract is unchanged: action and gaze only.
    meta = check_contract(out / "gril_int8.onnx", "gril", "int8")
    assert meta
    outs = [o.name for o in onnx.load(str(out / "gril_fp32.onnx")).graph.output]
    assert outs == ["action", "gaze"], outs
    # A checkpoint without the head (any earlier model) fine-tunes into one with it.
    plain = load_config(None, overrides=TINY)
    aux = load_config(None, overrides=TINY + ["loss.clearance_lambda=0.5"])
    old = build_model("gril", plain)
    m = build_run_model("gril", aux, {"state_dict": old.state_dict()})
    assert m.clearance_head is not None
    torch.testing.assert_close(m.state_dict()["action_head.0.weight"], old.state_dict()["action_head.0.weight"])
