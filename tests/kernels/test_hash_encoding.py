"""Tests of fastev_kernels.hash_encoding: Taichi kernel vs torch reference, index rules, edges."""

import doctest
import math

import numpy as np
import pytest
import torch

from fastev_kernels import hash_encoding, testing
from fastev_kernels.hash_encoding import HashGridEncoding, _hash_encode_reference, hash_encode
from kernel_support import DEVICE, ON_CUDA, close_scaled, no_further_than_float32, refused

# 2**10 rows: levels with res <= 9 are dense ((res+1)**3 <= 1024), the others hashed
RESOLUTIONS = [2, 7, 9, 10, 31, 64]
TABLE_ROWS = 2**10


def _inputs(n_points=2000, n_features=2, seed=0, outside=True):
    gen = torch.Generator().manual_seed(seed)
    table = torch.empty(len(RESOLUTIONS), TABLE_ROWS, n_features).uniform_(-1.0, 1.0, generator=gen)
    positions = torch.rand(n_points, 3, generator=gen)
    if outside:
        positions = positions * 1.4 - 0.2
    return positions.to(DEVICE), table.to(DEVICE), torch.tensor(RESOLUTIONS, dtype=torch.int32, device=DEVICE)


def _border_positions():
    """Points at 0, at 1, on cell borders of several levels, and outside the unit cube."""
    return torch.tensor(
        [
            [0.0, 0.0, 0.0],
            [1.0, 1.0, 1.0],
            [0.0, 1.0, 0.5],
            [1.0, 0.0, 0.25],
            [1 / 2, 1 / 7, 3 / 9],
            [5 / 31, 16 / 64, 1 / 10],
            [0.5, 0.5, 0.5],
            [0.25, 0.75, 0.125],
            [-0.3, 0.5, 1.7],
            [2.0, -1.0, 0.5],
            [1.0 + 1e-6, -1e-6, 0.5],
        ],
        device=DEVICE,
    )


def _table_and_position_grads(fn, positions, table, resolutions, grad_out):
    positions = positions.clone().requires_grad_(True)
    table = table.clone().requires_grad_(True)
    out = fn(positions, table, resolutions)
    grad_table, grad_positions = torch.autograd.grad(out, [table, positions], grad_out)
    return out, grad_table, grad_positions


_close = close_scaled  # fp32, scaled by the magnitude (position grads sum many terms of size ~res)


@pytest.mark.parametrize("n_features", [1, 2, 4])
def test_forward_and_backward_match_reference(n_features):
    positions, table, resolutions = _inputs(n_features=n_features)
    positions = torch.cat([_border_positions(), positions])
    grad_out = torch.randn(positions.shape[0], len(RESOLUTIONS) * n_features, device=DEVICE)
    out, g_table, g_pos = _table_and_position_grads(hash_encode, positions, table, resolutions, grad_out)
    ref, r_table, r_pos = _table_and_position_grads(_hash_encode_reference, positions, table, resolutions, grad_out)
    assert out.shape == (positions.shape[0], len(RESOLUTIONS) * n_features)
    torch.testing.assert_close(out, ref)
    _close(g_table, r_table)
    _close(g_pos, r_pos)


@pytest.mark.parametrize("kind", [pytest.param("by_level", marks=pytest.mark.cpu_only("the CPU's backward")), "atomic"])
def test_table_only_backward_without_position_grad(kind):
    """Both table-only backwards: the CPU's one task per level (plain adds) and the atomic one the
    GPU runs (forced on the CPU); the launch counts say which ran."""
    positions, table, resolutions = _inputs()
    positions = torch.cat([_border_positions(), positions])
    table = table.requires_grad_(True)
    grad_out = torch.randn(positions.shape[0], len(RESOLUTIONS) * 2, device=DEVICE)
    with testing.hash_cpu_backward(kind), testing.count_launches() as launches:
        (g_table,) = torch.autograd.grad(hash_encode(positions, table, resolutions), [table], grad_out)
    assert launches["hash_encode.backward"] == 1
    assert launches["hash_encode.backward_by_level"] == int(kind == "by_level")
    (r_table,) = torch.autograd.grad(_hash_encode_reference(positions, table, resolutions), [table], grad_out)
    _close(g_table, r_table)


