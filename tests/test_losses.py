"""Each loss against a value computed by hand on a tiny case."""

import math

import numpy as np
import pytest
import torch

from fastev.losses import (
    event_loss,
    event_target,
    geometry_loss,
    gradient_loss,
    log_intensity,
    opacity_threshold,
    pixel_offsets,
    threshold_offset_penalty,
)
from fastev_kernels.patch_grad import _patch_gradient_reference


def test_log_intensity_matches_formula():
    I = torch.tensor([0.0, 0.5, 1.0])
    expect = [math.log(0.1), math.log(0.5**2.2 + 0.1), math.log(1.1)]
    torch.testing.assert_close(log_intensity(I, 2.2, 0.1), torch.tensor(expect))


def test_event_loss_hand_value():
    L0 = torch.tensor([0.0, 1.0])
    L1 = torch.tensor([0.5, 0.5])
    target = torch.tensor([0.25, -0.25])
    # diffs 0.5, -0.5 against 0.25, -0.25 -> errors 0.25, -0.25 -> mse 0.0625
    assert float(event_loss(L0, L1, target)) == pytest.approx(0.0625)


def test_event_target_uses_one_threshold_or_each_pixels_by_polarity():
    counts = torch.tensor([2.0, -3.0, 0.0, 1.0])
    log_c = torch.tensor(math.log(0.25))
    torch.testing.assert_close(event_target(counts, log_c), torch.tensor([0.5, -0.75, 0.0, 0.25]))
    offsets = torch.zeros(2, 2, 3)
    offsets[0, 0, 1] = math.log(2.0)  # C+ of pixel (0, 1) doubled
    offsets[1, 1, 2] = math.log(0.5)  # C- of pixel (1, 2) halved
    offsets[1, 0, 1] = 5.0  # C- of (0, 1): unused by a positive window there
    y, x = torch.tensor([0, 1, 1, 0]), torch.tensor([1, 2, 0, 0])
    # pixel (0, 1): +2 at C+ 0.5 = 1.0; (1, 2): -3 at C- 0.125 = -0.375; no net polarity: 0; (0, 0): 0.25
    picked = pixel_offsets(counts, offsets, y, x)
    torch.testing.assert_close(picked, torch.tensor([math.log(2.0), math.log(0.5), 0.0, 0.0]))
    torch.testing.assert_close(event_target(counts, log_c, picked), torch.tensor([1.0, -0.375, 0.0, 0.25]))


def test_threshold_offset_penalty_hand_value_and_gradient():
    offsets = torch.zeros(2, 1, 3, requires_grad=True)
    with torch.no_grad():
        offsets[0, 0, 0], offsets[1, 0, 1], offsets[0, 0, 2] = 0.2, -0.4, 9.0  # (0, 2): what a zero count picks
    counts = torch.tensor([1.0, -2.0, 0.0])  # the third pixel has no net polarity: not counted
    y, x = torch.zeros(3, dtype=torch.long), torch.tensor([0, 1, 2])
    pen = threshold_offset_penalty(counts, pixel_offsets(counts, offsets, y, x))
    assert float(pen) == pytest.approx((0.2**2 + 0.4**2) / 2)
    pen.backward()
    expect = torch.zeros(2, 1, 3)
    expect[0, 0, 0], expect[1, 0, 1] = 0.2, -0.4  # d/do of mean(o^2) over two entries = o
    torch.testing.assert_close(offsets.grad, expect)
    assert float(threshold_offset_penalty(torch.zeros(3), pixel_offsets(torch.zeros(3), offsets, y, x))) == 0.0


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
    L = torch.tensor([[[0.0, 1.0], [2.0, 4.0]]])  # gx = [[1, 1], [2, 2]], gy = [[2, 3], [2, 3]]
    flow = torch.zeros(1, 2, 2, 2)
    flow[0, :, :, 0] = torch.tensor([[1.0, 6.0], [1.0, 6.0]])  # the right column moves 6 px
    target = torch.zeros(1, 2, 2)
    # left column: pred = -(1 * 1), -(2 * 1); the right column (|d| = 6 > 4) is left out
    assert float(gradient_loss(L, flow, target, max_flow_px=4.0)) == pytest.approx((1 + 2) / 2)
    assert float(gradient_loss(L, flow, target)) == pytest.approx((1 + 6 + 2 + 12) / 4)
    L = L.clone().requires_grad_(True)
    zero = gradient_loss(L, flow, target, max_flow_px=0.5)  # nothing left: zero, still differentiable
    assert float(zero) == 0.0 and zero.requires_grad
    zero.backward()
    assert L.grad is not None and (L.grad == 0).all()


