"""march_rays: Taichi kernel (DDA skipping) against the dense torch reference, packing, clipping."""

import pytest
import torch

from fastev_kernels import testing
from fastev_kernels.marching import _march_rays_reference, march_rays
from fastev_kernels.occupancy import OccupancyGrid
from kernel_support import DEVICE, ON_CUDA, close_scaled, refused


def random_grid(seed, resolution=16, n_cascades=1, fill=0.3):
    gen = torch.Generator().manual_seed(seed)
    grid = OccupancyGrid([-1.0, -0.5, -1.0, 1.0, 1.5, 0.5], resolution=resolution, n_cascades=n_cascades)
    grid.density.copy_((torch.rand(grid.density.shape, generator=gen) < fill).float())
    grid._rebuild()
    return grid.to(DEVICE)


def new_grid(*args, **kw):
    return OccupancyGrid(*args, **kw).to(DEVICE)


def random_rays(seed, n, radius):
    gen = torch.Generator().manual_seed(seed)
    o = torch.randn(n, 3, generator=gen)
    o = o / o.norm(dim=1, keepdim=True) * radius
    d = -o + 0.8 * torch.randn(n, 3, generator=gen) if radius > 1 else torch.randn(n, 3, generator=gen)
    return o.to(DEVICE), (d / d.norm(dim=1, keepdim=True)).to(DEVICE), torch.rand(n, generator=gen).to(DEVICE)


def assert_same_samples(a, b):
    """The same samples. On CUDA float32 ray-box arithmetic may move a sample across a cell border: 0.1 %
    of the rays (at least one) may get another sample count (seen: 1 in 12000), and the others' intervals
    agree to 1e-4 relative and 1e-6 of the largest t."""
    if not ON_CUDA:
        assert torch.equal(a.packed_info, b.packed_info)
        assert torch.equal(a.ray_indices, b.ray_indices)
        torch.testing.assert_close(a.t_starts, b.t_starts, rtol=1e-6, atol=2e-6)
        torch.testing.assert_close(a.t_ends, b.t_ends, rtol=1e-6, atol=2e-6)
        return
    same = a.packed_info[:, 1] == b.packed_info[:, 1]  # [R] rays with the same count
    assert int((~same).sum()) <= max(1, 0.001 * same.numel())
    keep_a, keep_b = same[a.ray_indices], same[b.ray_indices]  # their samples, in ray order
    assert torch.equal(a.ray_indices[keep_a], b.ray_indices[keep_b])
    close_scaled(a.t_starts[keep_a], b.t_starts[keep_b], atol_rel=1e-6)
    close_scaled(a.t_ends[keep_a], b.t_ends[keep_b], atol_rel=1e-6)


@pytest.mark.parametrize(
    "n_cascades,resolution,cone_angle,radius,jittered",
    [
        (1, 16, 0.0, 3.0, True),
        (1, 32, 0.0, 0.5, False),
        (3, 8, 0.0, 3.0, True),
        (2, 16, 0.02, 3.0, True),
        (3, 16, 0.05, 0.5, True),
    ],
)
def test_kernel_matches_dense_reference(n_cascades, resolution, cone_angle, radius, jittered):
    seed = 7 * n_cascades + resolution
    grid = random_grid(seed, resolution, n_cascades)
    o, d, jitter = random_rays(seed, 400, radius)
    # axis-parallel rays too (a direction component of 0: the DDA's "never crosses" branch), some
    # lying exactly in the plane of a cell boundary of the finest cascade
    o[:48] = o[:48] * 0.2
    d[:48] = 0.0
    k = torch.arange(48, device=DEVICE)
    d[k, k % 3] = torch.where(k % 2 == 0, 1.0, -1.0)
    o[:48] -= d[:48] * 3.0
    o[:8, 0] = -1.0 + 2.0 / resolution * 3  # on a cell face along x
    kw = dict(
        near=0.05,
        far=20.0,
        step_size=0.013,
        max_samples_per_ray=300,
        cone_angle=cone_angle,
        jitter=jitter if jittered else None,
    )
    got = march_rays(o, d, grid, **kw)
    want = _march_rays_reference(o, d, grid, **kw)
    assert want.t_starts.numel() > 2000
    assert int((want.packed_info[:48, 1] > 0).sum()) > 24  # most axis-parallel rays sample the grid
    assert_same_samples(got, want)


def test_docstring_example_and_lattice():
    grid = new_grid([-1, -1, -1, 1, 1, 1], resolution=16)
    o = torch.tensor([[0.0, 0.0, -3.0], [0.0, 0.0, -3.0]], device=DEVICE)
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]], device=DEVICE)
    s = march_rays(o, d, grid, near=0.0, far=10.0, step_size=0.1, jitter=torch.tensor([0.0, 0.25], device=DEVICE))
    assert s.packed_info.tolist() == [[0, 20], [20, 20]]  # the box spans t in [2, 4]
    assert s.ray_indices.tolist() == [0] * 20 + [1] * 20
    lattice = 2.0 + 0.1 * torch.arange(20, device=DEVICE)
    torch.testing.assert_close(s.t_starts[:20], lattice)
    torch.testing.assert_close(s.t_starts[20:], lattice + 0.025)  # the last one ends past the box
    torch.testing.assert_close(s.t_ends - s.t_starts, torch.full((40,), 0.1, device=DEVICE))
    torch.testing.assert_close(
        s.positions(o, d)[:2], torch.tensor([[0.0, 0.0, -0.95], [0.0, 0.0, -0.85]], device=DEVICE)
    )


