import math
import pytest

from gril_train.config import DEFAULT_CONFIG, Config, ConfigError, load_config
from gril_train.train import effective_epochs, lr_at


def test_default_file_matches_builtin_defaults():
    assert load_config(DEFAULT_CONFIG).to_dict() == Config().to_dict()


def test_overrides_and_range_errors():
    cfg = load_config(None, ["data.height_px=224", "model.width_mult=1.0", "quant.op_types=[\"Conv\"]"])
    assert cfg.data.height_px == 224 and cfg.model.width_mult == 1.0 and cfg.quant.op_types == ["Conv"]
    with pytest.raises(ConfigError, match="width_mult"):
        load_config(None, ["model.width_mult=5"])
    with pytest.raises(ConfigError, match="unknown config key"):
        load_config(None, ["train.nope=1"])
    with pytest.raises(ConfigError, match="integer"):
        load_config(None, ["train.epochs=abc"])


def test_lr_cosine_schedule_and_warmup():
    cfg = Config()
    # The default is the staircase whatever the total, and no warm-up.
    assert lr_at(0, cfg, 1250) == 3e-4 and lr_at(1249, cfg, 1250) == 3e-4
    cfg.train.lr_schedule = "cosine"
    assert lr_at(0, cfg, 1000) == pytest.approx(3e-4)
    assert lr_at(500, cfg, 1000) == pytest.approx(1.5e-4)
    assert lr_at(999, cfg, 1000) < 1e-8 and lr_at(2000, cfg, 1000) == pytest.approx(0.0)
    assert all(lr_at(k + 1, cfg, 1000) <= lr_at(k, cfg, 1000) for k in range(999))
    assert lr_at(500, cfg) == 3e-4, "no total: the staircase"
    cfg.train.lr_warmup_steps = 100
    assert lr_at(0, cfg, 1000) == pytest.approx(3e-4 * 0.01)
    assert lr_at(49, cfg, 1000) == pytest.approx(3e-4 * 0.5 * 0.5 * (1 + math.cos(math.pi * 49 / 1000)))
    assert lr_at(100, cfg, 1000) == pytest.approx(3e-4 * 0.5 * (1 + math.cos(math.pi * 0.1)))
    with pytest.raises(ConfigError, match="lr_schedule"):
        load_config(None, ["train.lr_schedule=linear"])
    with pytest.raises(ConfigError, match="lr_warmup_steps"):
        load_config(None, ["train.lr_warmup_steps=-1"])
    assert load_config(None, ["train.lr_schedule=cosine", "train.lr_warmup_steps=125"]).train.lr_warmup_steps == 125


def test_lr_staircase_and_sample_budget():
    cfg = Config()
    assert lr_at(0, cfg) == 3e-4 and lr_at(9_999, cfg) == 3e-4
    assert lr_at(10_000, cfg) == pytest.approx(3e-4 * 0.9)
    assert lr_at(25_000, cfg) == pytest.approx(3e-4 * 0.81)
    cfg.train.sample_budget = 40_000
    assert effective_epochs(cfg, 10_000) == 4 and effective_epochs(cfg, 100_000) == 1
    assert effective_epochs(cfg, 100) == 30
    cfg.train.sample_budget = 0
    assert effective_epochs(cfg, 100_000) == 30
