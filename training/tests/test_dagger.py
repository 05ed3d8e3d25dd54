"""DAgger support: several weighted dataset roots, fine-tuning from a checkpoint, `gril_train build`."""

import hashlib
import json

import numpy as np
import pytest
import torch

from demo_fixture import make_dataset
from gril_train.augment import gather_images
from gril_train.cli import main
from gril_train.config import load_config
from gril_train.data import ConcatFrames, DatasetError, load_dataset, parse_data_specs
from gril_train.export import check_contract
from gril_train.train import TrainError, effective_epochs, prepare_data, train

TINY = ["data.height_px=32", "data.width_px=32", "data.val_fraction=0.34",
        "model.width_mult=0.35", "model.extra_conv_channels=[8, 8]", "model.head_hidden=8",
        "train.epochs=1", "train.batch_size=4", "train.max_steps_per_epoch=2", "train.progress=false",
        "train.max_val_samples=8", "quant.calibration_frames=4", "quant.compare_frames=4"]


def _cfg(tmp, *extra):
    return load_config(None, TINY + [f"data.cache_dir={tmp / 'cache'}", *extra])


@pytest.fixture(scope="module")
def roots(tmp_path_factory):
    base = tmp_path_factory.mktemp("dagger")
    a = make_dataset(base / "demos", n_episodes=4, n_frames=6, size=32, seed=0, with_failed=False)
    b = make_dataset(base / "round1", n_episodes=3, n_frames=5, size=32, seed=1, with_failed=False)
    man = json.loads((b / "manifest.json").read_text())
    (b / "manifest.json").write_text(json.dumps({**man, "id": "round1"}))
    return base, a, b


def test_two_roots_with_a_weight_aggregate(roots):
    base, a, b = roots
    cfg = _cfg(base)
    pa, pb = prepare_data(a, cfg), prepare_data(b, cfg)
    p = prepare_data([str(a), f"{b}@3"], cfg)
    # sample counts: root b's training samples three times, validation once
    assert len(p.train) == len(pa.train) + 3 * len(pb.train)
    assert len(p.val) == len(pa.val) + len(pb.val)
    # episodes unique across roots, and each split keeps its roots' episodes
    names = [e.name for e in p.ds.episodes]
    assert len(names) == len(set(names)) == len(pa.ds.episodes) + len(pb.ds.episodes)
    assert not set(p.train_episodes) & set(p.val_episodes)
    assert len(p.train_episodes) + len(p.val_episodes) == len(names)
    assert set(np.unique(p.train.episode)).isdisjoint(np.unique(p.val.episode))
    assert p.val_episodes == [f"testdemo/{n}" for n in pa.val_episodes] + [f"round1/{n}" for n in pb.val_episodes]
    # the sample indices point at the right frames and episodes
    na = len(pa.train)
    np.testing.assert_array_equal(gather_images(p.frames, p.train, np.arange(na)),
                                  gather_images(pa.frames, pa.train, np.arange(na)))
    want_b = gather_images(pb.frames, pb.train, np.arange(len(pb.train)))
    for k in range(3):
        sl = np.arange(na + k * len(pb.train), na + (k + 1) * len(pb.train))
        np.testing.assert_array_equal(gather_images(p.frames, p.train, sl), want_b)
        np.testing.assert_array_equal(p.train.action[sl], pb.train.action)
    np.testing.assert_array_equal(p.val.action, np.concatenate([pa.val.action, pb.val.action]))
    for i in np.unique(p.val.episode):
        ep = p.ds.episodes[i]
        sel = p.val.episode == i
        assert sel.sum() == len(ep.frames)
        np.testing.assert_array_equal(p.val.action[sel], ep.actions)
    # identity: deterministic, order-independent, weight-dependent, not a single root's
    lines = sorted([f"testdemo:{pa.ds.sha256}:1", f"round1:{pb.ds.sha256}:3"])
    assert p.ds.sha256 == hashlib.sha256("\n".join(lines).encode()).hexdigest()
    assert p.ds.dataset_id == "round1@3+testdemo"
    assert p.ds.sha256 not in (pa.ds.sha256, pb.ds.sha256)
    assert prepare_data(f"{b}@3,{a}", cfg).ds.sha256 == p.ds.sha256
    assert prepare_data([a, b], cfg).ds.sha256 != p.ds.sha256
    assert [(r["id"], r["weight"], r["train_samples"]) for r in p.roots] == [
        ("testdemo", 1, len(pa.train)), ("round1", 3, 3 * len(pb.train))]


def test_single_root_identity_unchanged(roots):
    base, a, _ = roots
    cfg = _cfg(base)
    ds = load_dataset(a)
    for spec in (a, str(a), f"{a}@1", [str(a)]):
        p = prepare_data(spec, cfg)
        assert (p.ds.dataset_id, p.ds.sha256) == (ds.dataset_id, ds.sha256)
        assert p.train_episodes[0] == ds.episodes[p.train.episode[0]].name
        assert isinstance(p.frames, np.memmap) or isinstance(p.frames, np.ndarray)
    p2 = prepare_data(f"{a}@2", cfg)
    assert p2.ds.sha256 != ds.sha256 and p2.ds.dataset_id == "testdemo@2"
    assert len(p2.train) == 2 * len(prepare_data(a, cfg).train)


