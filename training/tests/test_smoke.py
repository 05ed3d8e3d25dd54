"""End to end: train each method a few steps on a tiny generated dataset, export, quantize, load."""

import json

import numpy as np
import onnx
import pytest

from gril_train.config import load_config
from gril_train.export import check_contract, ort_session
from gril_train.pipeline import regenerate

METHODS = ("gril", "bc", "agil", "cgl")


@pytest.fixture(scope="module")
def regenerated(demo_root, tmp_path_factory):
    out = tmp_path_factory.mktemp("regen")
    cfg = load_config(None, [
        "data.height_px=64", "data.width_px=64", f"data.cache_dir={out / 'cache'}", "data.val_fraction=0.34",
        "model.width_mult=0.35", "model.extra_conv_channels=[16, 8]", "model.head_hidden=16",
        "train.epochs=2", "train.batch_size=8", "train.max_steps_per_epoch=2", "train.progress=false",
        "quant.calibration_frames=8", "quant.compare_frames=8",
    ])
    recs = regenerate(demo_root, cfg, out / "models", out / "runs", METHODS)
    return out, recs


def test_every_model_has_the_contract(regenerated):
    out, recs = regenerated
    models = out / "models"
    names = sorted(p.name for p in models.glob("*.onnx"))
    assert names == ["agil_int8.onnx", "bc_int8.onnx", "cgl_int8.onnx", "gril_fp32.onnx", "gril_int8.onnx"]
    for m in METHODS:
        meta = check_contract(models / f"{m}_int8.onnx", m, "int8")
        assert meta["gril.input"] == "rgb8_nhwc_64x64"
        assert meta["gril.action_order"] == "roll,pitch,yaw_rate,throttle"
        assert meta["gril.dataset"].startswith("testdemo sha256:")
        assert json.loads(meta["gril.train_config"])["model"]["width_mult"] == 0.35
        sess = ort_session(models / f"{m}_int8.onnx")
        img = np.random.default_rng(0).integers(0, 256, (1, 64, 64, 3), dtype=np.uint8)
        outs = sess.run(None, {"image": img})
        assert outs[0].shape == (1, 4) and outs[0].dtype == np.float32
        assert np.all(np.abs(outs[0]) <= 1.0)
        if m in ("gril", "agil"):
            assert outs[1].shape == (1, 2) and np.all((outs[1] >= 0) & (outs[1] <= 1))
        ops = {n.op_type for n in onnx.load(str(models / f"{m}_int8.onnx")).graph.node}
        assert "QuantizeLinear" in ops and "DequantizeLinear" in ops
    assert check_contract(models / "gril_fp32.onnx", "gril", "none")["gril.quantization"] == "none"


def test_float_export_matches_pytorch(regenerated):
    _, recs = regenerated
    for r in recs:
        for k, v in r["export_max_abs_diff"].items():
            assert v < 1e-4, (r["method"], k, v)
        q = r["int8_vs_float"]
        assert np.isfinite(q["action_max_abs_diff"])


def test_models_md_and_runs(regenerated):
    out, recs = regenerated
    md = (out / "models" / "MODELS.md").read_text()
    for r in recs:
        for name, sha in r["files"].items():
            assert f"`{name}`" in md and sha in md
        run = out / "runs" / r["run_dir"].split("/")[-1]
        assert (run / "metrics.csv").is_file() and (run / "loss_curves.png").is_file()
        rec = json.loads((run / "config.json").read_text())
        # split by episode: no episode on both sides; failed episodes were skipped
        assert not set(rec["split"]["train_episodes"]) & set(rec["split"]["val_episodes"])
        assert all("failed" not in e and "fly99" not in e for e in rec["split"]["train_episodes"]
                   + rec["split"]["val_episodes"])
    agil = next(r for r in recs if r["method"] == "agil")
    assert agil["gaze_stage"]["steps"] > 0


def test_graph_does_the_normalization(regenerated):
    """The ONNX file takes raw uint8 NHWC bytes; PyTorch on image/255 (NCHW) must give the same."""
    import torch

    from gril_train.export import ort_outputs
    from gril_train.train import load_run_model
    _, recs = regenerated
    rec = next(r for r in recs if r["method"] == "gril")
    _, model, _, _ = load_run_model(rec["run_dir"])
    img = np.random.default_rng(1).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    with torch.no_grad():
        ref = model(torch.from_numpy(img).permute(0, 3, 1, 2).float() / 255.0)
    got = ort_outputs(f"{rec['run_dir']}/gril_fp32.onnx", img)
    assert np.max(np.abs(got["action"] - ref["action"].numpy())) < 1e-4
    assert np.max(np.abs(got["gaze"] - ref["gaze"].numpy())) < 1e-4


def test_regenerating_one_method_keeps_the_others_records(tmp_path):
    from gril_train.pipeline import _kept_records, _merge_records
    path = tmp_path / "models.json"
    old = [{"method": m, "dataset": {"id": "d1"}} for m in METHODS]
    path.write_text(json.dumps(old))
    kept = _kept_records(path, ("bc",))
    assert [r["method"] for r in kept] == [m for m in METHODS if m != "bc"]
    merged = _merge_records(kept, [{"method": "bc", "dataset": {"id": "d2"}}])
    assert [r["method"] for r in merged] == list(METHODS)
    assert merged[list(METHODS).index("bc")]["dataset"]["id"] == "d2"
    path.write_text("not json")
    assert _kept_records(path, ("bc",)) == []
    assert _kept_records(tmp_path / "missing.json", ("bc",)) == []