def test_gradient_loss_lower_bound_drops_small_displacements():
    L = torch.tensor([[[0.0, 1.0], [2.0, 4.0]]])  # gx = [[1, 1], [2, 2]]
    flow = torch.zeros(1, 2, 2, 2)
    flow[0, :, :, 0] = torch.tensor([[0.5, 3.0], [0.5, 3.0]])  # the left column moves 0.5 px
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


def test_geometry_loss_normalises_each_window_on_its_own():
    # two windows of one scene, the second twice as long: its displacements are twice as large
    flow = torch.tensor([1.0, 2.0, 4.0, 2.0, 4.0, 8.0])
    depth = torch.tensor([4.0, 2.0, 1.0, 4.0, 2.0, 1.0])
    opacity = torch.ones(6)
    windows = torch.tensor([0, 0, 0, 1, 1, 1])
    assert float(geometry_loss(flow, depth, opacity, 0.5, windows)) == pytest.approx(0.0)
    # pooled, the short window's rays would be asked to be twice as far: |F|/max = [1/8, 1/4, 1/2] vs [1/4, 1/2, 1]
    assert float(geometry_loss(flow, depth, opacity, 0.5)) == pytest.approx((1 / 8 + 1 / 4 + 1 / 2) / 6)
    # per window against hand values: window 1 with depth [2, 2, 1] -> |0.25 - 0.5| over its 3 rays;
    # a window with a single kept ray (id 7) adds nothing
    depth2 = torch.tensor([4.0, 2.0, 1.0, 2.0, 2.0, 1.0, 3.0])
    got = geometry_loss(
        torch.cat([flow, torch.tensor([5.0])]), depth2, torch.ones(7), 0.5, torch.tensor([0, 0, 0, 1, 1, 1, 7])
    )
    assert float(got) == pytest.approx(0.25 / 6)
    lone = geometry_loss(torch.tensor([1.0, 2.0]), torch.tensor([1.0, 2.0]), torch.ones(2), 0.5, torch.tensor([0, 1]))
    assert float(lone) == 0.0


def _pose(R, c):
    P = torch.eye(4, dtype=torch.float64)
    P[:3, :3], P[:3, 3] = R, torch.as_tensor(c, dtype=torch.float64)
    return P


def _project(X, fx, fy):  # camera-frame points [N, 3] -> pixels relative to the principal point
    return torch.stack([fx * X[:, 0] / X[:, 2], fy * X[:, 1] / X[:, 2]], dim=-1)


def test_flow_inverse_distance_recovers_distances_and_ignores_rotation():
    from fastev.losses import flow_inverse_distance

    g = torch.Generator().manual_seed(0)
    n, fx, fy = 200, 300.0, 280.0
    dirs = torch.nn.functional.normalize(
        torch.cat(
            [(torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5) * 0.6, torch.ones(n, 1, dtype=torch.float64)],
            dim=1,
        ),
        dim=1,
    )
    rho = 2.0 + 3.0 * torch.rand(n, generator=g, dtype=torch.float64)  # distances along the rays, metres
    X0 = rho[:, None] * dirs  # start camera = world frame
    a = 0.02  # a small turn about y, and a sideways step
    R1 = torch.tensor([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]], dtype=torch.float64)
    c1 = torch.tensor([0.01, -0.004, 0.002], dtype=torch.float64)
    X1 = (X0 - c1) @ R1  # R1^T (X - c1), row-wise
    flow = _project(X1, fx, fy) - _project(X0, fx, fy)
    p0 = _pose(torch.eye(3, dtype=torch.float64), [0, 0, 0]).expand(n, 4, 4)
    p1 = _pose(R1, c1).expand(n, 4, 4)
    s = flow_inverse_distance(flow, dirs, p0, p1, fx, fy)
    # one scale per window: s is 1 / rho up to a constant factor (first order in the step: within 1 %)
    ratio = s * rho
    assert float(ratio.std() / ratio.mean()) < 0.01
    # the same turn without the step: no translation, nothing said about depth (|g| = 0 -> NaN)
    pure = flow_inverse_distance(
        _project(X0 @ R1, fx, fy) - _project(X0, fx, fy), dirs, p0, _pose(R1, [0, 0, 0]).expand(n, 4, 4), fx, fy
    )
    assert bool(torch.isnan(pure).all())
    # the paper's |F| under a turn plus step is far from proportional to 1 / rho
    raw = flow.norm(dim=-1) * rho
    assert float(raw.std() / raw.mean()) > 0.1


