"""OccupancyGrid: update schedule, EMA, threshold, bitfield layout, cascades, invisible cells."""

import math

import pytest
import torch

from fastev_kernels import testing
from fastev_kernels.occupancy import FLAT_MARGIN, OccupancyGrid, _touched_cells_kernel, _touched_cells_reference
from kernel_support import DEVICE, ON_CUDA, refused

STEP = math.sqrt(3) / 1024


class Recorder:
    """density_fn that records every chunk it is asked for and returns sigma(x)."""

    def __init__(self, sigma):
        self.sigma = sigma
        self.chunks = []

    def __call__(self, x):
        self.chunks.append(x.clone())
        return self.sigma(x)

    @property
    def n_points(self):
        return sum(c.shape[0] for c in self.chunks)


def new_grid(*args, **kw):
    return OccupancyGrid(*args, **kw).to(DEVICE)


def assert_same_cells(got, want):
    """The same cells; on CUDA float32 arithmetic may move a visiting point across a cell face: 0.1 % of
    the touched cells may differ (seen: none in 73625)."""
    if ON_CUDA:
        assert int((got != want).sum()) <= 0.001 * int(want.sum())
    else:
        assert torch.equal(got, want)


def constant(value):
    return lambda x: torch.full((x.shape[0],), float(value), device=x.device)


def unpack(bitfield):
    shifts = torch.arange(8, dtype=torch.uint8, device=bitfield.device)
    return ((bitfield[:, None] >> shifts) & 1).bool().reshape(-1)


