"""The turn-memory context input (model contract `gril.context`): data, augmentation, model,
export, quantization and the contract check."""

import json

import numpy as np
import onnx
import pytest
import torch

from demo_fixture import make_dataset
from gril_train.augment import Samples, flipped, turn_memory
from gril_train.cli import main
from gril_train.config import ConfigError, load_config
from gril_train.data import ValidationReport, read_episode
from gril_train.export import check_contract, ort_outputs, set_metadata
from gril_train.models import build_model
from gril_train.train import _widen_for_context, build_run_model

TINY = ["data.height_px=32", "data.width_px=32", "data.val_fraction=0.34",
        "model.width_mult=0.35", "model.extra_conv_channels=[8, 8]", "model.head_hidden=8",
        "train.epochs=1", "train.batch_size=4", "train.max_steps_per_epoch=2", "train.progress=false",
        "train.max_val_samples=8", "quant.calibration_frames=4", "quant.compare_frames=4"]


def test_turn_memory_is_the_sign_of_the_last_strong_yaw_before_the_frame():
    yaw = np.array([0.0, 0.1, -0.3, 0.0, 0.2, 0.26, -0.25, -0.1, -0.9, 0.0], dtype=np.float32)
    np.testing.assert_array_equal(turn_memory(yaw, 0.25), [0, 0, 0, -1, -1, -1, 1, 1, 1, -1])
    assert turn_memory(np.zeros(0, np.float32), 0.25).shape == (0,)


def test_flip_negates_the_context():
    s = Samples(frame=np.arange(3), flip=np.zeros(3, bool), action=np.zeros((3, 4), np.float32),
                gaze=np.zeros((3, 2), np.float32), gaze_valid=np.ones(3, bool), episode=np.zeros(3, np.int64),
                context=np.array([[-1, 0.5, 0.25], [0, 0, 0], [1, 1.0, -0.5]], np.float32))
    np.testing.assert_array_equal(flipped(s).context, [[1, 0.5, -0.25], [0, 0, 0], [-1, 1.0, 0.5]])
    np.testing.assert_array_equal(Samples.concat([s, s.subset(np.array([2]))]).context[:, 0], [-1, 0, 1, 1])


def test_on_policy_frames_take_the_pilots_yaw_not_the_label(tmp_path):
    ep = tmp_path / "stationary_l0" / "fly0"
    (ep / "rgb").mkdir(parents=True)
    from PIL import Image
    rows = ["rgb_addr,gaze_x,gaze_y,act_roll,act_pitch,act_yaw,act_throttle,t_s,yaw,vx,vy,executed,policy_yaw"]
    # frame 0: the pilot's logged yaw; 1: none logged, from the heading (45 deg/s over 1/15 s = 0.5);
    # 2: the expert flew it, so the expert's label was executed.
    heading = [0.0, 0.0, np.radians(3.0)]
    for i, (ex, py) in enumerate([("policy", "-0.7"), ("policy", "nan"), ("expert", "nan")]):
        Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(ep / "rgb" / f"rgb_{i}.png")
        rows.append(f"rgb/rgb_{i}.png,0.5,0.5,0,0.1,0.9,0,{i / 15:.6f},{heading[i]:.6f},4.0,-2.0,{ex},{py}")
    (ep / "log.csv").write_text("\n".join(rows) + "\n")
    (ep / "meta.json").write_text(json.dumps({"on_policy": True, "success": False}))
    e = read_episode(tmp_path, ep, ValidationReport())
    np.testing.assert_allclose(e.ctx_yaw, [-0.7, 0.5, 0.9], atol=1e-4)
    np.testing.assert_allclose(e.actions[:, 2], [0.9, 0.9, 0.9])  # labels stay the expert's
    # Body velocity: heading north, moving north 4 m/s and west 2 m/s: forward 1.0, right -0.5.
    np.testing.assert_allclose(e.body_vel[0], [1.0, -0.5], atol=1e-6)
    # A demonstration (not on-policy) uses its own action.
    (ep / "meta.json").write_text(json.dumps({"success": True}))
    np.testing.assert_allclose(read_episode(tmp_path, ep, ValidationReport()).ctx_yaw, [0.9, 0.9, 0.9])