def test_opacity_threshold_ramps():
    assert opacity_threshold(0, 0.25, 100) == 0.0
    assert opacity_threshold(50, 0.25, 100) == pytest.approx(0.125)
    assert opacity_threshold(500, 0.25, 100) == pytest.approx(0.25)
    assert opacity_threshold(3, 0.25, 0) == 0.25


def test_gradient_loss_backpropagates_to_the_render():
    """The loss's gradient through the Taichi patch gradient equals the one through its torch reference."""
    gen = torch.Generator().manual_seed(0)
    L0 = torch.rand(3, 4, 4, generator=gen)
    flow = torch.randn(3, 4, 4, 2, generator=gen)
    target = torch.randn(3, 4, 4, generator=gen)
    L = L0.clone().requires_grad_(True)
    gradient_loss(L, flow, target, max_flow_px=2.0).backward()
    R = L0.clone().requires_grad_(True)
    gx, gy = _patch_gradient_reference(R.unsqueeze(-1))
    err = (-(gx[..., 0] * flow[..., 0] + gy[..., 0] * flow[..., 1]) - target).abs()
    err[flow.norm(dim=-1) <= 2.0].mean().backward()
    assert L.grad.abs().sum() > 0
    torch.testing.assert_close(L.grad, R.grad)


def _geometry_loss_by_indexing(flow, depth, opacity, threshold, windows, rays):
    """The geometry loss as first written: the rays indexed out, the windows found with unique."""
    flow, depth, opacity, windows = flow[rays], depth[rays], opacity[rays], windows[rays]
    keep = (opacity >= threshold) & (flow > 0) & (depth > 1e-6)
    if not keep.any():
        return depth.sum() * 0.0
    _, wid = torch.unique(windows[keep], return_inverse=True)
    count = torch.bincount(wid)
    if int((count >= 2).sum()) == 0:
        return depth.sum() * 0.0
    f, d = flow[keep], depth[keep]
    f_max = torch.zeros(len(count)).scatter_reduce(0, wid, f, "amax", include_self=False)
    d_min = torch.zeros(len(count)).scatter_reduce(0, wid, d.detach(), "amin", include_self=False)
    err = (f / f_max[wid] - d_min[wid] / d).abs()
    return err[count[wid] >= 2].mean()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_geometry_loss_with_a_ray_mask_equals_indexing_the_rays_value_and_gradient(seed):
    g = torch.Generator().manual_seed(seed)
    R = 64
    flow = torch.rand(R, generator=g) * 3 - 0.5  # some <= 0: left out
    flow[torch.rand(R, generator=g) < 0.1] = float("nan")  # the prior's invalid rays
    opacity = torch.rand(R, generator=g)
    windows = torch.randint(0, 5, (R,), generator=g) * 3  # sparse window ids, as a scene's
    rays = torch.rand(R, generator=g) < 0.7
    base = torch.rand(R, generator=g) + 0.2
    d_mask = base.clone().requires_grad_(True)
    d_index = base.clone().requires_grad_(True)
    got = geometry_loss(flow, d_mask, opacity, 0.3, windows, n_windows=15, rays=rays)
    want = _geometry_loss_by_indexing(flow, d_index, opacity, 0.3, windows, rays)
    got.backward()
    want.backward()
    assert float(got) == pytest.approx(float(want), rel=1e-6) and float(got) > 0
    assert torch.allclose(d_mask.grad, d_index.grad, atol=1e-7)
    assert torch.isfinite(d_mask.grad).all()
    # without n_windows (windows found on the host) the same value
    assert float(geometry_loss(flow, base, opacity, 0.3, windows, rays=rays)) == pytest.approx(float(want), rel=1e-6)


