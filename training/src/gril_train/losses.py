"""Loss functions of GRIL and the baselines, plus the gaze heatmap they share.

All losses take a boolean gaze mask; samples with invalid gaze contribute nothing to gaze terms
(and the gaze term is 0 for a batch without any valid gaze).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

REFERENCE_WIDTH_PX = 224.0


def weighted_action_mse(pred: torch.Tensor, target: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Appendix B weighted BC loss: mean over samples of sum_i w_i * (pred_i - target_i)^2."""
    return ((pred - target) ** 2 * weights).sum(dim=1).mean()


def masked_gaze_mse(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """GRIL gaze loss: mean over valid samples of ||pred - target||^2 (0 if none are valid)."""
    n = valid.sum()
    if n == 0:
        return pred.sum() * 0.0
    diff = (pred[valid] - target[valid]) ** 2
    return diff.sum() / n


def gaussian_sigma_for_kernel(kernel_px: float) -> float:
    """Standard deviation that a k-tap Gaussian kernel uses (OpenCV's getGaussianKernel rule)."""
    return 0.3 * ((kernel_px - 1.0) * 0.5 - 1.0) + 0.8


def gaze_heatmap(gaze: torch.Tensor, height: int, width: int, kernel_px: float = 10.0) -> torch.Tensor:
    """Normalized gaze heatmaps [b, height, width] for gaze points [b, 2] (x col, y row in [0, 1]).

    The heatmap is a Gaussian kernel of ``kernel_px`` taps, measured in pixels of a 224-pixel
    image, centred on the gaze point: its mass is integrated exactly over each cell of the map
    (so a coarse map still gets the right distribution), truncated to the kernel's support
    (|dx|, |dy| <= kernel/2; cells outside are exactly 0 = "where the human did not look") and
    normalized to sum 1. Rows with NaN gaze give an all-zero map.
    """
    b = gaze.shape[0]
    dev = gaze.device
    sigma = gaussian_sigma_for_kernel(kernel_px) / REFERENCE_WIDTH_PX
    half = 0.5 * kernel_px / REFERENCE_WIDTH_PX

    def axis_mass(c: torch.Tensor, n: int) -> torch.Tensor:
        edges = torch.linspace(0.0, 1.0, n + 1, device=dev, dtype=torch.float32)
        lo = torch.maximum(edges[:-1].unsqueeze(0), (c - half).unsqueeze(1))
        hi = torch.minimum(edges[1:].unsqueeze(0), (c + half).unsqueeze(1))
        hi = torch.maximum(hi, lo)
        cdf = lambda v: 0.5 * (1.0 + torch.erf((v - c.unsqueeze(1)) / (sigma * math.sqrt(2.0))))
        m = cdf(hi) - cdf(lo)
        # A support narrower than one cell but inside it still has all its mass there.
        return torch.clamp(m, min=0.0)

    g = torch.nan_to_num(gaze.float(), nan=-10.0)
    mx = axis_mass(g[:, 0], width)  # [b, w]
    my = axis_mass(g[:, 1], height)  # [b, h]
    hm = my.unsqueeze(2) * mx.unsqueeze(1)  # [b, h, w]
    total = hm.sum(dim=(1, 2), keepdim=True)
    return torch.where(total > 0, hm / total.clamp(min=1e-30), torch.zeros_like(hm)).reshape(b, height, width)


def kl_heatmap(target: torch.Tensor, log_pred: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """KL(target || pred) per sample, mean over valid samples.

    ``target`` [b, h, w] sums to 1 per sample; ``log_pred`` [b, h, w] are log-probabilities
    (log-softmax over space). Cells where target == 0 contribute 0 (0 log 0 = 0), so the sum runs
    only where the human looked.
    """
    n = valid.sum()
    if n == 0:
        return log_pred.sum() * 0.0
    t = target[valid]
    lp = log_pred[valid]
    looked = t > 0
    t_safe = torch.where(looked, t, torch.ones_like(t))
    terms = torch.where(looked, t * (torch.log(t_safe) - lp), torch.zeros_like(t))
    return terms.flatten(1).sum(dim=1).mean()


def activation_log_map(features: torch.Tensor) -> torch.Tensor:
    """Saran et al.'s CGL map: last conv activations [b, c, h, w] -> channel mean -> log-softmax over space."""
    m = features.mean(dim=1)
    b, h, w = m.shape
    return F.log_softmax(m.reshape(b, h * w), dim=1).reshape(b, h, w)


def coverage_gaze_loss(features: torch.Tensor, gaze: torch.Tensor, valid: torch.Tensor,
                       kernel_px: float = 10.0) -> torch.Tensor:
    """Coverage-based gaze loss (CGL): KL(gaze heatmap || activation map), summed where the human looked."""
    _, _, h, w = features.shape
    target = gaze_heatmap(gaze, h, w, kernel_px)
    return kl_heatmap(target, activation_log_map(features), valid)


def expected_coordinate(log_map: torch.Tensor) -> torch.Tensor:
    """Expected (x, y) in [0, 1] of a spatial distribution given as log-probabilities [b, h, w]."""
    p = log_map.exp()
    _, h, w = p.shape
    xs = (torch.arange(w, dtype=p.dtype, device=p.device) + 0.5) / w
    ys = (torch.arange(h, dtype=p.dtype, device=p.device) + 0.5) / h
    ex = (p.sum(dim=1) * xs).sum(dim=1)
    ey = (p.sum(dim=2) * ys).sum(dim=1)
    return torch.stack([ex, ey], dim=1)
