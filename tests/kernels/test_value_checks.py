"""The value-check switch (fastev_kernels.value_checks) and what each op does with bad values without it."""

from __future__ import annotations

import threading

import pytest
import torch

import fastev_kernels
from fastev_kernels import (
    compositing,
    event_warp,
    hash_encoding,
    marching,
    occupancy,
    testing,
    value_checks,
    value_checks_enabled,
)
from fastev_kernels.compositing import _composite_reference, composite
from fastev_kernels.event_warp import _warp_events_reference, param_count, warp_events
from fastev_kernels.hash_encoding import _hash_encode_reference, hash_encode
from fastev_kernels.marching import _march_rays_reference, march_rays
from fastev_kernels.occupancy import OccupancyGrid, _touched_cells_kernel
from kernel_support import DEVICE, ON_CUDA, refused

NAN = float("nan")


def _grid():
    return OccupancyGrid([-1, -1, -1, 1, 1, 1], resolution=8).to(DEVICE)


# ------------------------------------------------------------------ the switch
def test_switch_default_context_exception_nesting():
    assert "value_checks" in fastev_kernels.__all__
    assert value_checks_enabled()
    with value_checks(False):
        assert not value_checks_enabled()
        with value_checks(True):
            assert value_checks_enabled()
        assert not value_checks_enabled()
    assert value_checks_enabled()
    with pytest.raises(RuntimeError, match="boom"):
        with value_checks(False):
            raise RuntimeError("boom")
    assert value_checks_enabled()


def test_switch_is_per_thread():
    seen = []
    with value_checks(False):
        t = threading.Thread(target=lambda: seen.append(value_checks_enabled()))
        t.start()
        t.join()
        assert not value_checks_enabled()
    assert seen == [True]


class _Counter:
    """Wraps a module's check_values (or torch.isfinite) and counts the calls and the flags checked."""

    def __init__(self, monkeypatch, module, name="check_values"):
        self.calls, self.flags = 0, 0
        inner = getattr(module, name)

        def counted(*args, **kw):
            self.calls += 1
            self.flags += len(args)
            return inner(*args, **kw)

        monkeypatch.setattr(module, name, counted)


# ------------------------------------------------------------------ hash encoding
def _hash_inputs(n=12):
    g = torch.Generator().manual_seed(0)
    table = torch.randn(3, 2**6, 2, generator=g)
    return (
        torch.rand(n, 3, generator=g).to(DEVICE),
        table.to(DEVICE),
        torch.tensor([2, 5, 40], dtype=torch.int32, device=DEVICE),
    )


def test_hash_encode_skips_its_reductions_and_caches_the_resolutions_check(monkeypatch):
    positions, table, resolutions = _hash_inputs()
    hash_encoding._checked_resolutions.clear()
    counter = _Counter(monkeypatch, hash_encoding)
    finite = _Counter(monkeypatch, hash_encoding.torch, "isfinite")
    with value_checks(False):
        hash_encode(positions, table, resolutions)
        assert (counter.calls, counter.flags, finite.calls) == (1, 1, 0)  # resolutions only, first time
        hash_encode(positions, table, resolutions)
        assert (counter.calls, counter.flags, finite.calls) == (1, 1, 0)  # cached: no reduction at all
    hash_encode(positions, table, resolutions)
    assert (counter.calls, counter.flags, finite.calls) == (2, 2, 1)  # checks on: positions only
    resolutions[1] = 0  # in place: a new version
    with value_checks(False), refused("resolutions"):
        hash_encode(positions, table, resolutions)
    other = torch.tensor([2, 5, 40], dtype=torch.int32, device=DEVICE)  # another tensor: checked again
    with value_checks(False):
        hash_encode(positions, table, other)
    assert counter.calls == 4


def test_hash_encode_nan_position_gives_nan_features_and_no_table_gradient():
    positions, table, resolutions = _hash_inputs()
    bad = torch.zeros(len(positions), dtype=torch.bool, device=DEVICE)
    bad[[3, 7]] = True
    poisoned = positions.clone()
    poisoned[3, 1] = NAN
    poisoned[7, 0] = float("inf")
    with refused("positions"):
        hash_encode(poisoned, table, resolutions)
    for kind in testing.HASH_CPU_BACKWARDS:  # the CPU's two table-only backwards (CUDA: atomic, twice)
        t = table.clone().requires_grad_(True)
        with value_checks(False):
            out = hash_encode(poisoned, t, resolutions)
        assert torch.equal(out.isnan().all(dim=1), bad) and not out[~bad].isnan().any()
        assert torch.equal(out[~bad], hash_encode(positions, table, resolutions)[~bad])
        grad_out = torch.randn(out.shape, generator=torch.Generator().manual_seed(1)).to(DEVICE)
        with testing.hash_cpu_backward(kind):
            (g_table,) = torch.autograd.grad(out, t, grad_out)
        t_ref = table.clone().requires_grad_(True)
        ref = _hash_encode_reference(positions[~bad], t_ref, resolutions)
        (g_ref,) = torch.autograd.grad(ref, t_ref, grad_out[~bad])
        torch.testing.assert_close(g_table, g_ref, atol=1e-5, rtol=1e-5)
    p = poisoned.clone().requires_grad_(True)
    with value_checks(False):
        (g_pos,) = torch.autograd.grad(hash_encode(p, table, resolutions), p, grad_out)
    assert torch.equal(g_pos.isnan().all(dim=1), bad) and not g_pos[~bad].isnan().any()
    p_ref = poisoned.clone().requires_grad_(True)  # the reference agrees, NaN pattern included
    (g_pos_ref,) = torch.autograd.grad(_hash_encode_reference(p_ref, table, resolutions), p_ref, grad_out)
    assert torch.equal(g_pos_ref.isnan(), g_pos.isnan())
    torch.testing.assert_close(g_pos[~bad], g_pos_ref[~bad], atol=1e-4, rtol=1e-4)