def test_new_grid_is_fully_occupied():
    grid = new_grid([-1, -1, -1, 1, 1, 1], resolution=8, n_cascades=2)
    assert grid.density.shape == (2, 8, 8, 8)
    assert grid.occupied.all() and grid.occupancy_fraction() == 1.0
    assert grid.bitfield.dtype == torch.uint8 and grid.bitfield.shape == (2 * 8**3 // 8,)
    assert (grid.bitfield == 255).all()
    assert set(grid.state_dict()) == {"aabb", "density", "occupied", "bitfield"}


def test_update_only_every_n_steps():
    grid = new_grid([-1, -1, -1, 1, 1, 1], resolution=8, update_every=16)
    fn = Recorder(constant(0.0))
    assert grid.update(19, fn, STEP) is False
    assert fn.n_points == 0 and grid.occupied.all()
    assert grid.update(32, fn, STEP) is True
    assert fn.n_points == 8**3
    # below update_every, every step updates (a new field's first steps give the grid its contrast)
    assert all(new_grid([-1, -1, -1, 1, 1, 1], resolution=8, update_every=16).update(s, fn, STEP) for s in (1, 7, 15))


def test_warmup_queries_every_cell_in_bounded_chunks():
    grid = new_grid([-1, -2, -1, 1, 0, 3], resolution=64, n_cascades=2)
    fn = Recorder(constant(1.0))
    grid.update(0, fn, STEP)
    assert fn.n_points == grid.n_cells
    assert len(fn.chunks) == 2 and max(c.shape[0] for c in fn.chunks) <= 2**18
    points = torch.cat(fn.chunks)
    centre, half = torch.tensor([0.0, -1.0, 1.0], device=DEVICE), torch.tensor([1.0, 1.0, 2.0], device=DEVICE)
    g = ((points - centre) / half).abs().amax(dim=1)
    assert g.max() <= 2.0 + 1e-6  # inside cascade 1 (box scaled by 2)
    assert (g <= 1.0).float().mean().item() == pytest.approx(0.5 + 0.5 / 8, abs=0.01)


def test_constant_density_gives_opacity_then_decays():
    grid = new_grid([-1, -1, -1, 1, 1, 1], resolution=8, ema_decay=0.9)
    grid.update(0, constant(50.0), 0.01)
    expected = 1.0 - math.exp(-50.0 * 0.01)
    torch.testing.assert_close(grid.density, torch.full_like(grid.density, expected))
    grid.update(16, constant(0.0), 0.01)
    torch.testing.assert_close(grid.density, torch.full_like(grid.density, expected * 0.9))
    grid.update(32, constant(1000.0), 0.01)  # max(old * decay, new)
    torch.testing.assert_close(grid.density, torch.full_like(grid.density, 1.0 - math.exp(-10.0)))


def test_a_flat_field_is_fully_occupied_not_empty():
    """A new field's density is the same everywhere up to float rounding, which puts the mean above
    most cells: strictly-above-the-mean would empty the grid, and training on CUDA then had no
    sample to learn from (seen on an H100, 2026-12-15)."""
    grid = new_grid([-1, -1, -1, 1, 1, 1], resolution=16)
    gen = torch.Generator().manual_seed(0)
    rounding = lambda x: 0.37 * (1 + 1e-4 * (torch.rand(x.shape[0], generator=gen) < 1e-3)).to(x.device)
    grid.update(0, rounding, STEP)
    assert grid.density.max() > grid.density.min()  # the rounding is there
    assert grid.occupancy_fraction() == 1.0
    grid.update(16, sphere_sigma(), STEP)  # a real contrast still empties space
    assert grid.occupancy_fraction() < 0.2


def sphere_sigma(radius=0.5, value=100.0):
    return lambda x: value * (x.norm(dim=-1) < radius).float()


def test_threshold_is_min_of_mean_and_threshold_and_bitfield_is_linear():
    grid = new_grid([-1, -1, -1, 1, 1, 1], resolution=16, threshold=0.01)
    grid.update(0, sphere_sigma(), STEP)
    thr = min(grid.density.mean().item(), 0.01)
    torch.testing.assert_close(grid.occupied, grid.density > thr * (1 - FLAT_MARGIN))
    assert torch.equal(unpack(grid.bitfield), grid.occupied.reshape(-1))
    # cell (x, y, z) is linear index (x*R + y)*R + z: the occupied ones form a ball of radius 0.5
    idx = torch.nonzero(grid.occupied.reshape(-1)).squeeze(1)
    centres = grid.cell_points(idx, torch.full((idx.numel(), 3), 0.5, device=DEVICE))
    assert centres.norm(dim=1).max() < 0.5 + math.sqrt(3) / 16
    assert 0.01 < grid.occupancy_fraction() < 0.1
    # a high threshold is capped by the mean: cells above the (tiny) mean opacity are occupied
    grid = new_grid([-1, -1, -1, 1, 1, 1], resolution=8, threshold=0.5)
    grid.update(0, lambda x: 1.0 + x[:, 0], STEP)
    assert 0.3 < grid.occupancy_fraction() < 0.7


def test_after_warmup_queries_occupied_plus_as_many_random_cells():
    grid = new_grid([-1, -1, -1, 1, 1, 1], resolution=16, warmup_steps=16)
    grid.update(0, sphere_sigma(radius=0.8), STEP)
    n_occ = int(grid.occupied.sum())
    assert n_occ > grid.n_cells // 64
    fn = Recorder(sphere_sigma(radius=0.8))
    grid.update(16, fn, STEP)
    assert fn.n_points == 2 * n_occ
    # an emptied grid still samples 1/64 of its cells, so it can recover
    empty = new_grid([-1, -1, -1, 1, 1, 1], resolution=16, warmup_steps=0)
    empty.update(0, constant(0.0), STEP)
    assert empty.occupancy_fraction() == 0.0
    fn = Recorder(sphere_sigma(radius=0.8))
    empty.update(16, fn, STEP)
    assert fn.n_points == empty.n_cells // 64 and empty.occupancy_fraction() > 0.0


def looking_down_z(near_z=0.0):
    """One camera at (0, 0, near_z) looking along +z with a 90 degree field of view."""
    K = torch.tensor([[50.0, 0.0, 50.0], [0.0, 50.0, 50.0], [0.0, 0.0, 1.0]])
    c2w = torch.eye(4)[None].clone()
    c2w[0, 2, 3] = near_z
    return K.to(DEVICE), c2w.to(DEVICE)


def test_mark_invisible_cells_matches_projection():
    grid = new_grid([-1, -1, -1, 1, 1, 1], resolution=8)
    K, c2w = looking_down_z()
    grid.mark_invisible_cells(K, c2w, 100, 100)
    idx = torch.arange(grid.n_cells, device=DEVICE)
    c = grid.cell_points(idx, torch.full((idx.numel(), 3), 0.5, device=DEVICE))
    z = c[:, 2].clamp(min=1e-6)
    u, v = (50 * c[:, 0] + 50 * z) / z, (50 * c[:, 1] + 50 * z) / z
    seen = (c[:, 2] > 0) & (u >= 0) & (u < 100) & (v >= 0) & (v < 100)
    assert 0 < seen.sum() < grid.n_cells // 2
    assert torch.equal(grid.density.reshape(-1) < 0, ~seen)
    assert not grid.occupied.reshape(-1)[~seen].any()
    assert grid.occupied.reshape(-1)[seen].all()
    assert torch.equal(unpack(grid.bitfield), grid.occupied.reshape(-1))
    # a second camera looking back along -z sees the other half; near hides the closest cells
    grid = new_grid([-1, -1, -1, 1, 1, 1], resolution=8)
    back = torch.diag(torch.tensor([1.0, -1.0, -1.0, 1.0], device=DEVICE))[None]
    grid.mark_invisible_cells(K, torch.cat((c2w, back)), 100, 100, near=0.3)
    invisible = grid.density.reshape(-1) < 0
    assert invisible[(c[:, 2].abs() < 0.3)].all()
    assert not invisible[(c[:, 2].abs() > 0.5) & (c[:, 0].abs() < 0.4) & (c[:, 1].abs() < 0.4)].any()


def test_invisible_cells_stay_empty_and_are_never_queried():
    grid = new_grid([-1, -1, -1, 1, 1, 1], resolution=8, warmup_steps=16)
    grid.mark_invisible_cells(*looking_down_z(), 100, 100)
    invisible = grid.density < 0
    fn = Recorder(constant(1e4))
    for step in (0, 16, 32):
        grid.update(step, fn, STEP)
    assert (grid.density[invisible] == -1).all() and not grid.occupied[invisible].any()
    assert grid.occupied[~invisible].all()
    pts = torch.cat(fn.chunks)
    assert (pts[:, 2] >= 0.0).all()  # no point of a hidden cell (every cell with z < 0)


def _emptied(resolution=8, **kw):
    grid = new_grid([-1, -1, -1, 1, 1, 1], resolution=resolution, warmup_steps=0, **kw)
    grid.update(0, constant(0.0), STEP)
    assert grid.occupancy_fraction() == 0.0
    return grid


def test_open_along_rays_opens_exactly_the_crossed_cells():
    grid = _emptied(threshold=0.01)
    grid.density[0, 6:, 6:, 6:] = 0.02  # one occupied corner: the threshold is the mean, 3.1e-4
    grid._rebuild()
    thr = grid.density.mean()
    # a ray along +x through the interior of the cells y = 5, z = 2 (centres at -0.875 + 0.25 k)
    o = torch.tensor([[-3.0, 0.3, -0.4]], device=DEVICE)
    d = torch.tensor([[1.0, 0.0, 0.0]], device=DEVICE)
    opened = grid.open_along_rays(o, d, near=1.5, far=3.2)  # x from -1.5 to 0.2: cells x = 0 .. 4
    assert opened == 5
    expect = torch.zeros(8, 8, 8, dtype=torch.bool, device=DEVICE)
    expect[0:5, 5, 2] = True
    expect[6:, 6:, 6:] = True
    assert torch.equal(grid.occupied[0], expect)
    assert torch.equal(unpack(grid.bitfield), grid.occupied.reshape(-1))
    # the opened cells carry the threshold, so the next update keeps them only if the field agrees
    torch.testing.assert_close(grid.density[0, 0:5, 5, 2], thr.expand(5))
    assert grid.open_along_rays(o, d, 1.5, 3.2) == 0  # nothing new the second time
    assert grid.open_along_rays(o[:0], d[:0], 1.5, 3.2) == 0  # no rays
    grid.update(1, lambda x: 1e3 * ((x > 0.5).all(dim=1)).float(), STEP)
    assert grid.occupied[0, 0:5, 5, 2].sum() == 0 and grid.occupied[0, 6:, 6:, 6:].all()


def test_open_along_rays_covers_a_diagonal_ray_and_spares_invisible_cells():
    grid = _emptied(resolution=16)
    d = torch.nn.functional.normalize(torch.tensor([[1.0, 0.7, 0.45]], device=DEVICE), dim=1)
    o = torch.tensor([[0.05, -0.1, 0.02]], device=DEVICE) - 3.0 * d
    grid.open_along_rays(o, d, 0.0, 6.0)
    # every cell the line crosses for more than the visiting step (a quarter of a cell) is opened, and no other
    t = torch.linspace(0.0, 6.0, 200001, device=DEVICE)
    pts = o + d * t[:, None]
    inside = (pts.abs() < 1).all(dim=1)
    ijk = torch.floor((pts[inside] + 1) * 8).long().clamp(0, 15)
    lin = (ijk[:, 0] * 16 + ijk[:, 1]) * 16 + ijk[:, 2]
    cells, length = torch.unique(lin, return_counts=True)
    chord = length.float() * 6.0 / 200000
    opened = torch.nonzero(grid.occupied.reshape(-1)).squeeze(1)
    assert set(cells[chord > 2.0 / 16 / 4 + 1e-4].tolist()) <= set(opened.tolist()) <= set(cells.tolist())
    # a camera's hidden cells stay closed
    grid = new_grid([-1, -1, -1, 1, 1, 1], resolution=8, warmup_steps=0)
    grid.mark_invisible_cells(*looking_down_z(), 100, 100)
    grid.update(0, constant(0.0), STEP)
    grid.open_along_rays(
        torch.tensor([[0.1, 0.1, -3.0]], device=DEVICE), torch.tensor([[0.0, 0.0, 1.0]], device=DEVICE), 0.0, 6.0
    )
    seen = grid.density[0, 4, 4] >= 0  # the column's cells in front of the camera
    assert seen.sum() == 3 and torch.equal(grid.occupied[0, 4, 4], seen)
    assert (grid.density[grid.density < 0] == -1).all()


def test_open_along_rays_bad_arguments():
    grid = _emptied()
    o, d = torch.zeros(2, 3, device=DEVICE), torch.ones(2, 3, device=DEVICE)
    with refused("near, far"):
        grid.open_along_rays(o, d, 2.0, 1.0)
    with refused("rays_d"):
        grid.open_along_rays(o, d[:1], 0.0, 1.0)
    with refused("rays_o"):
        grid.open_along_rays(o.double(), d, 0.0, 1.0)


@pytest.mark.parametrize("n_cascades, resolution", [(1, 16), (3, 8)])
def test_open_along_rays_kernel_matches_the_torch_walk(n_cascades, resolution):
    gen = torch.Generator().manual_seed(7)
    n = 400
    # origins outside and inside the box (rays that start within it), some rays missing it, a few
    # parallel to an axis
    o = (torch.rand(n, 3, generator=gen) * 2 - 1) * torch.tensor([5.0, 4.0, 5.0]) * (2 ** (n_cascades - 1))
    d = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen), dim=1)
    d[:20] = torch.eye(3)[torch.arange(20) % 3] * torch.where(torch.arange(20) % 2 == 0, 1.0, -1.0)[:, None]
    o, d = o.to(DEVICE), d.to(DEVICE)
    grid = new_grid([-1, -0.5, -1, 1, 1.5, 1], resolution=resolution, n_cascades=n_cascades)
    spacing = grid._walk_spacing()
    # the second range ends 0.95 of a spacing past its last lattice point, inside the box for many rays:
    # the walk must visit far itself
    for near, far in ((0.0, 12.0), (3.0, 3.0 + (round(2.5 / spacing) + 0.95) * spacing)):
        got = _touched_cells_kernel(grid, o, d, near, far)
        want = _touched_cells_reference(grid, o, d, near, far)
        assert 0 < int(want.sum()) < grid.n_cells
        assert_same_cells(got, want)


