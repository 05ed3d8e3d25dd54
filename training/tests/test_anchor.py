"""Conservative fine-tune (train.anchor_successes, issue 14): the on-policy flights that reached
the truck with no expert takeover take the starting model's own actions as targets; every other
sample keeps its shadow label."""

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from gril_train.config import load_config
from gril_train.models import build_model
from gril_train.train import TrainError, _anchor_teacher, anchor_targets, anchored_episodes
from test_ema import TINY


def _ep(**meta):
    return SimpleNamespace(meta=meta)


def test_only_unaided_on_policy_arrivals_are_anchored():
    ds = SimpleNamespace(episodes=[
        _ep(on_policy=True, success=True, expert_frames=0),     # the policy flew it to the truck
        _ep(on_policy=True, success=True, expert_frames=12),    # the expert took over on the way
        _ep(on_policy=True, success=False, expert_frames=0),    # a failed flight
        _ep(success=True),                                      # a demonstration
        _ep(on_policy=True, success=True),                      # no takeover count: not anchored
    ])
    assert anchored_episodes(ds).tolist() == [True, False, False, False, False]


def test_anchored_samples_take_the_teachers_actions_and_the_rest_keep_their_labels():
    cfg = load_config(None, overrides=TINY + ["model.context=turn_memory+body_velocity"])
    torch.manual_seed(0)
    teacher = build_model("gril", cfg).eval()
    x = torch.rand(4, 3, 32, 32)
    ctx = torch.tensor([[1.0, 0.5, 0.0], [0.0, 0.0, 0.0], [-1.0, 0.2, 0.1], [1.0, 0.0, 0.0]])
    labels = torch.full((4, 4), 0.9)
    b = {"x": x, "ctx": ctx, "action": labels.clone()}
    anchor_targets(b, teacher, np.array([True, False, True, False]))
    with torch.no_grad():
        want = teacher(x, ctx)["action"]
    torch.testing.assert_close(b["action"][[0, 2]], want[[0, 2]], rtol=0, atol=0)
    torch.testing.assert_close(b["action"][[1, 3]], labels[[1, 3]], rtol=0, atol=0)
    assert not torch.allclose(want[0], labels[0])


def test_the_teacher_is_a_frozen_copy_and_agil_is_refused():
    cfg = load_config(None, overrides=TINY)
    model = build_model("bc", cfg)
    p = SimpleNamespace(ds=SimpleNamespace(episodes=[_ep(on_policy=True, success=True, expert_frames=0),
                                                     _ep(success=True)]),
                        train=SimpleNamespace(episode=np.array([0, 1, 1, 0])))
    teacher, mask = _anchor_teacher(model, "bc", p)
    assert mask.tolist() == [True, False, False, True]
    assert teacher is not model and not teacher.training
    assert not any(q.requires_grad for q in teacher.parameters())
    with torch.no_grad():
        next(model.parameters()).add_(1.0)
    assert not torch.equal(next(model.parameters()), next(teacher.parameters()))
    with pytest.raises(TrainError, match="anchor_successes"):
        _anchor_teacher(build_model("agil", cfg), "agil", p)


def test_a_run_with_anchors_trains_through_the_cli(tmp_path):
    """The flag through `gril_train train` from an init (the fixture's episodes are
    demonstrations: nothing anchored, the run trains as without it)."""
    from demo_fixture import make_dataset
    from gril_train.cli import main
    data = make_dataset(tmp_path / "demos", n_episodes=4, n_frames=6, size=32, seed=0, with_failed=False)
    sets = lambda extra: [x for kv in TINY + [f"data.cache_dir={tmp_path / 'cache'}", *extra] for x in ("--set", kv)]
    assert main(["train", "--method", "bc", "--data", str(data), "--runs", str(tmp_path / "runs"),
                 "--run-name", "init", *sets([])]) == 0
    assert main(["train", "--method", "bc", "--data", str(data), "--runs", str(tmp_path / "runs"),
                 "--run-name", "anchored", "--init", str(tmp_path / "runs" / "init" / "best.pt"),
                 *sets(["train.anchor_successes=true", "train.freeze_trunk=true"])]) == 0
    ck = torch.load(tmp_path / "runs" / "anchored" / "best.pt", map_location="cpu", weights_only=True)
    assert ck["config"]["train"]["anchor_successes"] is True


@pytest.mark.parametrize("flag", ["train.anchor_successes=true", "train.freeze_trunk=true"])
def test_the_fine_tune_options_are_refused_without_an_init(tmp_path, flag):
    from demo_fixture import make_dataset
    from gril_train.train import train
    data = make_dataset(tmp_path / "demos", n_episodes=4, n_frames=6, size=32, seed=0, with_failed=False)
    cfg = load_config(None, overrides=TINY + [f"data.cache_dir={tmp_path / 'cache'}", flag])
    with pytest.raises(TrainError, match="give --init"):
        train("bc", data, cfg, tmp_path / "runs", "x")