# ------------------------------------------------------------------ compositing
def _composite_inputs(n=12):
    g = torch.Generator().manual_seed(0)
    t0 = torch.arange(n, dtype=torch.float32) * 0.1
    return [x.to(DEVICE) for x in (torch.rand(n, generator=g) * 5, torch.rand(n, 2, generator=g), t0, t0 + 0.1)]


def test_composite_skips_its_checks_and_clamps_bad_ranges(monkeypatch):
    sigmas, values, t0, t1 = _composite_inputs()
    # ray 2 runs past the end (samples 10, 11 kept), ray 3 starts past it, ray 4 has a negative count
    info = torch.tensor([[0, 4], [4, 4], [10, 50], [2**31 - 1, 2**31 - 1], [8, -3]], dtype=torch.int32, device=DEVICE)
    with refused("packed_info"):
        composite(sigmas, values, t0, t1, info)
    counter = _Counter(monkeypatch, compositing)
    s, v = sigmas.clone().requires_grad_(True), values.clone().requires_grad_(True)
    with value_checks(False):
        color, depth, opacity, w = composite(s, v, t0, t1, info)
        assert counter.calls == 0
        grads = torch.autograd.grad(color.sum() + depth.sum() + opacity.sum() + w.sum(), (s, v))
    assert torch.isfinite(color).all() and torch.isfinite(w).all()
    assert torch.equal(color[3:], torch.zeros(2, 2, device=DEVICE)) and w[8:10].eq(0).all()
    clamped = torch.tensor([[0, 4], [4, 4], [10, 2], [12, 0], [8, 0]], dtype=torch.int32, device=DEVICE)
    for got, want in zip((color, depth, opacity, w), composite(sigmas, values, t0, t1, clamped)):
        torch.testing.assert_close(got, want)
    s2, v2 = sigmas.clone().requires_grad_(True), values.clone().requires_grad_(True)
    ref = _composite_reference(s2, v2, t0, t1, info)  # the reference clamps alike
    for got, want in zip(grads, torch.autograd.grad(sum(x.sum() for x in ref), (s2, v2))):
        torch.testing.assert_close(got, want)
    with value_checks(False):  # negative densities, reversed intervals: numeric only, no error
        composite(-sigmas, values, t1, t0, clamped)
    assert counter.calls == 2  # the checked call above (its rays out of order: the sorted overlap check too)


# ------------------------------------------------------------------ event warping
@pytest.mark.parametrize(
    "model, grid", [("translation", (1, 1)), ("homography", (1, 1)), ("patch_flow", (2, 2)), ("grid_flow", (2, 3))]
)
def test_warp_events_skips_events_of_no_window(monkeypatch, model, grid):
    g = torch.Generator().manual_seed(0)
    n, windows, height, width = 40, 3, 6, 7
    xs, ys = torch.rand(n, generator=g) * width, torch.rand(n, generator=g) * height
    dts, weights = torch.rand(n, generator=g) * 0.1, torch.ones(n)
    ids = torch.randint(0, windows, (n,), generator=g, dtype=torch.int32).sort().values
    params = torch.randn(windows, param_count(model, grid), generator=g) * 0.5
    bad = ids.clone()
    bad[[5, 17, 30]] = torch.tensor([windows, -1, 2**31 - 1], dtype=torch.int32)
    keep = torch.ones(n, dtype=torch.bool)
    keep[[5, 17, 30]] = False
    xs, ys, dts, weights, ids, bad, keep = (x.to(DEVICE) for x in (xs, ys, dts, weights, ids, bad, keep))
    params = params.to(DEVICE).requires_grad_(True)
    kw = dict(model=model, height=height, width=width, patch_grid=grid)
    with refused("window_ids"):
        warp_events(xs, ys, dts, weights, bad, params, **kw)
    aminmax = _Counter(monkeypatch, event_warp.torch, "aminmax")
    with value_checks(False):
        iwe = warp_events(xs, ys, dts, weights, bad, params, **kw)
        ref = _warp_events_reference(xs, ys, dts, weights, bad, params, **kw)
    assert aminmax.calls == 0
    want = warp_events(xs[keep], ys[keep], dts[keep], weights[keep], ids[keep], params, **kw)
    torch.testing.assert_close(iwe, want)
    torch.testing.assert_close(ref, want)
    grad_iwe = torch.randn(iwe.shape, generator=g).to(DEVICE)
    (got,) = torch.autograd.grad(iwe, params, grad_iwe)
    (expected,) = torch.autograd.grad(want, params, grad_iwe)
    torch.testing.assert_close(got, expected)


