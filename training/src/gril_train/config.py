"""Typed training configuration with defaults and range checks, loaded from TOML.

One file (``configs/default.toml``) holds every setting; command-line overrides use
``section.key=value``. The whole resolved config is recorded in each run directory and in the
exported model's ``gril.train_config`` metadata.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

METHODS = ("gril", "bc", "agil", "cgl")


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type or out of range."""


@dataclass
class DataConfig:
    # Training resolution (square frames are not required; H and W are independent).
    height_px: int = 96
    width_px: int = 96
    val_fraction: float = 0.15
    split_seed: int = 0
    # Appendix B: horizontally flipped copy of each training trajectory.
    flip_augment: bool = True
    # Appendix B: reject this fraction of zero-yaw samples (after flipping).
    zero_yaw_reject_fraction: float = 0.9
    # |yaw| <= this counts as "zero yaw" (the paper's joystick produced exact zeros).
    zero_yaw_eps: float = 1e-3
    undersample_seed: int = 1
    # Skip episodes marked failed (meta.json "success": false or under a `failed/` folder).
    include_failed: bool = False
    # Refuse the dataset when more than this fraction of rows is invalid (missing frame, bad value).
    max_bad_row_fraction: float = 0.05
    # Where decoded-frame caches go; relative paths are relative to the training/ directory.
    cache_dir: str = "cache"
    # Use every n-th frame of each episode (1 = all). Consecutive frames are nearly identical.
    frame_stride: int = 1


#: Context inputs a model may declare (`model.context`; "" = none) and their input widths.
CONTEXT_WIDTHS = {"": 0, "turn_memory": 1, "turn_memory+body_velocity": 3}
CONTEXT_KINDS = tuple(CONTEXT_WIDTHS)


@dataclass
class ModelConfig:
    width_mult: float = 0.5
    # Local torchvision MobileNetV2 ImageNet state_dict (.pth); empty = random init. Never downloaded.
    pretrained_path: str = ""
    extra_conv_channels: list[int] = field(default_factory=lambda: [128, 64])
    head_hidden: int = 256
    dropout: float = 0.2
    # Context input (model contract `gril.context`, docs/architecture.md): "" = image only;
    # "turn_memory" = one extra float input, the sign (-1, 0, +1) of the last yaw-rate output whose
    # magnitude exceeded `context_threshold` since the policy engaged (0 before any). It carries
    # the one bit of memory a search needs ("keep turning the way you last turned"), which a
    # single frame without the truck in it cannot give. "turn_memory+body_velocity" adds the
    # vehicle's horizontal velocity in its heading frame (forward, right; / 4 m/s, clamped to
    # +-2) from the flight controller's estimate: the expert's pitch and roll are feedback laws on
    # it (speed hold, sideslip damping), which one frame cannot show. It feeds the action head only.
    context: str = ""
    context_threshold: float = 0.25
    # The context is multiplied by this inside the network before it joins the features. With
    # Adam every weight moves by about the learning rate per step, so a gain makes the one
    # context column learn as fast as the hundreds of image features together: fine-tuned from
    # an image-only model at gain 1 (40k samples), the memory moved the yaw output by only
    # about +-0.1 where the expert's search turns at 0.45-0.7.
    context_gain: float = 8.0


@dataclass
class LossConfig:
    # Appendix B weights for roll, pitch, yaw_rate, throttle.
    action_weights: list[float] = field(default_factory=lambda: [0.1, 0.1, 0.7, 0.1])
    # lambda for the action (BC) term and for the gaze term (GRIL: gaze MSE; CGL: coverage loss).
    action_lambda: float = 0.9
    gaze_lambda: float = 0.1
    # Gaze heatmap kernel size in pixels of a 224-pixel-wide image (appendix C: 10).
    heatmap_kernel_px: float = 10.0
    # Training-only clearance targets (issue 14), from `gril-sim clearance` (clearance.csv beside
    # each log.csv: the expert's look-ahead free distance per 5-degree probe, privileged depth).
    # clearance_lambda > 0 adds an auxiliary head to GRIL/BC/BC+CGL that predicts the clearance
    # profile over +-clearance_half_deg (divided by CLEARANCE_RANGE_M, MSE) from the image
    # features; it is not exported, so the onboard contract is unchanged. Episodes without the
    # file contribute nothing to that term.
    clearance_lambda: float = 0.0
    clearance_half_deg: float = 45.0
    # Up-weighting near obstacles: a sample whose least clearance within +-near_half_deg is
    # below near_m counts near_weight times in the action loss (1 = off; the loss is normalized
    # by the batch's total weight, so only the emphasis moves).
    near_weight: float = 1.0
    near_m: float = 2.0
    near_half_deg: float = 30.0


