import pytest
import torch
import torchvision

from gril_train.config import Config
from gril_train.models import ModelError, build_model, mobilenet_v2_features


def test_imagenet_weights_only_from_a_local_file(tmp_path):
    src = torchvision.models.mobilenet_v2(weights=None, width_mult=0.35)
    torch.save(src.state_dict(), tmp_path / "mnv2.pth")
    feats = mobilenet_v2_features(0.35, str(tmp_path / "mnv2.pth"))
    for (k, a), b in zip(feats.state_dict().items(), src.features.state_dict().values()):
        assert torch.equal(a, b), k
    with pytest.raises(ModelError, match="does not match"):
        mobilenet_v2_features(0.5, str(tmp_path / "mnv2.pth"))
    with pytest.raises(ModelError, match="not found"):
        mobilenet_v2_features(0.5, str(tmp_path / "missing.pth"))


def test_output_shapes_and_ranges():
    cfg = Config()
    cfg.data.height_px = cfg.data.width_px = 64
    cfg.model.width_mult = 0.35
    x = torch.rand(2, 3, 64, 64)
    for m in ("gril", "bc", "agil", "cgl"):
        net = build_model(m, cfg).eval()
        with torch.no_grad():
            out = net(x)
        assert out["action"].shape == (2, 4) and out["action"].abs().max() <= 1
        assert ("gaze" in out) == (m in ("gril", "agil"))
        if "gaze" in out:
            assert out["gaze"].shape == (2, 2) and ((out["gaze"] >= 0) & (out["gaze"] <= 1)).all()