@pytest.mark.cpu_only("the CPU's backward by level (CUDA's atomics add in any order)")
def test_by_level_backward_is_bitwise_repeatable():
    """One task per level sums a level's points in order: every run gives the same bits."""
    positions, table, resolutions = _inputs(n_points=5000)
    table = table.requires_grad_(True)
    grad_out = torch.randn(positions.shape[0], len(RESOLUTIONS) * 2)
    grads = [torch.autograd.grad(hash_encode(positions, table, resolutions), [table], grad_out)[0] for _ in range(3)]
    assert all(torch.equal(grads[0], g) for g in grads[1:])


def test_kernel_is_what_runs_unless_reference_is_forced(monkeypatch):
    positions, table, resolutions = _inputs(n_points=64)
    table.requires_grad_(True)
    with testing.count_launches() as launches:
        kernel_out = hash_encode(positions, table, resolutions)
        kernel_out.sum().backward()
    assert (launches["hash_encode.forward"], launches["hash_encode.backward"]) == (1, 1)
    monkeypatch.setenv("FASTEV_KERNELS_REFERENCE", "1")
    with testing.count_launches() as launches:
        forced = hash_encode(positions, table, resolutions)
    assert launches == {}
    assert forced.grad_fn is not None and "Backward" in type(forced.grad_fn).__name__
    _close(forced, kernel_out.detach())  # the switch gives what the kernel gave


@pytest.mark.cpu_only(
    "exact row numbers need p * res - cell exactly 0 at a vertex, which a GPU's fused "
    "multiply-add may make a tiny weight (CUDA's rows are held to the reference)"
)
def test_vertex_rows_follow_dense_and_hash_rules():
    """Each row holds its own index: at a grid vertex the output is that vertex's row number."""
    rows = 2**19
    resolutions = [16, 79, 80, 128, 2048]  # 80**3 <= 2**19 < 81**3: res 79 is dense, 80 hashed
    table = torch.arange(rows, dtype=torch.float32).repeat(len(resolutions), 1)[..., None].contiguous()
    res_t = torch.tensor(resolutions, dtype=torch.int32)
    gen = np.random.default_rng(1)
    for level, res in enumerate(resolutions):
        vertices = gen.integers(0, res + 1, size=(2000, 3))
        vertices[:3] = [[0, 0, 0], [res, res, res], [res, 0, res]]
        positions = torch.from_numpy(vertices / res).float()
        exact = (positions * res == torch.from_numpy(vertices).float()).all(dim=1)  # fp32 hits the vertex
        assert exact[:3].all() and exact.sum() > 100
        vertices, positions = vertices[exact.numpy()], positions[exact]
        out = hash_encode(positions, table, res_t)[:, level]
        v = vertices.astype(np.uint32)
        if (res + 1) ** 3 <= rows:
            expected = v[:, 0] + v[:, 1] * (res + 1) + v[:, 2] * (res + 1) ** 2
        else:
            with np.errstate(over="ignore"):  # uint32 wrap-around is the hash's arithmetic
                h = v[:, 0] ^ (v[:, 1] * np.uint32(2654435761)) ^ (v[:, 2] * np.uint32(805459861))
            expected = h % np.uint32(rows)
        np.testing.assert_array_equal(out.numpy(), expected.astype(np.float32))


def test_clamping_and_cube_corners():
    positions, table, resolutions = _inputs(n_points=500)
    clamped = positions.clamp(0.0, 1.0)
    torch.testing.assert_close(hash_encode(positions, table, resolutions), hash_encode(clamped, table, resolutions))
    # the origin is vertex (0, 0, 0): row 0 at every level, dense or hashed
    at_origin = hash_encode(torch.zeros(1, 3, device=DEVICE), table, resolutions).view(len(RESOLUTIONS), -1)
    torch.testing.assert_close(at_origin, table[:, 0])


def test_position_grad_is_zero_along_clamped_axes():
    positions, table, resolutions = _inputs(n_points=4)
    positions = torch.tensor([[-0.5, 0.3, 0.6], [0.2, 1.5, 0.4], [0.41, 0.52, 0.63], [2.0, -1.0, 3.0]], device=DEVICE)
    positions.requires_grad_(True)
    out = hash_encode(positions, table, resolutions)
    (grad,) = torch.autograd.grad(out, positions, torch.ones_like(out))
    outside = (positions < 0) | (positions > 1)
    assert torch.all(grad[outside] == 0)
    assert torch.all(grad[~outside] != 0)


