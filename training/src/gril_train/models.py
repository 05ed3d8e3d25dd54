"""Networks: GRIL (and BC, BC+CGL: same trunk), AGIL (gaze-heatmap network + two-stream policy).

Every network takes float images in [0, 1], NCHW, RGB, and normalizes them itself with the
ImageNet statistics (so the ONNX wrapper only casts, scales and transposes). Outputs are dicts:
``action`` [b, 4] in [-1, 1] (tanh), ``gaze`` [b, 2] in [0, 1] where the method has one, and
``features`` (last conv activations, used by CGL).
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision

from .config import CONTEXT_WIDTHS, Config
from .data import clearance_columns
from .losses import expected_coordinate

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class ModelError(ValueError):
    """A model could not be built (bad weights file, unknown method)."""


class Normalize(nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


def mobilenet_v2_features(width_mult: float, pretrained_path: str = "") -> nn.Module:
    """torchvision MobileNetV2 without its classifier; ImageNet weights only from a local file."""
    net = torchvision.models.mobilenet_v2(weights=None, width_mult=width_mult)
    if pretrained_path:
        p = Path(pretrained_path)
        if not p.is_file():
            raise ModelError(f"pretrained weights file not found: {p}")
        try:
            sd = torch.load(p, map_location="cpu", weights_only=True)
        except Exception as e:  # torch raises several types for a corrupt file
            raise ModelError(f"cannot read weights file {p}: {e}") from e
        if isinstance(sd, dict) and "state_dict" in sd and isinstance(sd["state_dict"], dict):
            sd = sd["state_dict"]
        if not isinstance(sd, dict):
            raise ModelError(f"{p}: expected a state_dict")
        sd = {k.removeprefix("module."): v for k, v in sd.items()}
        feats = {k.removeprefix("features."): v for k, v in sd.items() if k.startswith("features.")}
        if not feats:
            feats = sd  # a features-only state_dict
        try:
            net.features.load_state_dict(feats, strict=True)
        except RuntimeError as e:
            raise ModelError(f"{p} does not match MobileNetV2 width {width_mult}: {e}") from e
    return net.features


def _conv_bn_relu(cin: int, cout: int, k: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, k, padding=k // 2, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class Trunk(nn.Module):
    """MobileNetV2 features followed by the extra conv layers (1x1 reduction, then 3x3 convs)."""

    def __init__(self, cfg: Config) -> None:
        super().__init__()
        m = cfg.model
        self.backbone = mobilenet_v2_features(m.width_mult, m.pretrained_path)
        c = self.backbone[-1][0].out_channels
        layers = []
        for i, cout in enumerate(m.extra_conv_channels):
            layers.append(_conv_bn_relu(c, cout, 1 if i == 0 else 3))
            c = cout
        self.extra = nn.Sequential(*layers)
        self.out_channels = c
        with torch.no_grad():
            was = self.training
            self.eval()
            y = self.forward(torch.zeros(1, 3, cfg.data.height_px, cfg.data.width_px))
            self.train(was)
        self.out_hw = (int(y.shape[2]), int(y.shape[3]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.extra(self.backbone(x))


def context_dim(cfg: Config) -> int:
    """Width of the context input (``model.context``): 0 for none, 1 for turn_memory, 3 for
    turn_memory+body_velocity."""
    return CONTEXT_WIDTHS[cfg.model.context]


def _with_context(flat: torch.Tensor, ctx: torch.Tensor | None, dim: int, gain: float) -> torch.Tensor:
    if dim == 0:
        return flat
    if ctx is None:
        ctx = flat.new_zeros(flat.shape[0], dim)
    ctx = ctx.to(flat.dtype).reshape(flat.shape[0], -1)[:, :dim]
    return torch.cat([flat, gain * ctx], dim=1)


def _head(fin: int, hidden: int, out: int, dropout: float, squash: nn.Module) -> nn.Sequential:
    return nn.Sequential(nn.Linear(fin, hidden), nn.ReLU(inplace=True), nn.Dropout(dropout),
                         nn.Linear(hidden, out), squash)


class GrilNet(nn.Module):
    """GRIL (with gaze head) / BC and BC+CGL (``with_gaze=False``)."""

    def __init__(self, cfg: Config, with_gaze: bool) -> None:
        super().__init__()
        self.norm = Normalize()
        self.trunk = Trunk(cfg)
        h, w = self.trunk.out_hw
        fin = self.trunk.out_channels * h * w
        m = cfg.model
        self.ctx_dim = context_dim(cfg)
        self.ctx_gain = float(cfg.model.context_gain)
        self.action_head = _head(fin + self.ctx_dim, m.head_hidden, 4, m.dropout, nn.Tanh())
        self.gaze_head = _head(fin, m.head_hidden, 2, m.dropout, nn.Sigmoid()) if with_gaze else None
        # Training-only auxiliary head (loss.clearance_lambda > 0): the clearance profile ahead as a
        # fraction of the probe range. Not part of the exported contract.
        rays = len(clearance_columns(cfg.loss.clearance_half_deg)) if cfg.loss.clearance_lambda > 0 else 0
        self.clearance_head = _head(fin, m.head_hidden, rays, m.dropout, nn.Sigmoid()) if rays else None

    def forward(self, x01: torch.Tensor, ctx: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """``ctx``: [b, context_dim] (None = zeros); it feeds the action head only, the gaze head
        sees the image alone."""
        f = self.trunk(self.norm(x01))
        flat = torch.flatten(f, 1)
        out = {"action": self.action_head(_with_context(flat, ctx, self.ctx_dim, self.ctx_gain)), "features": f}
        if self.gaze_head is not None:
            out["gaze"] = self.gaze_head(flat)
        if self.clearance_head is not None:
            out["clearance"] = self.clearance_head(flat)
        return out


class AgilGazeNet(nn.Module):
    """AGIL gaze network: trunk, then two stride-2 transposed convs to a heatmap at 4x the trunk's
    resolution, log-softmax over space."""

    def __init__(self, cfg: Config) -> None:
        super().__init__()
        self.norm = Normalize()
        self.trunk = Trunk(cfg)
        c = self.trunk.out_channels
        self.up = nn.Sequential(
            nn.ConvTranspose2d(c, 32, 4, stride=2, padding=1, bias=False), nn.BatchNorm2d(32), nn.ReLU(inplace=True),
            nn.ConvTranspose2d(32, 16, 4, stride=2, padding=1, bias=False), nn.BatchNorm2d(16), nn.ReLU(inplace=True),
            nn.Conv2d(16, 1, 3, padding=1),
        )
        h, w = self.trunk.out_hw
        self.map_hw = (4 * h, 4 * w)

    def forward(self, x01: torch.Tensor) -> torch.Tensor:
        logits = self.up(self.trunk(self.norm(x01)))[:, 0]
        b, h, w = logits.shape
        return F.log_softmax(logits.reshape(b, h * w), dim=1).reshape(b, h, w)


class AgilPolicy(nn.Module):
    """AGIL policy: one stream on the image, one on the image masked by the gaze heatmap; the two
    streams' features are averaged and fed to a regression head."""

    def __init__(self, cfg: Config) -> None:
        super().__init__()
        self.norm = Normalize()
        self.raw = Trunk(cfg)
        self.masked = Trunk(cfg)
        h, w = self.raw.out_hw
        fin = self.raw.out_channels * h * w
        m = cfg.model
        self.ctx_dim = context_dim(cfg)
        self.ctx_gain = float(cfg.model.context_gain)
        self.action_head = _head(fin + self.ctx_dim, m.head_hidden, 4, m.dropout, nn.Tanh())

    def forward(self, x01: torch.Tensor, log_map: torch.Tensor, ctx: torch.Tensor | None = None) -> torch.Tensor:
        heat = log_map.exp()
        heat = heat / heat.flatten(1).amax(dim=1).clamp(min=1e-12).view(-1, 1, 1)
        mask = F.interpolate(heat.unsqueeze(1), size=x01.shape[2:], mode="bilinear", align_corners=False)
        f = 0.5 * (self.raw(self.norm(x01)) + self.masked(self.norm(x01 * mask)))
        return self.action_head(_with_context(torch.flatten(f, 1), ctx, self.ctx_dim, self.ctx_gain))


class AgilNet(nn.Module):
    """The exported AGIL model: gaze network + policy; gaze = expected coordinate of the heatmap."""

    def __init__(self, cfg: Config) -> None:
        super().__init__()
        self.gaze_net = AgilGazeNet(cfg)
        self.policy = AgilPolicy(cfg)

    def forward(self, x01: torch.Tensor, ctx: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        log_map = self.gaze_net(x01)
        return {"action": self.policy(x01, log_map, ctx), "gaze": expected_coordinate(log_map), "log_map": log_map}


def build_model(method: str, cfg: Config) -> nn.Module:
    if method == "gril":
        return GrilNet(cfg, with_gaze=True)
    if method in ("bc", "cgl"):
        return GrilNet(cfg, with_gaze=False)
    if method == "agil":
        return AgilNet(cfg)
    raise ModelError(f"unknown method {method!r}; expected gril, bc, agil or cgl")


def has_gaze_output(method: str) -> bool:
    return method in ("gril", "agil")