def test_data_spec_errors(roots):
    _, a, b = roots
    assert [(r.path, r.weight) for r in parse_data_specs([f"{a}@2,{b}"])] == [(a, 2), (b, 1)]
    for bad, msg in ((f"{a}@0", ">= 1"), (f"{a}@x", "integer"), ([str(a), f"{a}@2"], "twice"), ([], "no dataset")):
        with pytest.raises(DatasetError, match=msg):
            parse_data_specs(bad)


def test_concat_frames_indexing():
    x = np.arange(5 * 2 * 2 * 3, dtype=np.uint8).reshape(5, 2, 2, 3)
    c = ConcatFrames([x[:2], x[2:3], x[3:]])
    assert c.shape == x.shape and len(c) == 5 and c.dtype == np.uint8
    idx = np.array([4, 0, 2, 2, 1, -1])
    np.testing.assert_array_equal(c[idx], x[idx])
    np.testing.assert_array_equal(c[3], x[3])
    np.testing.assert_array_equal(c[1:4], x[1:4])
    np.testing.assert_array_equal(c[x[:, 0, 0, 0] > 20], x[x[:, 0, 0, 0] > 20])
    np.testing.assert_array_equal(np.asarray(c), x)
    with pytest.raises(IndexError):
        c[np.array([5])]


def test_init_loads_the_weights_and_refuses_a_mismatch(roots, monkeypatch):
    import gril_train.train as tr
    base, a, b = roots
    runs = base / "runs_init"
    cfg = _cfg(base)
    run0 = train("gril", a, cfg, runs, run_name="r0")
    ck = torch.load(run0 / "best.pt", weights_only=True)
    seen = {}
    real_fit = tr._fit_stage

    def spy(model, *args, **kw):
        seen.setdefault("state", {k: v.detach().clone() for k, v in model.state_dict().items()})
        return real_fit(model, *args, **kw)

    monkeypatch.setattr(tr, "_fit_stage", spy)
    # fine-tune on the aggregate, with a sample cap (8 samples at batch 4 = 2 steps, 1 epoch)
    cfg1 = _cfg(base, "train.max_train_samples=8", "train.epochs=3", "train.max_steps_per_epoch=0",
                "train.seed=7")
    run1 = train("gril", [a, f"{b}@2"], cfg1, runs, run_name="r1", init=run0 / "best.pt")
    assert seen["state"].keys() == ck["state_dict"].keys()
    for k, v in ck["state_dict"].items():
        assert torch.equal(seen["state"][k], v), k
    rec = json.loads((run1 / "config.json").read_text())
    assert rec["init"]["path"] == str((run0 / "best.pt").resolve()) and len(rec["init"]["sha256"]) == 64
    assert [r["weight"] for r in rec["dataset"]["roots"]] == [1, 2]
    summary = json.loads((run1 / "summary.json").read_text())
    assert summary["epochs"] == 1 and summary["best"]["steps"] == 2
    after = torch.load(run1 / "best.pt", weights_only=True)["state_dict"]
    assert any(not torch.equal(after[k], v) for k, v in ck["state_dict"].items())
    # refusals, before any run directory is made
    with pytest.raises(TrainError, match="'gril' model; this run trains 'bc'"):
        train("bc", a, cfg, runs, run_name="bad1", init=run0 / "best.pt")
    with pytest.raises(TrainError, match="model.width_mult"):
        train("gril", a, _cfg(base, "model.width_mult=0.5"), runs, run_name="bad2", init=run0)
    with pytest.raises(TrainError, match="model.head_hidden"):
        train("gril", a, _cfg(base, "model.head_hidden=16"), runs, run_name="bad3", init=run0)
    with pytest.raises(TrainError, match="not found"):
        train("gril", a, cfg, runs, run_name="bad4", init=base / "missing.pt")
    assert not any((runs / n).exists() for n in ("bad1", "bad2", "bad3", "bad4"))