@dataclass
class TrainConfig:
    epochs: int = 30
    batch_size: int = 32
    lr: float = 3e-4
    lr_decay_rate: float = 0.9
    lr_decay_steps: int = 10_000
    # "staircase" (lr * lr_decay_rate ** floor(step / lr_decay_steps), the paper's recipe) or
    # "cosine" (lr * (1 + cos(pi * step / total)) / 2 over the stage's total steps: a fine-tune's
    # last weights come from small steps, not from a full-size one).
    lr_schedule: str = "staircase"
    # Linear warm-up from lr / lr_warmup_steps to lr over the first lr_warmup_steps (0 = off):
    # a fresh Adam's first steps move every weight by about lr whatever its gradient's size.
    lr_warmup_steps: int = 0
    seed: int = 42
    threads: int = 2
    # Training samples seen per method (epochs x train samples), 0 = off. When set, the epoch count
    # is min(epochs, max(1, round(sample_budget / n_train))): this is what keeps all four methods
    # within the CPU time budget whatever the dataset size (see configs/default.toml).
    sample_budget: int = 116_000
    channels_last: bool = True
    # Cap on training steps per epoch (0 = full epoch); used by smoke tests.
    max_steps_per_epoch: int = 0
    # Hard cap on training samples seen per stage (0 = off): training stops after
    # ceil(max_train_samples / batch_size) steps, part way through an epoch if need be. Unlike
    # sample_budget (which never goes below one full epoch), this sets a fine-tuning run's size
    # whatever the size of the aggregated data (DAgger: --set train.max_train_samples=20000).
    max_train_samples: int = 0
    # Cap on validation samples evaluated per epoch (0 = all).
    max_val_samples: int = 0
    # AGIL: epochs for the gaze-heatmap network trained before the policy (0 = same as epochs).
    agil_gaze_epochs: int = 0
    # With a context input: probability that a training sample's context is replaced by 0 (the
    # value right after engage), so the policy cannot lean on its memory alone (copycat problem).
    context_dropout: float = 0.2
    # Exponential moving average of the weights (Polyak averaging), 0 = off. With decay d > 0 the
    # model that is validated, kept as best.pt and exported is the average, updated after every
    # optimizer step as ema = d * ema + (1 - d) * weights (BatchNorm statistics: copied, not
    # averaged); it smooths the step-to-step noise of the last steps of a short fine-tune.
    ema_decay: float = 0.0
    # Fine-tuning with the BatchNorm layers frozen: they normalize with their running statistics
    # (eval mode) and do not update them, so a fine-tune changes the weights (BatchNorm's scale and
    # shift included) and not the statistics the model flew with. Off by default (training from
    # scratch needs the statistics learned). In reports/2026-12-25-onpolicy-share a fine-tune at
    # lr 1e-12, where only the statistics moved, lost 13 of the shipped GRIL's 90 stationary
    # arrivals.
    freeze_bn: bool = False
    # Fine-tuning the heads only: every convolutional trunk (the MobileNetV2 backbone and the
    # extra convs; AGIL's streams too) keeps its weights and BatchNorm statistics (eval mode, no
    # gradient), and only the heads after it train. A fine-tune then changes how the features the
    # model flew with map to sticks (and gaze), not the features. Off by default.
    freeze_trunk: bool = False
    # Conservative fine-tune: on the on-policy episodes that the policy flew to the truck with no
    # expert takeover (meta.json on_policy, success, expert_frames 0), the action targets are the
    # starting model's own outputs (a frozen copy of the init in eval mode, on the same image and
    # context) instead of the shadow labels, so the fine-tune keeps what already works and the
    # labels act only through the flights that failed or needed the expert. GRIL, BC and BC+CGL.
    anchor_successes: bool = False
    progress: bool = True