def test_geometry_loss_with_no_ray_left_is_zero_with_a_zero_gradient():
    depth = torch.ones(4, requires_grad=True)
    got = geometry_loss(
        torch.ones(4), depth, torch.ones(4), 0.5, torch.zeros(4, dtype=torch.long), 1, torch.zeros(4, dtype=torch.bool)
    )
    got.backward()
    assert float(got) == 0.0 and torch.equal(depth.grad, torch.zeros(4))


def test_the_losses_wait_for_no_device_value():
    """The gradient and geometry losses of a step read nothing on the host (each read stalls a GPU step)."""
    from fastev_kernels import testing

    g = torch.Generator().manual_seed(0)
    P, n = 6, 4
    with testing.count_host_syncs() as syncs:
        gradient_loss(
            torch.rand(P, n, n, generator=g),
            torch.rand(P, n, n, 2, generator=g) * 3,
            torch.rand(P, n, n, generator=g),
            torch.ones(P, dtype=torch.bool),
            2.0,
            0.5,
        )
        geometry_loss(
            torch.rand(P * n, generator=g),
            torch.rand(P * n, generator=g) + 0.1,
            torch.rand(P * n, generator=g),
            0.2,
            torch.zeros(P * n, dtype=torch.long),
            1,
            torch.rand(P * n, generator=g) < 0.5,
        )
    assert sum(syncs.values()) == 0, dict(syncs)


def test_masked_mean_equals_the_indexed_mean_and_is_zero_when_nothing_is_kept():
    from fastev.losses import masked_mean

    v = torch.tensor([1.0, float("nan"), 3.0, 5.0], requires_grad=True)
    keep = torch.tensor([True, False, True, False])
    m = masked_mean(v, keep)
    m.backward()
    assert float(m) == 2.0 and v.grad.tolist() == [0.5, 0.0, 0.5, 0.0]
    assert float(masked_mean(v, torch.zeros(4, dtype=torch.bool))) == 0.0


def _gradient_loss_as_first_written(L, flow, target, valid, max_flow_px, min_flow_px, lower_bound):
    """The gradient loss before its launches were cut: -(grad L . v) - target, masks from a tensor of ones."""
    from fastev_kernels.patch_grad import patch_gradient

    gx, gy = (g[..., 0] for g in patch_gradient(L.unsqueeze(-1).contiguous()))
    pred = -(gx * flow[..., 0] + gy * flow[..., 1])
    err = (pred - target).abs()
    if lower_bound is not None:
        err = torch.where(lower_bound & ((pred - target) * target > 0), 0.0, err)
    keep = torch.ones_like(err, dtype=torch.bool)
    if valid is not None:
        keep &= valid[:, None, None]
    if max_flow_px is not None:
        keep &= flow.norm(dim=-1) <= max_flow_px
    if min_flow_px > 0:
        keep &= flow.norm(dim=-1) >= min_flow_px
    return torch.where(keep, err, 0.0).sum() / keep.sum().clamp(min=1)


@pytest.mark.parametrize("options", [(True, 4.0, 0.5, True), (True, 4.0, 0.0, False), (False, None, 0.0, False)])
def test_gradient_loss_is_bitwise_its_first_form_value_and_gradients(options):
    has_valid, max_px, min_px, has_bound = options
    g = torch.Generator().manual_seed(3)
    P, n = 6, 4
    L0, target0 = torch.rand(P, n, n, generator=g), torch.randn(P, n, n, generator=g)
    flow = torch.randn(P, n, n, 2, generator=g) * 3
    valid = (torch.rand(P, generator=g) < 0.7) if has_valid else None
    bound = (torch.rand(P, n, n, generator=g) < 0.5) if has_bound else None
    results = []
    for loss in (gradient_loss, _gradient_loss_as_first_written):
        L, target = L0.clone().requires_grad_(True), target0.clone().requires_grad_(True)  # target: C learns
        value = loss(L, flow, target, valid, max_px, min_px, bound)
        value.backward()
        results.append((value.detach(), L.grad, target.grad))
    for got, want in zip(*results):
        assert torch.equal(got, want)
    assert float(results[0][0]) > 0