def test_gradient_is_written_once_into_the_parameter():
    enc = HashGridEncoding(
        n_levels=3, n_features=2, log2_table_size=10, base_resolution=4, finest_resolution=32, init_scale=1.0
    ).to(DEVICE)
    positions = _inputs(n_points=300)[0]
    enc(positions).square().sum().backward()
    table = enc.table.detach().clone().requires_grad_(True)
    _hash_encode_reference(positions, table, enc.resolutions).square().sum().backward()
    _close(enc.table.grad, table.grad)


def test_gradcheck_reference_float64():
    gen = torch.Generator().manual_seed(3)
    table = torch.randn(3, 2**6, 2, dtype=torch.float64, generator=gen).to(DEVICE).requires_grad_(True)
    positions = (torch.rand(6, 3, dtype=torch.float64, generator=gen) * 0.9 + 0.05).to(DEVICE).requires_grad_(True)
    resolutions = torch.tensor([2, 5, 11], dtype=torch.int32, device=DEVICE)  # 2**6 rows: 1 dense (2^3), 2 hashed
    assert torch.autograd.gradcheck(lambda p, t: _hash_encode_reference(p, t, resolutions), (positions, table))


def test_empty_batch():
    _, table, resolutions = _inputs()
    table.requires_grad_(True)
    out = hash_encode(torch.zeros(0, 3, device=DEVICE), table, resolutions)
    assert out.shape == (0, len(RESOLUTIONS) * 2)
    out.sum().backward()
    assert torch.all(table.grad == 0)


def test_default_module_resolutions_and_init():
    enc = HashGridEncoding(log2_table_size=12)
    growth = math.exp((math.log(2048) - math.log(16)) / 15)
    assert enc.resolutions.dtype == torch.int32 and enc.resolutions.shape == (16,)
    assert enc.resolutions[0].item() == 16 and enc.resolutions[-1].item() == 2048
    expected = [math.floor(16 * growth**level + 1e-6) for level in range(16)]
    assert enc.resolutions.tolist() == expected
    assert enc.out_dim == 32 and enc.table.shape == (16, 2**12, 2)
    assert enc.table.abs().max().item() <= 1e-4 and enc.table.std().item() > 1e-5
    assert "resolutions" in dict(enc.named_buffers()) and "table" in dict(enc.named_parameters())
    assert enc.to(DEVICE)(torch.rand(7, 3, device=DEVICE)).shape == (7, 32)
    assert HashGridEncoding(n_levels=1, base_resolution=8).resolutions.tolist() == [8]


@pytest.mark.parametrize(
    "make, name",
    [
        (lambda p, t, r: (p.double(), t, r), "positions"),
        (lambda p, t, r: (p[:, :2].contiguous(), t, r), "positions"),
        (lambda p, t, r: (p.t().contiguous().t(), t, r), "positions"),
        (lambda p, t, r: (p, t[:, :1000].contiguous(), r), "table"),
        (lambda p, t, r: (p, t[0], r), "table"),
        (lambda p, t, r: (p, t.to("meta"), r), "table"),
        (lambda p, t, r: (p, t, r.long()), "resolutions"),
        (lambda p, t, r: (p, t, r[:-1].contiguous()), "resolutions"),
    ],
)
def test_bad_inputs_raise(make, name):
    args = make(*_inputs(n_points=16))
    with refused(name):
        hash_encode(*args)


def test_index_overflow_is_refused():
    positions = torch.empty(2**26, 3, device="meta")
    table = torch.empty(16, 2**10, 2, device="meta")
    resolutions = torch.empty(16, dtype=torch.int32, device="meta")
    with refused("positions"):
        hash_encode(positions, table, resolutions)


@pytest.mark.cpu_only("the examples' tensors are CPU tensors")
def test_docstring_examples_run():
    result = doctest.testmod(hash_encoding, raise_on_error=False)
    assert result.attempted > 0 and result.failed == 0