@dataclass
class ExportConfig:
    opset: int = 17


@dataclass
class QuantConfig:
    # Frames drawn (seeded) from the training split for calibration.
    calibration_frames: int = 300
    calibration_seed: int = 7
    # Per-tensor weight scales: tract fuses a per-tensor rescale into its int8 matmul, not a
    # per-channel one (issue 7 profile: 4 extra passes per conv), so the pilot's int8 rewrite
    # (src/int8) is fastest with per-tensor weights.
    per_channel: bool = False
    # Operator types to quantize (onnxruntime op names).
    op_types: list[str] = field(default_factory=lambda: ["Conv", "Gemm", "MatMul", "ConvTranspose"])
    # Leave depthwise convolutions (group == in_channels > 1) in float.
    exclude_depthwise: bool = False
    # "minmax" | "entropy" | "percentile"
    calibrate_method: str = "minmax"
    activation_type: str = "uint8"
    weight_type: str = "int8"
    # Validation frames used to report int8-vs-float output error (0 = all).
    compare_frames: int = 500


@dataclass
class Config:
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    export: ExportConfig = field(default_factory=ExportConfig)
    quant: QuantConfig = field(default_factory=QuantConfig)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True, separators=(",", ":"))

    def validate(self) -> None:
        d, m, lo, t, q = self.data, self.model, self.loss, self.train, self.quant
        _check(8 <= d.height_px <= 1024 and 8 <= d.width_px <= 1024, "data.height_px/width_px in [8, 1024]")
        _check(0.0 <= d.val_fraction < 1.0, "data.val_fraction in [0, 1)")
        _check(0.0 <= d.zero_yaw_reject_fraction <= 1.0, "data.zero_yaw_reject_fraction in [0, 1]")
        _check(0.0 <= d.zero_yaw_eps < 1.0, "data.zero_yaw_eps in [0, 1)")
        _check(0.0 <= d.max_bad_row_fraction <= 1.0, "data.max_bad_row_fraction in [0, 1]")
        _check(1 <= d.frame_stride <= 1000, "data.frame_stride in [1, 1000]")
        _check(t.sample_budget >= 0, "train.sample_budget >= 0")
        _check(0.1 <= m.width_mult <= 2.0, "model.width_mult in [0.1, 2.0]")
        _check(len(m.extra_conv_channels) >= 1 and all(c >= 1 for c in m.extra_conv_channels),
               "model.extra_conv_channels: at least one positive channel count")
        _check(m.head_hidden >= 1, "model.head_hidden >= 1")
        _check(0.0 <= m.dropout < 1.0, "model.dropout in [0, 1)")
        _check(m.context in CONTEXT_KINDS, f"model.context: one of {CONTEXT_KINDS}")
        _check(0.0 < m.context_threshold < 1.0, "model.context_threshold in (0, 1)")
        _check(0.0 < m.context_gain <= 100.0, "model.context_gain in (0, 100]")
        _check(0.0 <= t.context_dropout <= 1.0, "train.context_dropout in [0, 1]")
        _check(0.0 <= t.ema_decay < 1.0, "train.ema_decay in [0, 1)")
        _check(len(lo.action_weights) == 4 and all(w >= 0 for w in lo.action_weights),
               "loss.action_weights: 4 non-negative numbers")
        _check(lo.action_lambda >= 0 and lo.gaze_lambda >= 0, "loss lambdas >= 0")
        _check(lo.clearance_lambda >= 0, "loss.clearance_lambda >= 0")
        _check(0 < lo.clearance_half_deg <= 90 and 0 < lo.near_half_deg <= 90,
               "loss.clearance_half_deg and loss.near_half_deg in (0, 90]")
        _check(lo.near_weight >= 1 and lo.near_m > 0, "loss.near_weight >= 1 and loss.near_m > 0")
        _check(0.5 <= lo.heatmap_kernel_px <= 224, "loss.heatmap_kernel_px in [0.5, 224]")
        _check(1 <= t.epochs <= 10_000, "train.epochs in [1, 10000]")
        _check(1 <= t.batch_size <= 4096, "train.batch_size in [1, 4096]")
        _check(0 < t.lr < 1, "train.lr in (0, 1)")
        _check(0 < t.lr_decay_rate <= 1, "train.lr_decay_rate in (0, 1]")
        _check(t.lr_decay_steps >= 1, "train.lr_decay_steps >= 1")
        _check(t.lr_schedule in ("staircase", "cosine"), "train.lr_schedule is staircase or cosine")
        _check(0 <= t.lr_warmup_steps <= 1_000_000, "train.lr_warmup_steps in [0, 1000000]")
        _check(t.threads >= 1, "train.threads >= 1")
        _check(t.max_steps_per_epoch >= 0 and t.max_val_samples >= 0 and t.agil_gaze_epochs >= 0
               and t.max_train_samples >= 0, "train caps >= 0")
        _check(self.export.opset >= 13, "export.opset >= 13")
        _check(q.calibration_frames >= 1, "quant.calibration_frames >= 1")
        _check(q.calibrate_method in ("minmax", "entropy", "percentile"),
               "quant.calibrate_method: minmax|entropy|percentile")
        _check(q.activation_type in ("uint8", "int8") and q.weight_type in ("uint8", "int8"),
               "quant.activation_type/weight_type: uint8|int8")
        _check(len(q.op_types) >= 1, "quant.op_types: at least one op type")


