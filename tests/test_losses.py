"""Each loss against a value computed by hand on a tiny case."""
import math

import pytest
import torch

from fastev.losses import event_loss, geometry_loss, gradient_loss, log_intensity, opacity_threshold


def test_log_intensity_matches_formula():
    I = torch.tensor([0.0, 0.5, 1.0])
    expect = [math.log(0.1), math.log(0.5 ** 2.2 + 0.1), math.log(1.1)]
    torch.testing.assert_close(log_intensity(I, 2.2, 0.1), torch.tensor(expect))


def test_event_loss_hand_value():
    L0 = torch.tensor([0.0, 1.0])
    L1 = torch.tensor([0.5, 0.5])
    target = torch.tensor([0.25, -0.25])
    # diffs 0.5, -0.5 against 0.25, -0.25 -> errors 0.25, -0.25 -> mse 0.0625
    assert float(event_loss(L0, L1, target)) == pytest.approx(0.0625)


def test_gradient_loss_hand_value():
    # one 2x2 patch of log intensity [[0, 1], [2, 4]]: gx rows = [1, 1], [2, 2]; gy cols = [2, 3], [2, 3]
    L = torch.tensor([[[0.0, 1.0], [2.0, 4.0]]])
    flow = torch.zeros(1, 2, 2, 2)
    flow[..., 0] = 1.0  # one pixel to the right over the window
    flow[..., 1] = 0.5
    target = torch.zeros(1, 2, 2)
    # pred = -(gx * 1 + gy * 0.5) = -[[1 + 1, 1 + 1.5], [2 + 1, 2 + 1.5]] = -[[2, 2.5], [3, 3.5]]
    expect = (2 + 2.5 + 3 + 3.5) / 4
    assert float(gradient_loss(L, flow, target)) == pytest.approx(expect)
    valid = torch.tensor([False])
    assert float(gradient_loss(L, flow, target, valid)) == 0.0


def test_gradient_loss_counts_only_pixels_within_the_displacement_cap():
    L = torch.tensor([[[0.0, 1.0], [2.0, 4.0]]])        # gx = [[1, 1], [2, 2]], gy = [[2, 3], [2, 3]]
    flow = torch.zeros(1, 2, 2, 2)
    flow[0, :, :, 0] = torch.tensor([[1.0, 6.0], [1.0, 6.0]])   # the right column moves 6 px
    target = torch.zeros(1, 2, 2)
    # left column: pred = -(1 * 1), -(2 * 1); the right column (|d| = 6 > 4) is left out
    assert float(gradient_loss(L, flow, target, max_flow_px=4.0)) == pytest.approx((1 + 2) / 2)
    assert float(gradient_loss(L, flow, target)) == pytest.approx((1 + 6 + 2 + 12) / 4)
    zero = gradient_loss(L, flow, target, max_flow_px=0.5)  # nothing left: zero, still differentiable
    assert float(zero) == 0.0 and zero.requires_grad is L.requires_grad


def test_gradient_loss_lower_bound_drops_small_displacements():
    L = torch.tensor([[[0.0, 1.0], [2.0, 4.0]]])        # gx = [[1, 1], [2, 2]]
    flow = torch.zeros(1, 2, 2, 2)
    flow[0, :, :, 0] = torch.tensor([[0.5, 3.0], [0.5, 3.0]])   # the left column moves 0.5 px
    target = torch.zeros(1, 2, 2)
    # right column only: pred = -(1 * 3), -(2 * 3)
    assert float(gradient_loss(L, flow, target, max_flow_px=4.0, min_flow_px=1.0)) == pytest.approx((3 + 6) / 2)
    assert float(gradient_loss(L, flow, target, min_flow_px=0.5)) == pytest.approx((0.5 + 3 + 1 + 6) / 4)


def test_gradient_loss_is_zero_for_consistent_motion():
    # a linear ramp L = 0.3 x moved by d = 2 px to the right: dL = -0.3 * 2 everywhere
    x = torch.arange(2.0)
    L = (0.3 * x).expand(2, 2)[None]
    flow = torch.zeros(1, 2, 2, 2)
    flow[..., 0] = 2.0
    target = torch.full((1, 2, 2), -0.6)
    assert float(gradient_loss(L, flow, target)) == pytest.approx(0.0, abs=1e-6)


def test_geometry_loss_hand_value_and_gate():
    flow = torch.tensor([1.0, 2.0, 4.0])
    depth = torch.tensor([4.0, 2.0, 1.0])
    opacity = torch.tensor([1.0, 1.0, 1.0])
    # |F|/max = [0.25, 0.5, 1]; Dmin/D = [0.25, 0.5, 1] -> 0
    assert float(geometry_loss(flow, depth, opacity, 0.5)) == pytest.approx(0.0)
    depth2 = torch.tensor([2.0, 2.0, 1.0])  # Dmin/D = [0.5, 0.5, 1] -> |0.25 - 0.5| / 3
    assert float(geometry_loss(flow, depth2, opacity, 0.5)) == pytest.approx(0.25 / 3)
    # the gate drops the low-opacity ray: only rays 1 and 2 remain: [0.5, 1] vs [0.5, 1] -> 0
    assert float(geometry_loss(flow, depth2, torch.tensor([0.1, 1.0, 1.0]), 0.5)) == pytest.approx(0.0)


def test_opacity_threshold_ramps():
    assert opacity_threshold(0, 0.25, 100) == 0.0
    assert opacity_threshold(50, 0.25, 100) == pytest.approx(0.125)
    assert opacity_threshold(500, 0.25, 100) == pytest.approx(0.25)
    assert opacity_threshold(3, 0.25, 0) == 0.25


def test_gradient_loss_backpropagates_to_the_render():
    L = torch.rand(3, 2, 2, requires_grad=True)
    flow = torch.randn(3, 2, 2, 2)
    gradient_loss(L, flow, torch.zeros(3, 2, 2)).backward()
    assert L.grad is not None and torch.isfinite(L.grad).all() and L.grad.abs().sum() > 0
