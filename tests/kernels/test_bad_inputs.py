"""Arguments that crashed, hung or silently gave wrong answers before they were checked: each is now a
KernelInputError naming the argument (found by probing the public ops with tiny inputs)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fastev_kernels.compositing import composite
from fastev_kernels.event_warp import iwe_contrast, warp_events
from fastev_kernels.hash_encoding import HashGridEncoding, hash_encode
from fastev_kernels.marching import march_rays
from fastev_kernels.occupancy import OccupancyGrid
from kernel_support import DEVICE, refused


# ------------------------------------------------------------------------------------- hash encoding
@pytest.mark.parametrize("res", [2**31 - 1, -1000, -3, 0])
def test_hash_resolutions_out_of_range_are_refused(res):
    """2**31 - 1 and -1000 segfaulted (the vertex count wrapped), -3 read outside the table, 0 was a constant."""
    with refused("resolutions"):
        hash_encode(
            torch.rand(5, 3, device=DEVICE),
            torch.randn(2, 64, 2, device=DEVICE),
            torch.tensor([res, 16], dtype=torch.int32, device=DEVICE),
        )


def test_hash_non_finite_positions_are_refused():
    x = torch.rand(4, 3, device=DEVICE)
    x[1, 2] = math.nan
    with refused("positions"):  # a finite-value check: x is a valid [4, 3] float32 tensor
        hash_encode(x, torch.randn(2, 64, 2, device=DEVICE), torch.tensor([2, 16], dtype=torch.int32, device=DEVICE))


@pytest.mark.parametrize(
    "kw, said",
    [
        (dict(base_resolution=2**31 - 1, finest_resolution=2**31 - 1), "base_resolution"),
        (dict(log2_table_size=12.5), "log2_table_size"),
        (dict(log2_table_size=31), "log2_table_size"),
        (dict(init_scale=math.nan), "init_scale"),
        (dict(n_levels=0), "n_levels"),
        (dict(base_resolution=32, finest_resolution=16), "finest_resolution"),
    ],
)
def test_hash_module_settings_are_refused_by_name(kw, said):
    with refused(said):
        HashGridEncoding(**{"n_levels": 2, "log2_table_size": 8, **kw})
    assert (
        HashGridEncoding(n_levels=np.int64(2), log2_table_size=8, base_resolution=4, finest_resolution=8).out_dim == 4
    )


# ------------------------------------------------------------------------------------------ marching
def _grid():
    return OccupancyGrid([-1, -1, -1, 1, 1, 1], resolution=16).to(DEVICE)


def _ray():
    """One ray along +z through the box: origin, direction ([1, 3] each)."""
    return torch.tensor([[0.0, 0.0, -3.0]], device=DEVICE), torch.tensor([[0.0, 0.0, 1.0]], device=DEVICE)


@pytest.mark.parametrize(
    "kw, said",
    [
        (dict(step_size=1e-11), "step_size"),  # > 0, but hung: the int32 lattice index of far / step_size
        (dict(max_samples_per_ray=2**40), "max_samples_per_ray"),  # wrapped to 0 samples
        (dict(max_samples_per_ray=2.5), "max_samples_per_ray"),  # a Taichi type error
        (dict(cone_angle=math.nan), "cone_angle"),
        (dict(far=math.inf), "near, far"),
    ],
)
def test_march_settings_are_refused_by_name(kw, said):
    with refused(said):
        march_rays(*_ray(), _grid(), **{"near": 0.0, "far": 10.0, "step_size": 0.01, **kw})


@pytest.mark.parametrize("what", ["nan_origin", "nan_direction", "zero_direction", "long_direction", "jitter"])
def test_march_rays_must_be_finite_unit_and_jitter_in_range(what):
    (o, d), jitter = _ray(), None
    if what == "nan_origin":
        o[0, 0] = math.nan
    elif what == "nan_direction":
        d[0, 1] = math.nan
    elif what == "zero_direction":
        d.zero_()
    elif what == "long_direction":
        d *= 2.0
    else:
        jitter = torch.tensor([5.0], device=DEVICE)
    said = {"nan_origin": "rays_o", "jitter": "jitter"}.get(what, "rays_d")  # valid tensors: refused for their values
    with refused(said):
        march_rays(o, d, _grid(), near=0.0, far=10.0, step_size=0.01, jitter=jitter)


# --------------------------------------------------------------------------------------- compositing
def _samples(n=4):
    t = torch.arange(n, dtype=torch.float32, device=DEVICE) * 0.1
    return torch.full((n,), 2.0, device=DEVICE), torch.rand(n, 3, device=DEVICE), t, t + 0.1


@pytest.mark.parametrize(
    "info",
    [
        [[2**31 - 1, 1]],  # start + count wrapped in int32: all zeros came back (one ray: no overlap)
        [[0, 3], [1, 3]],  # two rays sharing samples raced in the kernel (both inside the 4 samples)
    ],
    ids=["range", "overlap"],
)
def test_composite_packing_is_checked(info):
    with refused("packed_info"):  # each case fails one check only: the range one, or the overlap one
        composite(*_samples(), torch.tensor(info, dtype=torch.int32, device=DEVICE))


def test_composite_values_and_threshold_are_checked():
    sigmas, values, t0, t1 = _samples()
    info = torch.tensor([[0, 4]], dtype=torch.int32, device=DEVICE)
    with refused("sigmas"):
        composite(-sigmas, values, t0, t1, info)
    with refused("t_starts, t_ends"):
        composite(sigmas, values, t1, t0, info)
    with refused("transmittance_threshold"):
        composite(sigmas, values, t0, t1, info, transmittance_threshold=2.0)
    with refused("t_starts"):  # only its requires_grad differs
        composite(sigmas, values, t0.clone().requires_grad_(True), t1, info)
    nan = sigmas.clone()
    nan[1] = math.nan  # NaN passes: training's divergence check sees it
    assert torch.isnan(composite(nan, values, t0, t1, info)[0]).any()


# ----------------------------------------------------------------------------------------- occupancy
@pytest.mark.parametrize(
    "kw, said",
    [
        (dict(threshold=math.nan), "threshold"),
        (dict(threshold=-1.0), "threshold"),
        (dict(n_cascades=33), "n_cascades"),
        (dict(resolution=4.0), "resolution"),
        (dict(aabb=[-1, -1, -1, 1, 1, math.inf]), "aabb"),
    ],
)
def test_occupancy_settings_are_refused_by_name(kw, said):
    args = {"aabb": [-1, -1, -1, 1, 1, 1], "resolution": 8, **kw}
    with refused(said):
        OccupancyGrid(args.pop("aabb"), **args)


def test_occupancy_nan_density_does_not_empty_the_grid_for_good():
    """A NaN density made every cell NaN, which counts as invisible and is never refreshed again."""
    grid = OccupancyGrid([-1, -1, -1, 1, 1, 1], resolution=16, warmup_steps=1000).to(DEVICE)
    sphere = lambda x: 100.0 * (x.norm(dim=-1) < 0.5).float()  # noqa: E731
    grid.update(0, lambda x: torch.full((x.shape[0],), math.nan, device=x.device), step_size=0.01)
    assert not torch.isnan(grid.density).any()
    for step in range(1, 4):
        grid.update(step, sphere, step_size=0.01)
    assert 0.0 < grid.occupancy_fraction() < 0.2
    with refused("step_size"):
        grid.update(5, sphere, step_size=math.nan)
    K = torch.tensor([[20.0, 0, 8], [0, 20.0, 8], [0, 0, 1]], device=DEVICE)
    c2w = torch.eye(4, device=DEVICE)[None].clone()
    c2w[0, 2, 3] = -3.0
    for bad, said in ((dict(width=0, height=16), "width"), (dict(width=16, height=-5), "height")):
        with refused(said):
            grid.mark_invisible_cells(K, c2w, **bad)
    with refused("K, c2w"):
        grid.mark_invisible_cells(K * math.nan, c2w, 16, 16)


# ------------------------------------------------------------------------------------- event warping
def _events(n=50):
    g = torch.Generator().manual_seed(0)
    events = (
        torch.rand(n, generator=g) * 6,
        torch.rand(n, generator=g) * 4,
        torch.rand(n, generator=g) - 0.5,
        torch.ones(n),
        torch.zeros(n, dtype=torch.int32),
        torch.zeros(1, 2),
    )
    return tuple(x.to(DEVICE) for x in events)


@pytest.mark.parametrize(
    "kw, said",
    [
        (dict(height=3.7), "height"),
        (dict(height="4"), "height"),
        (dict(height=2**31), "height"),  # an integer, out of range
        (dict(patch_grid=(2, 2, 2)), "patch_grid"),
        (dict(patch_grid=2), "patch_grid"),
        (dict(patch_grid=(1.7, 2)), "patch_grid[0]"),
    ],
)
def test_warp_sizes_must_be_integers(kw, said):
    with refused(said):
        warp_events(*_events(), **{"model": "translation", "height": 4, "width": 6, **kw})
    assert warp_events(*_events(), model="translation", height=np.int64(4), width=6).shape == (1, 4, 6)


@pytest.mark.parametrize(
    "kw, said",
    [
        (dict(sigma=math.nan), "sigma"),
        (dict(sigma=math.inf), "sigma"),
        (dict(sigma="1"), "sigma"),
        (dict(mask=[[True]]), "mask"),
        (dict(mask=-torch.ones(4, 6)), "mask"),  # the right shape: refused for its weights
    ],
)
def test_contrast_settings_are_refused_by_name(kw, said):
    kw = {k: v.to(DEVICE) if isinstance(v, torch.Tensor) else v for k, v in kw.items()}
    with refused(said):
        iwe_contrast(torch.rand(2, 4, 6, device=DEVICE), **kw)
    with refused("iwe"):  # a [W, H, Wd] tensor, of no pixel
        iwe_contrast(torch.rand(2, 0, 6, device=DEVICE))


@pytest.mark.parametrize("reference", [False, True])
def test_warp_drops_events_without_a_position_and_refuses_non_finite_weights(reference, monkeypatch):
    monkeypatch.setenv("FASTEV_KERNELS_REFERENCE", "1" if reference else "0")
    xs, ys, dts, w, ids, p = _events()
    clean = warp_events(xs, ys, dts, w, ids, p, model="translation", height=4, width=6)
    xs_nan = xs.clone()
    xs_nan[0] = math.nan
    without = warp_events(xs_nan, ys, dts, w, ids, p, model="translation", height=4, width=6)
    rest = warp_events(xs[1:], ys[1:], dts[1:], w[1:], ids[1:], p, model="translation", height=4, width=6)
    torch.testing.assert_close(without, rest)  # the others still vote
    assert float(clean.sum()) > float(rest.sum())
    nowhere = warp_events(xs, ys, dts, w, ids, torch.full_like(p, math.nan), model="translation", height=4, width=6)
    assert float(nowhere.abs().sum()) == 0.0
    for bad in (math.nan, math.inf):
        w_bad = w.clone()
        w_bad[-1] = bad
        with refused("weights"):
            warp_events(xs, ys, dts, w_bad, ids, p, model="translation", height=4, width=6)


def test_warp_refuses_gradients_it_does_not_give():
    xs, ys, dts, w, ids, p = _events()
    with refused("xs"):  # only its requires_grad differs
        warp_events(xs.requires_grad_(True), ys, dts, w, ids, p, model="translation", height=4, width=6)


def test_occupancy_query_and_cell_points_check_their_inputs():
    grid = OccupancyGrid([-1, -1, -1, 1, 1, 1], resolution=8).to(DEVICE)  # new: fully occupied
    pts = torch.tensor([[0.0, 0.0, 0.0], [math.nan, 0.0, 0.0]], device=DEVICE)
    assert grid.query(pts).tolist() == [True, False]  # NaN was "occupied"
    with refused("positions"):
        grid.query(torch.zeros(3, 2, device=DEVICE))
    with refused("cells"):
        grid.cell_points(torch.tensor([grid.n_cells], device=DEVICE), torch.zeros(1, 3, device=DEVICE))
