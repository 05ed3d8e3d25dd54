"""`gril_train import-onnx`: a float ONNX model (BatchNorms folded by the exporter) back into a
best.pt whose eval outputs are the ONNX model's and which `--init` accepts."""

import numpy as np
import pytest
import torch

from gril_train.cli import main
from gril_train.config import load_config
from gril_train.export import export_onnx, ort_outputs, torch_outputs
from gril_train.models import build_model
from gril_train.onnx_import import ImportError_, calibration_images, import_onnx
from gril_train.train import build_run_model, load_init_checkpoint

TINY = ["data.height_px=32", "data.width_px=32", "model.width_mult=0.35", "model.extra_conv_channels=[8, 8]",
        "model.head_hidden=8", "model.context=turn_memory+body_velocity"]


def _trained_like(cfg):
    """A model whose BatchNorms are not the identity (random affine, moved running statistics)."""
    torch.manual_seed(3)
    model = build_model("gril", cfg)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.3, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.3, 0.3)
    return model.eval()


def test_import_reproduces_the_onnx_model_and_feeds_init(tmp_path, demo_root):
    cfg = load_config(None, TINY)
    model = _trained_like(cfg)
    onnx_path = export_onnx(model, "gril", cfg, "testdemo", "0" * 64, tmp_path / "gril_fp32.onnx")
    pt = import_onnx(onnx_path, [demo_root], tmp_path / "imported", calib_frames=40)
    ck = load_init_checkpoint(pt, "gril", cfg)[0]
    assert ck["imported_from"]["calibration_frames"] == 40
    again = build_run_model("gril", cfg, ck).eval()
    images = calibration_images([demo_root], 12, 32, 32, seed=5)
    want = ort_outputs(onnx_path, images)
    got = torch_outputs(again, "gril", images)
    for k in ("action", "gaze"):
        np.testing.assert_allclose(got[k], want[k], atol=2e-4)
    # Recalibrated: in train mode (batch statistics) on the calibration frames the network is close
    # to its eval function, not renormalized. Dropout off to compare the convolutions alone.
    x = torch.from_numpy(calibration_images([demo_root], 40, 32, 32, seed=0)).permute(0, 3, 1, 2).float() / 255
    with torch.no_grad():
        ev = again.eval().trunk(again.norm(x))
        tr = again.train().trunk(again.norm(x))
    rel = float((tr - ev).abs().mean() / ev.abs().mean())
    assert rel < 0.35, rel


def test_import_refuses_an_int8_or_foreign_file(tmp_path, demo_root, monkeypatch):
    bad = tmp_path / "x.onnx"
    bad.write_bytes(b"not onnx")
    with pytest.raises(ImportError_, match="cannot read ONNX"):
        import_onnx(bad, [demo_root], tmp_path / "o")
    monkeypatch.chdir(tmp_path)
    assert main(["import-onnx", str(bad), "--data", str(demo_root), "--out", str(tmp_path / "o")]) == 2


def test_calibration_draws_follow_the_roots_weights(tmp_path):
    """`import-onnx --data A --data B@K`: B's frames are drawn K times as often as A's (the mix a
    fine-tune on A + B@K normalizes its batches with); all weights 1 keeps the uniform draw."""
    from demo_fixture import make_dataset
    from gril_train.onnx_import import calibration_paths
    from gril_train.data import DatasetError
    a = make_dataset(tmp_path / "a", n_episodes=4, n_frames=25, size=32, seed=0, with_failed=False)
    b = make_dataset(tmp_path / "b", n_episodes=4, n_frames=25, size=32, seed=1, with_failed=False)

    def share_b(weights):
        got = calibration_paths([a, b], 20, seed=0, weights=weights)
        assert len(got) == len(set(got)) == 20
        return sum(str(p).startswith(str(b)) for p in got) / len(got)

    assert calibration_paths([a, b], 20, seed=0, weights=[1, 1]) == calibration_paths([a, b], 20, seed=0)
    assert 0.3 <= share_b([1, 1]) <= 0.7
    assert share_b([1, 20]) >= 0.7  # about 0.95 expected: 20 of 21 of the weight
    assert share_b([20, 1]) <= 0.3
    with pytest.raises(DatasetError, match="one integer >= 1 per root"):
        calibration_paths([a, b], 20, weights=[1])
    # The CLI passes the DIR@K weights through and records them.
    from gril_train.config import load_config
    cfg = load_config(None, TINY)
    onnx_path = export_onnx(_trained_like(cfg), "gril", cfg, "testdemo", "0" * 64, tmp_path / "gril_fp32.onnx")
    assert main(["import-onnx", str(onnx_path), "--data", str(a), "--data", f"{b}@3", "--out", str(tmp_path / "imp"),
                 "--calib-frames", "16"]) == 0
    ck = torch.load(tmp_path / "imp" / "best.pt", weights_only=False)
    assert ck["imported_from"]["calibration_data"] == [f"{a}@1", f"{b}@3"]