def _check(ok: bool, what: str) -> None:
    if not ok:
        raise ConfigError(f"invalid config: {what}")


_SECTIONS = {"data": DataConfig, "model": ModelConfig, "loss": LossConfig, "train": TrainConfig,
             "export": ExportConfig, "quant": QuantConfig}


def _coerce(section: str, key: str, proto: Any, value: Any) -> Any:
    where = f"{section}.{key}"
    if isinstance(proto, bool):
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0"):
            return value.lower() in ("true", "1")
        raise ConfigError(f"{where}: expected a boolean, got {value!r}")
    if isinstance(proto, int):
        if isinstance(value, bool):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, str):
            try:
                return int(value)
            except ValueError as e:
                raise ConfigError(f"{where}: expected an integer, got {value!r}") from e
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if isinstance(proto, float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError as e:
                raise ConfigError(f"{where}: expected a number, got {value!r}") from e
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if isinstance(proto, str):
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    if isinstance(proto, list):
        if isinstance(value, str):
            try:
                value = json.loads(value)
            except json.JSONDecodeError as e:
                raise ConfigError(f"{where}: expected a JSON list, got {value!r}") from e
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if proto and isinstance(proto[0], (int, float)) and not isinstance(proto[0], bool):
            elem = type(proto[0])
            try:
                return [elem(v) for v in value]
            except (TypeError, ValueError) as e:
                raise ConfigError(f"{where}: bad list element in {value!r}") from e
        return [str(v) for v in value]
    raise ConfigError(f"{where}: unsupported type")


def config_from_dict(raw: dict[str, Any]) -> Config:
    cfg = Config()
    for section, values in raw.items():
        if section not in _SECTIONS:
            raise ConfigError(f"unknown config section [{section}]")
        if not isinstance(values, dict):
            raise ConfigError(f"[{section}] must be a table")
        obj = getattr(cfg, section)
        for key, value in values.items():
            if not hasattr(obj, key):
                raise ConfigError(f"unknown config key {section}.{key}")
            setattr(obj, key, _coerce(section, key, getattr(obj, key), value))
    cfg.validate()
    return cfg


def load_config(path: str | Path | None, overrides: list[str] | None = None) -> Config:
    """Load a TOML config (None = built-in defaults) and apply ``section.key=value`` overrides."""
    raw: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        try:
            raw = tomllib.loads(p.read_text())
        except FileNotFoundError as e:
            raise ConfigError(f"config file not found: {p}") from e
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"config file {p} is not valid TOML: {e}") from e
    for ov in overrides or []:
        if "=" not in ov or "." not in ov.split("=", 1)[0]:
            raise ConfigError(f"override must look like section.key=value, got {ov!r}")
        lhs, value = ov.split("=", 1)
        section, key = lhs.split(".", 1)
        raw.setdefault(section, {})[key] = value
    return config_from_dict(raw)


TRAINING_DIR = Path(__file__).resolve().parents[2]
DEFAULT_CONFIG = TRAINING_DIR / "configs" / "default.toml"
