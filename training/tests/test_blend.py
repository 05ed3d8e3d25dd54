"""Weight blending (gril_train blend, issue 14): the weighted average of members' weights, exported
and quantized like a trained model; members of another configuration are refused by name."""

import json

import numpy as np
import pytest
import torch

from demo_fixture import make_dataset
from gril_train.blend import average_states, parse_member
from gril_train.cli import main
from gril_train.export import check_contract, ort_outputs
from gril_train.train import TrainError

TINY = ["data.height_px=32", "data.width_px=32", "data.val_fraction=0.34",
        "model.width_mult=0.35", "model.extra_conv_channels=[8, 8]", "model.head_hidden=8",
        "train.epochs=1", "train.batch_size=4", "train.max_steps_per_epoch=3", "train.progress=false",
        "train.max_val_samples=8", "quant.calibration_frames=4", "quant.compare_frames=4"]


@pytest.fixture(scope="module")
def members(tmp_path_factory):
    import gril_train.pipeline as pl
    tmp = tmp_path_factory.mktemp("blend")
    old = pl.SHIPPED_MODELS_DIR
    pl.SHIPPED_MODELS_DIR = tmp / "shipped_models"
    data = make_dataset(tmp / "demos", n_episodes=4, n_frames=6, size=32, seed=0, with_failed=False)
    runs = {}
    try:
        for name, extra in (("a", ["train.seed=1"]), ("b", ["train.seed=2", "train.lr=0.01"]),
                            ("wide", ["model.head_hidden=12"])):
            sets = [x for kv in TINY + extra + [f"data.cache_dir={tmp / 'cache'}"] for x in ("--set", kv)]
            assert main(["build", "--method", "gril", "--data", str(data), "--out", str(tmp / f"m_{name}"),
                         "--runs", str(tmp / "runs"), "--run-name", name, *sets]) == 0
            runs[name] = tmp / "runs" / name / "best.pt"
        yield tmp, data, runs
    finally:
        pl.SHIPPED_MODELS_DIR = old


def _state(path):
    return torch.load(path, map_location="cpu", weights_only=True)["state_dict"]


def test_member_specs_and_the_average():
    assert parse_member("x/best.pt@3") == (parse_member("x/best.pt")[0], 3.0)
    with pytest.raises(TrainError, match="weight"):
        parse_member("x/best.pt@0")
    with pytest.raises(TrainError, match="not a number"):
        parse_member("x/best.pt@w")
    a = {"w": torch.tensor([0.0, 4.0]), "n": torch.tensor(5)}
    b = {"w": torch.tensor([4.0, 8.0]), "n": torch.tensor(9)}
    out = average_states([a, b], [1.0, 3.0])
    torch.testing.assert_close(out["w"], torch.tensor([3.0, 7.0]))
    assert int(out["n"]) == 5
    with pytest.raises(TrainError, match="shape"):
        average_states([a, {"w": torch.zeros(3), "n": torch.tensor(1)}], [1, 1])


def test_blend_averages_exports_and_records_its_members(members, tmp_path):
    tmp, data, runs = members
    out = tmp_path / "soup"
    assert main(["blend", "--method", "gril", "--member", f"{runs['a']}@1", "--member", f"{runs['b']}@3",
                 "--data", str(data), "--out", str(out), "--runs", str(tmp_path / "runs"),
                 "--run-name", "soup"]) == 0
    sa, sb, ss = _state(runs["a"]), _state(runs["b"]), _state(tmp_path / "runs" / "soup" / "best.pt")
    moved = 0
    for k, v in ss.items():
        if v.is_floating_point():
            torch.testing.assert_close(v, 0.25 * sa[k] + 0.75 * sb[k], rtol=1e-5, atol=1e-6)
            moved += int(not torch.equal(sa[k], sb[k]))
    assert moved > 10
    rec = json.loads((out / "gril.json").read_text())
    assert [m["weight"] for m in rec["init"]["blend"]] == [1.0, 3.0]
    assert rec["init"]["blend"][0]["path"].endswith("a/best.pt")
    assert check_contract(out / "gril_int8.onnx", "gril", "int8")


def test_a_one_member_blend_is_that_model(members, tmp_path):
    tmp, data, runs = members
    out = tmp_path / "one"
    assert main(["blend", "--method", "gril", "--member", str(runs["a"]), "--data", str(data),
                 "--out", str(out), "--runs", str(tmp_path / "runs"), "--run-name", "one"]) == 0
    x = np.random.default_rng(0).integers(0, 256, (3, 32, 32, 3), dtype=np.uint8)
    mine, theirs = ort_outputs(out / "gril_fp32.onnx", x), ort_outputs(tmp / "m_a" / "gril_fp32.onnx", x)
    for k in ("action", "gaze"):
        np.testing.assert_allclose(mine[k], theirs[k], rtol=0, atol=1e-6)


def test_bn_recalibration_changes_statistics_not_weights(members, tmp_path):
    tmp, data, runs = members
    assert main(["blend", "--method", "gril", "--member", str(runs["a"]), "--member", str(runs["b"]),
                 "--data", str(data), "--out", str(tmp_path / "bn"), "--runs", str(tmp_path / "runs"),
                 "--run-name", "bn", "--bn-frames", "16"]) == 0
    sa, sb, ss = _state(runs["a"]), _state(runs["b"]), _state(tmp_path / "runs" / "bn" / "best.pt")
    means = [k for k in ss if k.endswith("running_mean")]
    assert means and any(not torch.allclose(ss[k], 0.5 * (sa[k] + sb[k])) for k in means)
    w = next(k for k in ss if k.endswith(".weight") and ss[k].ndim == 4)
    torch.testing.assert_close(ss[w], 0.5 * (sa[w] + sb[w]))
    rec = json.loads((tmp_path / "bn" / "gril.json").read_text())
    assert rec["init"]["bn_recalibration_frames"] == 16


def test_members_of_another_configuration_are_refused(members, tmp_path, capsys):
    tmp, data, runs = members
    assert main(["blend", "--method", "gril", "--member", str(runs["a"]), "--member", str(runs["wide"]),
                 "--data", str(data), "--out", str(tmp_path / "x"), "--runs", str(tmp_path / "runs")]) == 2
    assert "model.head_hidden" in capsys.readouterr().err
    assert main(["blend", "--method", "bc", "--member", str(runs["a"]), "--data", str(data),
                 "--out", str(tmp_path / "y"), "--runs", str(tmp_path / "runs")]) == 2
    assert "not bc" in capsys.readouterr().err