def test_context_config_is_validated():
    with pytest.raises(ConfigError, match="model.context"):
        load_config(None, ["model.context=prev_action"])
    with pytest.raises(ConfigError, match="context_threshold"):
        load_config(None, ["model.context=turn_memory", "model.context_threshold=1.5"])


def test_context_feeds_the_action_head_only_and_a_plain_checkpoint_widens():
    cfg = load_config(None, TINY + ["model.context=turn_memory"])
    plain = load_config(None, TINY)
    torch.manual_seed(0)
    old = build_model("gril", plain).eval()
    ck = {"method": "gril", "state_dict": old.state_dict(), "config": plain.to_dict()}
    new = build_run_model("gril", cfg, ck).eval()
    x = torch.rand(3, 3, 32, 32)
    with torch.no_grad():
        ref = old(x)
        for c in (-1.0, 0.0, 1.0):  # zero context weights: the old model's outputs whatever the memory
            out = new(x, torch.full((3, 1), c))
            torch.testing.assert_close(out["action"], ref["action"])
            torch.testing.assert_close(out["gaze"], ref["gaze"])
        w = new.action_head[0].weight
        w[:, -1] = 1.0
        a, b = new(x, torch.full((3, 1), -1.0)), new(x, torch.full((3, 1), 1.0))
        assert not torch.allclose(a["action"], b["action"])
        torch.testing.assert_close(a["gaze"], b["gaze"])  # the gaze head never sees the context
    assert _widen_for_context(old.state_dict(), old.state_dict()).keys() == old.state_dict().keys()


def _build_tiny(tmp_path, monkeypatch, method: str, context: str):
    """`gril_train build` of a tiny model with ``model.context = context``; returns its folder."""
    import gril_train.pipeline as pl
    monkeypatch.setattr(pl, "SHIPPED_MODELS_DIR", tmp_path / "shipped_models")
    data = make_dataset(tmp_path / "demos", n_episodes=4, n_frames=6, size=32, seed=0, with_failed=False)
    out = tmp_path / "m"
    sets = [x for kv in TINY + [f"data.cache_dir={tmp_path / 'cache'}", f"model.context={context}"]
            for x in ("--set", kv)]
    assert main(["build", "--method", method, "--data", str(data), "--out", str(out), "--runs",
                 str(tmp_path / "runs"), "--run-name", "ctx", *sets]) == 0
    return out


def test_context_round_trips_through_export_quantization_and_the_contract(tmp_path, monkeypatch):
    out = _build_tiny(tmp_path, monkeypatch, "gril", "turn_memory")
    for name, q in (("gril_fp32.onnx", "none"), ("gril_int8.onnx", "int8")):
        meta = check_contract(out / name, "gril", q)
        assert meta["gril.context"] == "turn_memory" and float(meta["gril.context_threshold"]) == 0.25
        m = onnx.load(str(out / name))
        ins = {i.name: [d.dim_value for d in i.type.tensor_type.shape.dim] for i in m.graph.input}
        assert ins == {"image": [1, 32, 32, 3], "context": [1, 1]}
    imgs = np.random.default_rng(0).integers(0, 255, (3, 32, 32, 3), dtype=np.uint8)
    f = ort_outputs(out / "gril_fp32.onnx", imgs, np.array([[-1.0], [0.0], [1.0]], np.float32))
    q = ort_outputs(out / "gril_int8.onnx", imgs, np.array([[-1.0], [0.0], [1.0]], np.float32))
    assert np.abs(f["action"] - q["action"]).max() < 0.2
    rec = json.loads((out / "gril.json").read_text())
    assert "int8_action_mse" in rec["int8_vs_float"] or rec.get("int8_vs_float") is not None
    # The contract check refuses a context input the metadata do not declare, and the reverse.
    m = onnx.load(str(out / "gril_fp32.onnx"))
    del m.metadata_props[:]
    set_metadata(m, {k: v for k, v in meta.items() if k not in ("gril.context", "gril.context_threshold")})
    onnx.save(m, str(tmp_path / "undeclared.onnx"))
    with pytest.raises(ValueError, match="needs gril.context"):
        check_contract(tmp_path / "undeclared.onnx", "gril")