def test_backward_of_ray_ordered_points_matches_reference():
    """Samples along rays, in order: runs of points share a cell at the coarse levels, and their
    gradients reach the table summed (one add per run); the result must not change."""
    gen = torch.Generator().manual_seed(5)
    origins, dirs = torch.rand(6, 1, 3, generator=gen), torch.randn(6, 1, 3, generator=gen)
    t = torch.linspace(0.0, 0.6, 37)[None, :, None]
    positions = (origins + t * dirs * 0.5).reshape(-1, 3).clamp(0.0, 1.0).to(DEVICE)  # 222 points, ray by ray
    table = torch.randn(3, 2**10, 2, generator=gen).to(DEVICE)
    res = torch.tensor([2, 5, 40], dtype=torch.int32, device=DEVICE)
    grad_out = torch.randn(positions.shape[0], 6, generator=gen).to(DEVICE)
    for fn in (hash_encode, _hash_encode_reference):
        tab, pos = table.clone().requires_grad_(True), positions.clone().requires_grad_(True)
        (fn(pos, tab, res) * grad_out).sum().backward()
        if fn is hash_encode:
            got = (tab.grad, pos.grad)
        else:
            want = (tab.grad, pos.grad)
    torch.testing.assert_close(got[0], want[0], rtol=1e-5, atol=1e-5)
    if ON_CUDA:  # the GPU may fuse p * res - cell (see the float64 test below): scaled, as there
        _close(got[1], want[1])
    else:
        torch.testing.assert_close(got[1], want[1], rtol=1e-4, atol=1e-4)
    # the table-only backward (one task per level on the CPU) merges the same runs
    tab = table.clone().requires_grad_(True)
    (hash_encode(positions, tab, res) * grad_out).sum().backward()
    torch.testing.assert_close(tab.grad, want[0], rtol=1e-5, atol=1e-5)


def test_half_reads_match_the_rounded_reference_with_float32_gradients():
    """half_reads: the forward interpolates the table rounded to float16 (so it differs from the
    float32 forward by that rounding), the table gradient is the float32 one, and the position
    gradient takes the rounded values, all as the straight-through reference."""
    positions, table, resolutions = _inputs(n_features=2)
    positions = torch.cat([_border_positions(), positions])
    grad_out = torch.randn(positions.shape[0], len(RESOLUTIONS) * 2, device=DEVICE)

    def half(fn):
        return lambda p, t, r: fn(p, t, r, True)

    out, g_table, g_pos = _table_and_position_grads(half(hash_encode), positions, table, resolutions, grad_out)
    ref, r_table, r_pos = _table_and_position_grads(
        half(_hash_encode_reference), positions, table, resolutions, grad_out
    )
    torch.testing.assert_close(out, ref)
    _close(g_table, r_table)
    _close(g_pos, r_pos)
    assert g_table.dtype == torch.float32 and out.dtype == torch.float32
    full = hash_encode(positions, table, resolutions)
    gap = (out - full).abs().max().item()
    assert 1e-5 < gap < 2e-3  # float16 rounding of values in [-1, 1] (2**-11 relative), no more
    # the table gradient does not depend on the values read: equal to the float32 forward's (the
    # same backward kernel, the one that also gives the positions' gradient)
    _, g32, _ = _table_and_position_grads(hash_encode, positions, table, resolutions, grad_out)
    if ON_CUDA:  # equal up to the order of CUDA's atomic adds
        _close(g_table, g32)
    else:
        torch.testing.assert_close(g_table, g32, rtol=0, atol=0)


def test_half_reads_module_option_runs_the_kernel():
    enc = HashGridEncoding(n_levels=3, log2_table_size=10, finest_resolution=32, init_scale=1.0, half_reads=True).to(
        DEVICE
    )
    x = torch.rand(50, 3, device=DEVICE)
    with testing.count_launches() as launches:
        out = enc(x)
    assert launches["hash_encode.forward"] == 1
    torch.testing.assert_close(out, _hash_encode_reference(x, enc.table, enc.resolutions, True))
    assert "half_reads=True" in repr(enc)


