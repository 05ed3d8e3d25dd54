"""Frozen BatchNorm for fine-tunes (train.freeze_bn, issue 14): the layers normalize with their
running statistics and keep them, while the weights (BatchNorm's scale and shift included) train."""

import torch

from demo_fixture import make_dataset
from gril_train.cli import main
from gril_train.train import freeze_batchnorm
from test_ema import TINY


def test_freeze_batchnorm_puts_only_the_batchnorm_layers_in_eval_mode():
    m = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.BatchNorm2d(4), torch.nn.ReLU(),
                            torch.nn.Flatten(), torch.nn.Dropout(0.5), torch.nn.LazyLinear(2))
    m.train()
    assert freeze_batchnorm(m) == 1
    assert not m[1].training and m[4].training and m.training
    before = (m[1].running_mean.clone(), m[1].running_var.clone())
    m(torch.randn(8, 3, 6, 6) * 5 + 3)
    assert torch.equal(m[1].running_mean, before[0]) and torch.equal(m[1].running_var, before[1])


def _train(tmp_path, name, extra):
    data = make_dataset(tmp_path / "demos", n_episodes=4, n_frames=6, size=32, seed=0, with_failed=False)
    sets = [x for kv in TINY + [f"data.cache_dir={tmp_path / 'cache'}", *extra] for x in ("--set", kv)]
    assert main(["train", "--method", "bc", "--data", str(data), "--runs", str(tmp_path / "runs"),
                 "--run-name", name, *sets]) == 0
    return torch.load(tmp_path / "runs" / name / "best.pt", map_location="cpu", weights_only=True)


def test_training_with_frozen_batchnorm_keeps_the_statistics_and_moves_the_weights(tmp_path):
    fresh = _build_initial_state()
    frozen = _train(tmp_path, "frozen", ["train.freeze_bn=true"])
    free = _train(tmp_path, "free", [])
    assert frozen["config"]["train"]["freeze_bn"] is True
    stats = [k for k in frozen["state_dict"] if k.endswith(("running_mean", "running_var"))]
    assert len(stats) > 10
    for k in stats:
        # A fresh BatchNorm's statistics are 0 and 1; frozen, they stay so; trained, they move.
        torch.testing.assert_close(frozen["state_dict"][k], fresh[k], rtol=0, atol=0)
    assert any(not torch.equal(free["state_dict"][k], fresh[k]) for k in stats)
    weights = [k for k, v in frozen["state_dict"].items() if k.endswith("weight") and v.is_floating_point()]
    assert sum(not torch.equal(frozen["state_dict"][k], fresh[k]) for k in weights) > 10, "the weights trained"


def _build_initial_state():
    from gril_train.config import load_config
    from gril_train.models import build_model
    cfg = load_config(None, overrides=TINY)
    return build_model("bc", cfg).state_dict()


def test_a_head_only_fine_tune_keeps_the_trunk_and_its_statistics_and_moves_the_heads(tmp_path):
    """train.freeze_trunk: from an init, the trunk's weights and BatchNorm statistics come out
    bit for bit as they went in; the heads train."""
    init = _train(tmp_path, "init", [])
    init_pt = tmp_path / "runs" / "init" / "best.pt"
    data = tmp_path / "demos"
    sets = [x for kv in TINY + [f"data.cache_dir={tmp_path / 'cache'}", "train.freeze_trunk=true", "train.lr=0.01"]
            for x in ("--set", kv)]
    assert main(["train", "--method", "bc", "--data", str(data), "--runs", str(tmp_path / "runs"),
                 "--run-name", "heads", "--init", str(init_pt), *sets]) == 0
    heads = torch.load(tmp_path / "runs" / "heads" / "best.pt", map_location="cpu", weights_only=True)
    assert heads["config"]["train"]["freeze_trunk"] is True
    trunk = [k for k in heads["state_dict"] if k.startswith("trunk.")]
    assert any(k.endswith("running_var") for k in trunk) and len(trunk) > 20
    for k in trunk:
        torch.testing.assert_close(heads["state_dict"][k], init["state_dict"][k], rtol=0, atol=0)
    moved = [k for k in heads["state_dict"] if k.startswith("action_head.")
             and not torch.equal(heads["state_dict"][k], init["state_dict"][k])]
    assert moved, "the action head trained"


def test_freezing_the_trunk_of_a_stage_with_only_trunk_weights_is_refused():
    import pytest
    from gril_train.config import load_config
    from gril_train.models import build_model
    from gril_train.train import TrainError, freeze_trunks
    model = build_model("bc", load_config(None, overrides=TINY))
    with pytest.raises(TrainError, match="freeze_trunk"):
        freeze_trunks(model, list(model.trunk.parameters()))
    _, left = freeze_trunks(model, list(model.parameters()))
    assert left and all(q.requires_grad for q in left)
    assert not any(q.requires_grad for q in model.trunk.parameters())