def test_open_along_rays_runs_the_kernel_and_the_reference_switch(monkeypatch):
    gen = torch.Generator().manual_seed(3)
    o = (torch.randn(64, 3, generator=gen) * 3).to(DEVICE)
    d = torch.nn.functional.normalize(torch.randn(64, 3, generator=gen), dim=1).to(DEVICE)
    a = _emptied(resolution=16)
    with testing.count_launches() as launches:
        opened = a.open_along_rays(o, d, 0.0, 8.0)
    assert launches == {"open_along_rays.walk": 1}
    monkeypatch.setenv("FASTEV_KERNELS_REFERENCE", "1")
    b = _emptied(resolution=16)
    with testing.count_launches() as launches:
        opened_by_reference = b.open_along_rays(o, d, 0.0, 8.0)
    assert launches == {} and opened > 0
    assert_same_cells(a.occupied, b.occupied)
    if not ON_CUDA:
        assert opened_by_reference == opened
        assert torch.equal(a.density, b.density) and torch.equal(a.bitfield, b.bitfield)


def test_open_along_rays_refuses_non_finite_rays():
    grid = _emptied()
    o = torch.zeros(3, 3, device=DEVICE)
    d = torch.tensor([[1.0, 0.0, 0.0]], device=DEVICE).repeat(3, 1)
    for bad_o, bad_d in (
        (o.clone().index_fill_(0, torch.tensor([1], device=DEVICE), math.nan), d),
        (o, d.clone().index_fill_(0, torch.tensor([2], device=DEVICE), math.inf)),
    ):
        with refused("rays_o, rays_d"):
            grid.open_along_rays(bad_o, bad_d, 0.0, 3.0)
    assert grid.occupancy_fraction() == 0.0