def test_velocity_context_round_trips(tmp_path, monkeypatch):
    out = _build_tiny(tmp_path, monkeypatch, "bc", "turn_memory+body_velocity")
    meta = check_contract(out / "bc_int8.onnx", "bc", "int8")
    assert meta["gril.context"] == "turn_memory+body_velocity"
    m = onnx.load(str(out / "bc_int8.onnx"))
    ins = {i.name: [d.dim_value for d in i.type.tensor_type.shape.dim] for i in m.graph.input}
    assert ins["context"] == [1, 3]
    # Shipping a baseline's round copies its int8 model only (as `regenerate` does); --fp32 both.
    from gril_train.pipeline import ship
    cfg = load_config(None, TINY)
    rec = ship(out / "bc.json", "bash make_it.sh", cfg, tmp_path / "shipped")
    assert list(rec["files"]) == ["bc_int8.onnx"]
    assert sorted(p.name for p in (tmp_path / "shipped").glob("*.onnx")) == ["bc_int8.onnx"]
    assert [list(r["files"]) for r in json.loads((tmp_path / "shipped" / "models.json").read_text())] == [["bc_int8.onnx"]]
    rec = ship(out / "bc.json", "bash make_it.sh", cfg, tmp_path / "shipped2", ship_fp32=True)
    assert sorted(rec["files"]) == ["bc_fp32.onnx", "bc_int8.onnx"]


def test_ship_copies_a_build_into_models_with_its_provenance(tmp_path, monkeypatch):
    from gril_train.pipeline import sha256_file, ship
    out = _build_tiny(tmp_path, monkeypatch, "gril", "turn_memory")
    models = tmp_path / "models"
    models.mkdir()
    other = {"method": "bc", "files": {"bc_int8.onnx": "0" * 64}, "dataset": {"id": "demo", "sha256": "1" * 64},
             "input": "rgb8_nhwc_32x32", "epochs": 1, "best_epoch": 1, "train_samples": 1, "val_samples": 1,
             "train_time_s": 1.0, "val": {}, "export_max_abs_diff": {}, "int8_vs_float": {},
             "int8_ops": {"QuantizeLinear": 1, "DequantizeLinear": 1}, "config": {}}
    (models / "models.json").write_text(json.dumps([other]))
    cfg = load_config(None, TINY)
    rec = ship(out / "gril.json", "bash make_it.sh --round 1", cfg, models)
    for name, sha in rec["files"].items():
        assert sha256_file(models / name) == sha
    recs = json.loads((models / "models.json").read_text())
    assert [r["method"] for r in recs] == ["gril", "bc"] and recs[0]["made_by"] == "bash make_it.sh --round 1"
    card = (models / "MODELS.md").read_text()
    assert "`bash make_it.sh --round 1`" in card and "`model.context=turn_memory`" in card
    assert "training/regenerate_models.sh DATASET --methods bc" in card
    # A file that does not match its record is refused, and nothing is copied.
    (out / "gril_int8.onnx").write_bytes(b"tampered")
    with pytest.raises(ValueError, match="sha256 differs"):
        ship(out / "gril.json", "x", cfg, tmp_path / "models2")
    assert not (tmp_path / "models2").exists()
    with pytest.raises(ValueError, match="made-by"):
        ship(out / "gril.json", " ", cfg, models)