def test_warp_events_nan_weight_and_negative_mask_pass_with_checks_off():
    xs, ys = torch.tensor([1.0, 2.0], device=DEVICE), torch.tensor([1.0, 1.0], device=DEVICE)
    ids, dts = torch.zeros(2, dtype=torch.int32, device=DEVICE), torch.zeros(2, device=DEVICE)
    weights = torch.tensor([1.0, NAN], device=DEVICE)
    params = torch.zeros(1, 2, device=DEVICE)
    kw = dict(model="translation", height=3, width=4)
    with refused("weights"):
        warp_events(xs, ys, dts, weights, ids, params, **kw)
    mask = -torch.ones(3, 4, device=DEVICE)
    with refused("mask"):
        event_warp.iwe_contrast(torch.zeros(1, 3, 4, device=DEVICE), mask=mask)
    with value_checks(False):
        iwe = warp_events(xs, ys, dts, weights, ids, params, **kw)
        event_warp.iwe_contrast(iwe, mask=mask)
    assert iwe[0, 1, 1] == 1.0 and iwe[0, 1, 2].isnan()


# ------------------------------------------------------------------ marching and the ray walk
def _bad_rays():
    n = 6
    o = torch.tensor([[0.0, 0.0, -3.0]]).repeat(n, 1)
    d = torch.tensor([[0.0, 0.0, 1.0]]).repeat(n, 1)
    j = torch.full((n,), 0.5)
    o[1, 0] = NAN
    d[2, 2] = float("inf")
    j[3] = NAN
    j[4] = -1e30  # would walk 2**31 lattice steps back if the kernel started it
    return o.to(DEVICE), d.to(DEVICE), j.to(DEVICE)


def test_march_rays_gives_bad_rays_no_samples(monkeypatch):
    grid = _grid()
    o, d, j = _bad_rays()
    kw = dict(near=0.0, far=10.0, step_size=0.1, jitter=j)
    with refused("rays_o"):
        march_rays(o, d, grid, **kw)
    counter = _Counter(monkeypatch, marching, "fetch_checked")
    with value_checks(False):
        s = march_rays(o, d, grid, **kw)
    assert counter.flags == 1  # the sample count alone: no flag rides on it
    assert s.packed_info[:, 1].tolist() == [19, 0, 0, 0, 0, 19]
    assert s.ray_indices.tolist() == [0] * 19 + [5] * 19
    ref = _march_rays_reference(o, d, grid, **kw)
    assert torch.equal(ref.packed_info, s.packed_info)
    # exact on the CPU; CUDA fuses the sample positions' multiply-add and rounds once
    torch.testing.assert_close(s.t_starts, ref.t_starts, rtol=0, atol=1e-6 if ON_CUDA else 0)
    counter.calls = counter.flags = 0  # (the reference packs through fetch_checked too)
    march_rays(o[[0]], d[[0]], grid, near=0.0, far=10.0, step_size=0.1)
    assert (counter.calls, counter.flags) == (1, 3)  # checks on: count + the two ray flags, one transfer


def test_march_rays_checks_ride_on_the_sample_count_transfer(monkeypatch):
    grid = _grid()
    o, d, _ = _bad_rays()
    calls = []
    monkeypatch.setattr(marching, "check_values", lambda *c: calls.append(c))
    march_rays(
        o[[0, 5]], d[[0, 5]], grid, near=0.0, far=10.0, step_size=0.1, jitter=torch.full((2,), 0.5, device=DEVICE)
    )
    assert calls == []  # no sync of its own


def test_open_along_rays_skips_non_finite_rays(monkeypatch):
    grid = _grid()
    o, d, _ = _bad_rays()
    with refused("rays_o, rays_d"):
        grid.open_along_rays(o, d, 0.0, 10.0)
    touched = _touched_cells_kernel(grid, o, d, 0.0, 10.0)
    assert torch.equal(touched, _touched_cells_kernel(grid, o[[0, 3, 4, 5]], d[[0, 3, 4, 5]], 0.0, 10.0))
    assert touched.sum() == 8  # the cells of x = y = 0 along z
    counter = _Counter(monkeypatch, occupancy)
    with value_checks(False):
        grid.open_along_rays(o, d, 0.0, 10.0)
    assert counter.calls == 0
    nan_only = _touched_cells_kernel(grid, o[[1, 2]], d[[1, 2]], 0.0, 10.0)
    assert nan_only.sum() == 0
