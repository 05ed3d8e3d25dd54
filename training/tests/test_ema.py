"""Weight moving average (train.ema_decay, issue 14): the average's arithmetic, and that with it
on, the weights validated, kept in best.pt and exported are the average, not the last step's."""

import json

import pytest
import torch

import gril_train.train as tr
from demo_fixture import make_dataset
from gril_train.cli import main
from gril_train.config import ConfigError, load_config
from gril_train.train import WeightEma

TINY = ["data.height_px=32", "data.width_px=32", "data.val_fraction=0.34",
        "model.width_mult=0.35", "model.extra_conv_channels=[8, 8]", "model.head_hidden=8",
        "train.epochs=1", "train.batch_size=4", "train.max_steps_per_epoch=6", "train.progress=false",
        "train.max_val_samples=8", "quant.calibration_frames=4", "quant.compare_frames=4"]


def test_the_average_follows_its_formula_and_copies_integer_buffers():
    m = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.BatchNorm1d(2))
    ema = WeightEma(m, 0.5)
    w0 = m[0].weight.detach().clone()
    expect = w0.clone()
    for i in range(4):
        with torch.no_grad():
            m[0].weight.add_(1.0)
            m[1].num_batches_tracked.add_(3)
        ema.update(m)
        d = min(0.5, (1.0 + i) / (10.0 + i))  # warm-up: 0.1, 0.18, 0.25, 0.31 (all below 0.5)
        expect = d * expect + (1 - d) * m[0].weight.detach()
    torch.testing.assert_close(ema.state["0.weight"], expect)
    assert not torch.equal(ema.state["0.weight"], m[0].weight.detach())
    assert int(ema.state["1.num_batches_tracked"]) == int(m[1].num_batches_tracked) == 12
    raw = ema.swap_into(m)
    torch.testing.assert_close(m[0].weight.detach(), expect)
    torch.testing.assert_close(raw["0.weight"], w0 + 4.0)


def test_the_decay_is_range_checked():
    with pytest.raises(ConfigError, match="train.ema_decay"):
        load_config(None, overrides=["train.ema_decay=1.0"])


def test_training_keeps_and_exports_the_average(tmp_path, monkeypatch):
    import gril_train.pipeline as pl
    monkeypatch.setattr(pl, "SHIPPED_MODELS_DIR", tmp_path / "shipped_models")
    made: list[WeightEma] = []

    class Recording(WeightEma):
        def __init__(self, model, decay):
            super().__init__(model, decay)
            made.append(self)

        def swap_into(self, model):
            self.last_raw = super().swap_into(model)
            return self.last_raw

    monkeypatch.setattr(tr, "WeightEma", Recording)
    data = make_dataset(tmp_path / "demos", n_episodes=4, n_frames=6, size=32, seed=0, with_failed=False)
    sets = [x for kv in TINY + [f"data.cache_dir={tmp_path / 'cache'}", "train.ema_decay=0.9"]
            for x in ("--set", kv)]
    out = tmp_path / "m"
    assert main(["build", "--method", "gril", "--data", str(data), "--out", str(out), "--runs",
                 str(tmp_path / "runs"), "--run-name", "ema", *sets]) == 0
    assert len(made) == 1 and made[0].updates == 6
    ck = torch.load(tmp_path / "runs" / "ema" / "best.pt", map_location="cpu", weights_only=True)
    assert ck["config"]["train"]["ema_decay"] == 0.9
    rec = json.loads((out / "gril.json").read_text())
    assert rec["config"]["train"]["ema_decay"] == 0.9
    # One epoch: what was validated, kept and exported is the final average, not the raw weights.
    kept, avg, raw = ck["state_dict"], made[0].state, made[0].last_raw
    assert set(kept) == set(avg)
    for key, v in kept.items():
        torch.testing.assert_close(v, avg[key], rtol=0, atol=0)
    moved = [k for k, v in kept.items() if v.is_floating_point() and not torch.equal(v, raw[k])]
    assert len(moved) > 10, moved