def test_samples_lie_in_occupied_cells_and_cover_them():
    grid = random_grid(3, fill=0.2)
    o, d, jitter = random_rays(3, 300, 3.0)
    s = march_rays(o, d, grid, near=0.0, far=10.0, step_size=0.01, jitter=jitter)
    assert s.t_starts.numel() > 1000
    assert grid.query(s.positions(o, d)).all()
    # a full grid gives contiguous intervals from box entry to exit
    full = new_grid([-1.0, -0.5, -1.0, 1.0, 1.5, 0.5], resolution=16)
    f = march_rays(o, d, full, near=0.0, far=10.0, step_size=0.01)
    same_ray = f.ray_indices[1:] == f.ray_indices[:-1]
    torch.testing.assert_close(f.t_starts[1:][same_ray], f.t_ends[:-1][same_ray])
    assert f.t_starts.numel() > 3 * s.t_starts.numel()


def test_missing_rays_near_far_and_cap():
    grid = new_grid([-1, -1, -1, 1, 1, 1], resolution=16)
    o = torch.tensor([[0.0, 0.0, -3.0], [5.0, 0.0, -3.0], [0.0, 0.0, -3.0], [0.0, 0.0, 0.0]], device=DEVICE)
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [0.6, 0.0, 0.8]], device=DEVICE)
    s = march_rays(o, d, grid, near=2.5, far=3.5, step_size=0.1)
    counts = s.packed_info[:, 1].tolist()
    assert counts[1] == 0 and counts[2] == 0  # misses the box / points away from it
    first = s.t_starts[s.ray_indices == 0]
    assert counts[0] == 10 and first.min() >= 2.5 and ((first + 0.05) < 3.5).all()
    assert counts[3] == 0  # starts inside, but leaves the box before near
    capped = march_rays(o, d, grid, near=0.0, far=10.0, step_size=0.1, max_samples_per_ray=7)
    assert capped.packed_info[:, 1].tolist() == [7, 0, 0, 7]
    torch.testing.assert_close(capped.t_starts[:7], 2.0 + 0.1 * torch.arange(7, device=DEVICE))


def test_empty_grid_and_no_rays():
    grid = new_grid([-1, -1, -1, 1, 1, 1], resolution=8)
    grid.density.zero_()
    grid._rebuild()
    o, d, _ = random_rays(0, 50, 3.0)
    s = march_rays(o, d, grid, near=0.0, far=10.0, step_size=0.01)
    assert s.t_starts.shape == (0,) and s.ray_indices.dtype == torch.int64
    assert s.packed_info.shape == (50, 2) and s.packed_info.dtype == torch.int32
    assert (s.packed_info == 0).all()
    none = march_rays(o[:0], d[:0], grid, near=0.0, far=10.0, step_size=0.01)
    assert none.packed_info.shape == (0, 2) and none.t_starts.numel() == 0


def test_kernel_really_runs_and_reference_switch(monkeypatch):
    grid = random_grid(1)
    o, d, jitter = random_rays(1, 64, 3.0)
    with testing.count_launches() as launches:
        got = march_rays(o, d, grid, near=0.0, far=10.0, step_size=0.02, jitter=jitter)
    assert launches == {"march_rays.count": 1, "march_rays.write": 1}
    monkeypatch.setenv("FASTEV_KERNELS_REFERENCE", "1")
    with testing.count_launches() as launches:
        ref = march_rays(o, d, grid, near=0.0, far=10.0, step_size=0.02, jitter=jitter)
    assert launches == {}
    assert_same_samples(got, ref)


def test_kernel_reads_the_bitfield():
    grid = random_grid(2)
    o, d, _ = random_rays(2, 64, 3.0)
    a = march_rays(o, d, grid, near=0.0, far=10.0, step_size=0.02)
    grid.bitfield.zero_()  # occupied untouched: only the kernel sees the change
    b = march_rays(o, d, grid, near=0.0, far=10.0, step_size=0.02)
    assert a.t_starts.numel() > 0 and b.t_starts.numel() == 0


def test_bad_inputs():
    grid = new_grid([-1, -1, -1, 1, 1, 1], resolution=8)
    o, d, jitter = random_rays(0, 8, 3.0)
    kw = dict(near=0.0, far=10.0, step_size=0.01)
    with refused("rays_o"):
        march_rays(o.double(), d, grid, **kw)
    with refused("rays_d"):
        march_rays(o, d[:4], grid, **kw)
    with refused("rays_d"):
        march_rays(o, torch.cat((d, d), 1)[:, ::2], grid, **kw)
    with refused("rays_d"):
        march_rays(o, d.to("meta"), grid, **kw)
    with refused("jitter"):
        march_rays(o, d, grid, jitter=jitter[:3], **kw)
    with refused("step_size"):
        march_rays(o, d, grid, near=0.0, far=10.0, step_size=0.0)
    with refused("near, far"):
        march_rays(o, d, grid, near=2.0, far=1.0, step_size=0.1)
    with refused("grid"):
        march_rays(o, d, "grid", **kw)