@pytest.mark.parametrize("half_reads", [False, True])
def test_fine_levels_against_a_float64_reference(half_reads):
    """Instant-NGP's 16 levels up to 2048 cells per axis. There the float32 reference is no exact
    yardstick: its trilinear weights come from p * res - cell rounded to float32 (at res ~2000 a weight
    moves by ~1e-4), which a GPU may fuse into one exact operation. So both float32 results are held to a
    float64 reference, the kernel no further from it than the float32 reference (+ 10 %): the table's
    gradient everywhere (+ 1e-5 of its largest value: atomics add in any order), the positions' off cell
    borders, where d(output)/d(position) jumps and a point within rounding of a border may fall in the
    other cell. ``half_reads``: the forward reads the table rounded to float16, the gradients stay float32
    (the float64 reference rounds alike)."""
    gen = torch.Generator().manual_seed(0)
    # a small table: the hashed levels collide more, which changes no rounding
    enc = HashGridEncoding(log2_table_size=14)
    with torch.no_grad():
        enc.table.uniform_(-1.0, 1.0, generator=gen)
    enc = enc.to(DEVICE)
    x = torch.rand(4096, 3, generator=gen) * 1.2 - 0.1  # some points outside the unit cube
    x[:4] = torch.tensor([[0.0, 0, 0], [1, 1, 1], [0.5, 0.25, 1.0], [1 / 16, 2 / 16, 3 / 16]])
    x = x.to(DEVICE)
    x1, x2 = x.clone().requires_grad_(), x.clone().requires_grad_()
    out = hash_encode(x1, enc.table, enc.resolutions, half_reads)
    ref = _hash_encode_reference(x2, enc.table, enc.resolutions, half_reads)
    g = torch.randn(out.shape, generator=gen).to(DEVICE)
    gt, gp = torch.autograd.grad(out, [enc.table, x1], g)
    rt, rp = torch.autograd.grad(ref, [enc.table, x2], g)
    _close(out, ref)
    x64, t64 = x.double().requires_grad_(), enc.table.detach().double().requires_grad_()
    rt64, rp64 = torch.autograd.grad(
        _hash_encode_reference(x64, t64, enc.resolutions, half_reads), [t64, x64], g.double()
    )
    no_further_than_float32(gt, rt, rt64, 1e-5 * max(1.0, rt64.abs().max().item()), "grad table")
    p = x.clamp(0.0, 1.0)
    near = torch.zeros_like(p, dtype=torch.bool)
    for res in enc.resolutions.tolist():
        f = p * float(res)
        near |= (f - torch.round(f)).abs() < 1e-3
    off = ~near.any(dim=1)
    assert off.sum() > 1000
    no_further_than_float32(gp[off], rp[off], rp64[off], 1e-6, "grad positions (off cell borders)")
    if half_reads:  # the float16 reads are there: the forward moved from the float32 one, by their rounding
        gap = (out - hash_encode(x, enc.table, enc.resolutions)).abs().max().item()
        assert 1e-5 < gap < 2e-3


def test_the_float64_yardstick_fails_a_wrong_gradient():
    """no_further_than_float32 (the test above) passes the float32 reference itself, with its own error
    against float64 (> 0: float32 rounds), and fails a table gradient with one entry off by 1 % of the largest."""
    gen = torch.Generator().manual_seed(0)
    enc = HashGridEncoding(n_levels=4, log2_table_size=10, finest_resolution=256, init_scale=1.0).to(DEVICE)
    x = torch.rand(512, 3, generator=gen).to(DEVICE)
    g = torch.randn(512, enc.out_dim, generator=gen).to(DEVICE)
    (rt,) = torch.autograd.grad(_hash_encode_reference(x, enc.table, enc.resolutions), [enc.table], g)
    t64 = enc.table.detach().double().requires_grad_()
    (rt64,) = torch.autograd.grad(_hash_encode_reference(x.double(), t64, enc.resolutions), [t64], g.double())
    atol = 1e-5 * max(1.0, rt64.abs().max().item())
    err = no_further_than_float32(rt, rt, rt64, atol, "t")
    assert err == (rt.double() - rt64).abs().max().item() > 0
    wrong = rt.clone()
    wrong.view(-1)[123] += 1e-2 * rt.abs().max()
    with pytest.raises(AssertionError, match="t: kernel .* from the float64 reference"):
        no_further_than_float32(wrong, rt, rt64, atol, "t")