def test_query_uses_the_finest_cascade():
    grid = new_grid([0, 0, 0, 2, 2, 2], resolution=4, n_cascades=2)
    grid.density.zero_()
    grid.density[1, 0, 0, 0] = 1.0  # cascade 1 covers [-1, 3]^3, cell size 1
    grid.density[0, 3, 3, 3] = 1.0  # cascade 0 covers [0, 2]^3, cell size 0.5
    grid._rebuild()
    pts = torch.tensor(
        [[-0.5, -0.5, -0.5], [1.75, 1.75, 1.75], [1.25, 1.75, 1.75], [3.5, 0.0, 0.0], [0.25, 0.25, 0.25]], device=DEVICE
    )
    assert grid.query(pts).tolist() == [True, True, False, False, False]


def test_a_ball_is_occupied_inside_and_empty_outside_after_the_warmup():
    """Updates through the warm-up (every cell queried) and two after it (the occupied cells and as many
    random ones), two cascades: the points of the ball stay occupied, those outside it and beyond the
    finest cascade do not."""
    grid = new_grid([-1, -1, -1, 1, 1, 1], resolution=32, n_cascades=2)
    for step in range(grid.warmup_steps + 2):
        grid.update(step, sphere_sigma(), step_size=0.01)
    inside = grid.query(torch.tensor([[0.0, 0, 0], [0.1, -0.2, 0.1]], device=DEVICE))
    outside = grid.query(torch.tensor([[0.9, 0.9, 0.9], [1.8, 0, 0]], device=DEVICE))
    assert inside.tolist() == [True, True] and outside.tolist() == [False, False]
    assert 0.01 < grid.occupancy_fraction() < 0.1


def test_state_dict_round_trip():
    grid = new_grid([-1, -1, -1, 1, 1, 1], resolution=8)
    grid.update(0, sphere_sigma(), STEP)
    other = new_grid([-1, -1, -1, 1, 1, 1], resolution=8)
    other.load_state_dict(grid.state_dict())
    for name in ("density", "occupied", "bitfield"):
        assert torch.equal(getattr(other, name), getattr(grid, name))


def test_bad_arguments():
    with pytest.raises(ValueError):
        new_grid([1, -1, -1, -1, 1, 1])
    with pytest.raises(ValueError):
        new_grid([-1, -1, -1, 1, 1, 1], resolution=7)
    with pytest.raises(ValueError):
        new_grid([-1, -1, -1, 1, 1, 1], resolution=6, n_cascades=2)
    grid = new_grid([-1, -1, -1, 1, 1, 1], resolution=8)
    with pytest.raises(ValueError, match="density_fn"):
        grid.update(0, lambda x: torch.zeros(3, device=x.device), STEP)
    K, c2w = looking_down_z()
    with refused("c2w"):
        grid.mark_invisible_cells(K, c2w[0], 100, 100)
    with refused("K"):
        grid.mark_invisible_cells(K.double(), c2w, 100, 100)