def test_an_init_at_another_input_size_keeps_the_convs_and_resamples_the_heads(tmp_path):
    from gril_train.models import build_model
    from gril_train.train import build_run_model
    small = load_config(None, TINY + ["model.context=turn_memory"])  # 32 px: a 1 x 1 feature map
    big = load_config(None, TINY + ["model.context=turn_memory", "data.height_px=96", "data.width_px=64"])
    torch.manual_seed(0)
    old = build_model("gril", small).eval()
    with torch.no_grad():  # a head weight that varies over the map, so the resampling is seen
        old.action_head[0].weight.normal_()
    ck = {"method": "gril", "state_dict": old.state_dict(), "config": small.to_dict()}
    new = build_run_model("gril", big, ck).eval()
    assert old.trunk.out_hw == (1, 1) and new.trunk.out_hw == (3, 2)
    for k, v in old.state_dict().items():
        if not k.endswith(("action_head.0.weight", "gaze_head.0.weight")):
            assert torch.equal(new.state_dict()[k], v), k
    c = new.trunk.out_channels
    wa_old, wa_new = old.action_head[0].weight, new.action_head[0].weight
    assert wa_new.shape == (wa_old.shape[0], c * 3 * 2 + 1)
    torch.testing.assert_close(wa_new[:, -1], wa_old[:, -1])  # the context column is kept
    # A feature map constant over space gets the old head's response, context included.
    f = torch.rand(5, c)
    ctx = torch.tensor([[-1.0], [0.0], [1.0], [1.0], [0.0]])
    with torch.no_grad():
        for head, w_old in ((new.action_head, old.action_head), (new.gaze_head, old.gaze_head)):
            extra = [ctx * small.model.context_gain] if head is new.action_head else []
            x_old = torch.cat([f] + extra, 1)
            x_new = torch.cat([f[:, :, None].expand(5, c, 6).reshape(5, -1)] + extra, 1)
            torch.testing.assert_close(head(x_new), w_old(x_old))
    # The same input size: the state is loaded unchanged.
    same = build_run_model("gril", small, ck).eval()
    for k, v in old.state_dict().items():
        assert torch.equal(same.state_dict()[k], v), k

    # AGIL (its gaze network decodes a heatmap of the input's size) is refused by name, before any work.
    from gril_train.train import load_init_checkpoint
    path = tmp_path / "agil.pt"
    torch.save({"method": "agil", "state_dict": {}, "config": small.to_dict()}, path)
    load_init_checkpoint(path, "agil", small)
    with pytest.raises(TrainError, match="data.height_px.*AGIL model keeps its input size"):
        load_init_checkpoint(path, "agil", big)


def test_max_train_samples_caps_epochs():
    cfg = load_config(None, ["train.max_train_samples=20000", "train.epochs=5", "train.sample_budget=0"])
    assert effective_epochs(cfg, 100_000) == 1
    assert effective_epochs(cfg, 8_000) == 3
    cfg.train.max_train_samples = 0
    assert effective_epochs(cfg, 100_000) == 5


def test_build_cli_writes_three_files_and_fine_tunes(roots, monkeypatch, capsys):
    import gril_train.pipeline as pl
    base, a, b = roots
    monkeypatch.setattr(pl, "SHIPPED_MODELS_DIR", base / "shipped_models")
    out0, out1, runs = base / "round0", base / "round1_models", base / "runs_build"
    sets = [x for kv in TINY + [f"data.cache_dir={base / 'cache'}"] for x in ("--set", kv)]
    assert main(["build", "--method", "bc", "--data", str(a), "--out", str(out0), "--runs", str(runs),
                 "--run-name", "bc_r0", *sets]) == 0
    assert sorted(p.name for p in out0.iterdir()) == ["bc.json", "bc_fp32.onnx", "bc_int8.onnx"]
    meta = check_contract(out0 / "bc_int8.onnx", "bc", "int8")
    ds = load_dataset(a)
    assert meta["gril.dataset"] == f"{ds.dataset_id} sha256:{ds.sha256}"
    check_contract(out0 / "bc_fp32.onnx", "bc", "none")
    rec0 = json.loads((out0 / "bc.json").read_text())
    assert rec0["files"] == {n: pl.sha256_file(out0 / n) for n in ("bc_int8.onnx", "bc_fp32.onnx")}
    assert rec0["checkpoint"] == str(runs / "bc_r0" / "best.pt") and rec0["init"] is None
    assert "mse_weighted" in rec0["val"] and rec0["train_time_s"] >= 0
    # next round: fine-tune on the aggregate from round 0's checkpoint
    assert main(["build", "--method", "bc", "--data", f"{a},{b}@2", "--init", rec0["checkpoint"],
                 "--out", str(out1), "--runs", str(runs), "--run-name", "bc_r1", *sets]) == 0
    rec1 = json.loads((out1 / "bc.json").read_text())
    meta1 = check_contract(out1 / "bc_int8.onnx", "bc", "int8")
    assert meta1["gril.dataset"] == f"{rec1['dataset']['id']} sha256:{rec1['dataset']['sha256']}"
    assert rec1["dataset"]["sha256"] != ds.sha256 and len(rec1["dataset"]["roots"]) == 2
    assert rec1["init"]["path"] == rec0["checkpoint"]
    # a mismatched init and an --out inside the shipped models folder are refused
    capsys.readouterr()
    assert main(["build", "--method", "gril", "--data", str(a), "--init", rec0["checkpoint"],
                 "--out", str(base / "r_bad"), "--runs", str(runs), *sets]) == 2
    assert "this run trains 'gril'" in capsys.readouterr().err
    assert not (base / "r_bad").exists()
    assert main(["build", "--method", "bc", "--data", str(a), "--out", str(base / "shipped_models" / "x"),
                 "--runs", str(runs), *sets]) == 2
    assert "shipped models" in capsys.readouterr().err
    assert not (base / "shipped_models").exists()
