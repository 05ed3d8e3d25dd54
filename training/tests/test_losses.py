"""Losses on hand-made tensors."""

import math

import pytest
import torch

from gril_train.losses import (activation_log_map, coverage_gaze_loss, expected_coordinate, gaze_heatmap,
                               kl_heatmap, masked_gaze_mse, weighted_action_mse)

W = torch.tensor([0.1, 0.1, 0.7, 0.1])


def test_weighted_action_mse_by_hand():
    pred = torch.tensor([[1.0, 0.0, 0.5, 0.0], [0.0, 0.0, 0.0, 0.0]])
    target = torch.tensor([[0.0, 0.0, 0.0, 0.0], [0.0, 2.0, 0.0, 1.0]])
    # sample 1: 0.1*1 + 0.7*0.25 = 0.275; sample 2: 0.1*4 + 0.1*1 = 0.5
    assert weighted_action_mse(pred, target, W).item() == pytest.approx((0.275 + 0.5) / 2)
    # yaw errors cost 7x roll errors
    e = torch.zeros(1, 4)
    r = weighted_action_mse(torch.tensor([[0.3, 0, 0, 0]]), e, W)
    y = weighted_action_mse(torch.tensor([[0, 0, 0.3, 0]]), e, W)
    assert y.item() == pytest.approx(7 * r.item())


def test_gaze_mse_masks_invalid_samples():
    pred = torch.tensor([[0.5, 0.5], [0.0, 0.0], [0.2, 0.2]])
    target = torch.tensor([[0.7, 0.5], [0.0, 0.0], [1.0, 1.0]])
    valid = torch.tensor([True, True, False])
    assert masked_gaze_mse(pred, target, valid).item() == pytest.approx(0.04 / 2)
    assert masked_gaze_mse(pred, target, torch.zeros(3, dtype=torch.bool)).item() == 0.0


def test_heatmap_normalized_peaked_and_zero_outside_kernel():
    g = torch.tensor([[14.5 / 56, 42.5 / 56], [0.5, 0.5], [math.nan, math.nan]])
    hm = gaze_heatmap(g, 56, 56, kernel_px=10.0)
    assert hm.shape == (3, 56, 56)
    assert hm[0].sum().item() == pytest.approx(1.0, abs=1e-5)
    iy, ix = divmod(int(hm[0].argmax()), 56)
    assert (ix, iy) == (14, 42)
    # support: 10 px at 224 = 2.5 cells of a 56-wide map around the gaze point
    ys, xs = torch.nonzero(hm[0] > 0, as_tuple=True)
    assert xs.min() >= 14 - 2 and xs.max() <= 14 + 2 and ys.min() >= 42 - 2 and ys.max() <= 42 + 2
    assert hm[2].abs().sum().item() == 0.0
    # a coarse map (4x4) puts all the mass in the cell that holds the point
    c = gaze_heatmap(torch.tensor([[0.6, 0.1]]), 4, 4)
    assert c[0, 0, 2].item() == pytest.approx(1.0, abs=1e-6)


def test_kl_zero_for_match_positive_otherwise_and_by_hand():
    t = torch.tensor([[[0.5, 0.5], [0.0, 0.0]]])
    valid = torch.tensor([True])
    assert kl_heatmap(t, torch.log(t.clamp(min=1e-12)), valid).item() == pytest.approx(0.0, abs=1e-6)
    q = torch.tensor([[[0.25, 0.25], [0.25, 0.25]]])
    # KL = sum 0.5 * log(0.5 / 0.25) over the two looked-at cells = log 2
    assert kl_heatmap(t, q.log(), valid).item() == pytest.approx(math.log(2.0), rel=1e-5)
    assert kl_heatmap(t, q.log(), torch.tensor([False])).item() == 0.0


def test_cgl_coverage_sums_only_where_the_human_looked():
    t = gaze_heatmap(torch.tensor([[0.1, 0.1]]), 4, 4)  # all mass in cell (0, 0)
    valid = torch.tensor([True])
    lp = torch.log_softmax(torch.randn(1, 16), dim=1).reshape(1, 4, 4)
    base = kl_heatmap(t, lp, valid)
    # changing the map's values where the human did not look leaves the loss unchanged
    lp2 = lp.clone()
    lp2[0, 2:, 2:] = -50.0
    lp2[0, 1, 3] = 3.0
    assert kl_heatmap(t, lp2, valid).item() == pytest.approx(base.item(), rel=1e-6)
    # activations covering the gaze cell give a lower coverage loss than activations elsewhere
    on = torch.zeros(1, 8, 4, 4)
    on[:, :, 0, 0] = 5.0
    off = torch.zeros(1, 8, 4, 4)
    off[:, :, 3, 3] = 5.0
    g = torch.tensor([[0.1, 0.1]])
    l_on, l_off = coverage_gaze_loss(on, g, valid), coverage_gaze_loss(off, g, valid)
    assert l_on.item() < l_off.item()
    # with everything on the gaze cell the loss goes to 0
    assert coverage_gaze_loss(on * 10, g, valid).item() == pytest.approx(0.0, abs=1e-4)
    # invalid gaze contributes nothing (and keeps a graph for backward)
    z = coverage_gaze_loss(off.requires_grad_(), g, torch.tensor([False]))
    assert z.item() == 0.0
    z.backward()


def test_activation_map_is_a_spatial_distribution_and_expected_coordinate():
    f = torch.randn(2, 5, 3, 4)
    lm = activation_log_map(f)
    assert torch.allclose(lm.exp().sum(dim=(1, 2)), torch.ones(2), atol=1e-6)
    p = torch.full((1, 2, 4), 1e-9)
    p[0, 1, 3] = 1.0
    xy = expected_coordinate(torch.log(p / p.sum()))
    assert xy[0, 0].item() == pytest.approx(0.875, abs=1e-6) and xy[0, 1].item() == pytest.approx(0.75, abs=1e-6)
