"""Multi-resolution hash encoding (Instant-NGP), one Taichi launch for all points and levels.

Level ``l`` lays a grid of ``res_l`` cells per axis over the unit cube, i.e. ``(res_l + 1)**3``
vertices. A vertex ``(x, y, z)`` owns one row of that level's feature table:

- dense levels, where ``(res_l + 1)**3 <= table_size``: row ``x + y*(res_l+1) + z*(res_l+1)**2``;
- hashed levels: row ``(x*1 ^ y*2654435761 ^ z*805459861) mod table_size``, products in
  uint32 arithmetic (``table_size`` is a power of two, so the modulo is a bit mask).

A point's feature at one level is the trilinear interpolation of its cell's 8 corner rows.
Positions are clamped to ``[0, 1]``; a point at 1 lies in the last cell (local coordinate 1). A
point with a non-finite coordinate (NaN or +-inf; rejected unless the value checks are off,
``fastev_kernels.value_checks``) has NaN features, adds nothing to the table's gradient and gets a
NaN position gradient; the kernels test its float bits (exponent all ones: one integer comparison a
point, which fast math cannot fold away) and read cell 0 for it, so it reads no memory out of bounds.

The backward pass scatters (atomic adds) into a fresh zero tensor that it returns, one add per
corner for each run of consecutive points in one cell (a thread takes 8 consecutive points of one
level), and, when ``positions.requires_grad``, also returns the gradient of the trilinear weights
with respect to the positions (zero along an axis where the position was clamped). It is
differentiable once (no double backward). On the CPU, when the positions need no gradient, the
backward runs one task per level over all its points in order instead (no atomics: a level's rows
belong to that level alone; about half the time on two cores, and the same sums in the same order
on every run).
"""

import functools
import math
import weakref

import torch
from torch import Tensor

from . import testing
from .backend import (
    F32_NAN_BITS,
    KernelInputError,
    check_int,
    check_tensor,
    check_values,
    detached,
    ensure_taichi,
    first_order_backward,
    force_reference,
    taichi_nonfinite_row,
    value_checks_enabled,
)
from .taichi_launch import planned

__all__ = ["hash_encode", "HashGridEncoding"]

_PRIME_Y = 2654435761
_PRIME_Z = 805459861

# consecutive points per backward thread (per level): their corner gradients are summed in registers
# while they stay in one cell, before the atomic adds into the table
_BACKWARD_RUN = 8


@functools.cache
def _max_dense_side(table_size: int) -> int:
    """Largest vertex count per axis ``s`` with ``s**3 <= table_size`` (exact integers)."""
    side = round(table_size ** (1.0 / 3.0))
    while side**3 > table_size:
        side -= 1
    while (side + 1) ** 3 <= table_size:
        side += 1
    return side


MAX_RESOLUTION = 1 << 24  # cells per axis of a level at most

# resolutions tensors whose range check passed: (data_ptr, device, version, shape) -> weak reference to the
# tensor. The check stays on whatever value_checks says (a kernel cannot clamp a resolution cheaply: it
# sizes the dense levels' rows), and a module hands the same buffer on every call, so it is reduced once;
# an in-place change bumps the tensor's version, and another tensor is another key (or not the same object)
_checked_resolutions: dict[tuple, weakref.ref] = {}
_MAX_CHECKED = 64


def _resolutions_key(resolutions: Tensor) -> tuple | None:
    """The cache key of a resolutions tensor; None for an inference tensor (no version counter: checked
    on every call)."""
    if resolutions.is_inference():
        return None
    return resolutions.data_ptr(), resolutions.device, resolutions._version, tuple(resolutions.shape)


def _check_inputs(positions: Tensor, table: Tensor, resolutions: Tensor) -> None:
    check_tensor("positions", positions, dtype=torch.float32, shape=(None, 3))
    check_tensor("table", table, dtype=torch.float32, shape=(None, None, None), device=positions.device)
    n_levels, table_size, n_features = table.shape
    check_tensor("resolutions", resolutions, dtype=torch.int32, shape=(n_levels,), device=positions.device)
    if n_levels < 1 or n_features < 1:
        raise KernelInputError(f"table: expected at least one level and one feature, got {list(table.shape)}")
    if table_size < 1 or table_size & (table_size - 1):
        raise KernelInputError(f"table: expected a power-of-two table size (dim 1), got {table_size}")
    if table.numel() >= 2**31:
        raise KernelInputError(
            f"table: expected fewer than 2**31 entries (the kernels' indices are 32-bit), got {table.numel()}"
        )
    if positions.shape[0] * n_levels * n_features >= 2**31:
        raise KernelInputError(
            f"positions: expected fewer than 2**31 outputs (the kernels' indices are 32-bit), got "
            f"{positions.shape[0]} points x {n_levels * n_features} outputs; encode in chunks"
        )
    key = _resolutions_key(resolutions)
    ref = _checked_resolutions.get(key) if key is not None else None
    known = ref is not None and ref() is resolutions
    checks = []
    if not known:
        checks.append(
            (
                ~((resolutions >= 1) & (resolutions <= MAX_RESOLUTION)).all(),
                f"resolutions: expected cells per axis in [1, {MAX_RESOLUTION}] (2**24: grid coordinates "
                "stay exact in float32)",
            )
        )
    if value_checks_enabled():
        checks.append(
            (~torch.isfinite(positions).all(), "positions: expected finite values (NaN or inf has no cell to read)")
        )
    if checks:
        check_values(*checks)
    if not known and key is not None:
        if len(_checked_resolutions) >= _MAX_CHECKED:
            _checked_resolutions.clear()
        _checked_resolutions[key] = weakref.ref(resolutions)


@functools.cache
def _kernels(n_features: int, position_grad: bool, half_reads: bool = False):
    """Forward and backward Taichi kernels for ``n_features`` features per level.

    ``position_grad`` compiles the backward that also returns the gradient of the positions;
    ``half_reads`` a forward that reads a float16 copy of the table (half the bytes per corner, so
    twice the rows fit a cache) and interpolates in float32 (the backward always takes the float32 table).
    Forward threads run over (level, point) pairs, backward threads over (level, run of
    ``_BACKWARD_RUN`` consecutive points; the third kernel, the CPU's table-only backward: one run of
    all points per level), level-major, so that a warp shares one level (no
    divergence between dense and hashed levels, coalesced position reads). Features are written
    to (and their gradients read from) a feature-major ``[L*F, N]`` buffer, so that the threads of
    a warp touch consecutive addresses, as tiny-cuda-nn does; the public op hands out its
    transpose, a ``[N, L*F]`` view that matrix products take without a copy. The table is read as
    ``[L, T]`` rows of F-vectors (one vector load per corner instead of F scalar loads).
    """
    import taichi as ti

    F = n_features
    row_t = ti.types.vector(F, ti.f32)  # one table row: the F features of a vertex, loaded as one vector
    read_t = ti.types.vector(F, ti.f16) if half_reads else row_t  # the forward's rows
    nonfinite_row = taichi_nonfinite_row()

    @ti.func
    def locate(positions: ti.template(), point, res):
        """Cell (integer corner 0) and local coordinates in [0, 1] of a clamped position, and whether
        the position is not finite (then it reads cell 0: no out-of-bounds row)."""
        bad = nonfinite_row(positions, point, 3)
        p = ti.Vector([0.0, 0.0, 0.0])
        if not bad:
            p = ti.math.clamp(ti.Vector([positions[point, 0], positions[point, 1], positions[point, 2]]), 0.0, 1.0)
        scaled = p * ti.cast(res, ti.f32)
        cell = ti.min(ti.cast(ti.floor(scaled), ti.i32), res - 1)
        return cell, scaled - ti.cast(cell, ti.f32), bad

    @ti.func
    def nan_if(bad, v):
        """``v``, or NaN where ``bad`` (an integer select: no float operation for fast math to drop)."""
        return ti.bit_cast(ti.select(bad, F32_NAN_BITS, ti.bit_cast(v, ti.i32)), ti.f32)

    @ti.func
    def thread_cell(i, positions: ti.template(), resolutions: ti.template(), max_dense_side):
        """Thread ``i``'s level and point (level-major), the level's resolution, vertices per side,
        whether it is dense, and the point's cell and local coordinates there."""
        n_points = positions.shape[0]
        level = i // n_points
        point = i - level * n_points
        res = resolutions[level]
        side = res + 1
        cell, frac, bad = locate(positions, point, res)
        return level, point, res, side, side <= max_dense_side, cell, frac, bad

    @ti.func
    def vertex_row(cell, corner: ti.template(), side, dense, mask):
        """Table row of corner ``corner`` (bit 0: +x, bit 1: +y, bit 2: +z) of ``cell``."""
        x = cell[0] + (corner & 1)
        y = cell[1] + ((corner >> 1) & 1)
        z = cell[2] + ((corner >> 2) & 1)
        row = 0
        if dense:
            row = x + side * (y + side * z)
        else:
            h = ti.cast(x, ti.u32) ^ (ti.cast(y, ti.u32) * ti.u32(_PRIME_Y)) ^ (ti.cast(z, ti.u32) * ti.u32(_PRIME_Z))
            row = ti.cast(h & mask, ti.i32)
        return row

    @ti.func
    def axis_weights(frac, corner: ti.template()):
        """The three 1-D linear weights (x, y, z) of ``corner`` at local coordinates ``frac``."""
        wx = frac[0] if corner & 1 else 1.0 - frac[0]
        wy = frac[1] if corner & 2 else 1.0 - frac[1]
        wz = frac[2] if corner & 4 else 1.0 - frac[2]
        return wx, wy, wz

    @ti.kernel
    def forward(
        positions: ti.types.ndarray(dtype=ti.f32, ndim=2),
        table: ti.types.ndarray(dtype=read_t, ndim=2),
        resolutions: ti.types.ndarray(dtype=ti.i32, ndim=1),
        max_dense_side: ti.i32,
        out_t: ti.types.ndarray(dtype=ti.f32, ndim=2),
    ):
        mask = ti.cast(table.shape[1] - 1, ti.u32)
        for i in range(table.shape[0] * positions.shape[0]):
            level, point, res, side, dense, cell, frac, bad = thread_cell(i, positions, resolutions, max_dense_side)
            feat = ti.Vector.zero(ti.f32, F)
            for corner in ti.static(range(8)):
                row = vertex_row(cell, corner, side, dense, mask)
                wx, wy, wz = axis_weights(frac, corner)
                feat += (wx * wy * wz) * ti.cast(table[level, row], ti.f32)
            for f in ti.static(range(F)):
                out_t[level * F + f, point] = nan_if(bad, feat[f])

    @ti.func
    def add_corners(
        grad_table: ti.template(), level, cell, side, dense, mask, acc: ti.template(), atomic: ti.template()
    ):
        """Add the 8 accumulated corner gradients ``acc`` (rows of [8, F]) of ``cell``: atomically,
        or (``atomic`` False, where one thread owns the level) as a plain read and write."""
        for corner in ti.static(range(8)):
            row = vertex_row(cell, corner, side, dense, mask)
            add = ti.Vector([acc[corner, f] for f in ti.static(range(F))])
            if ti.static(atomic):
                grad_table[level, row] += add
            else:
                grad_table[level, row] = grad_table[level, row] + add

    @ti.func
    def accumulate(acc: ti.template(), frac, g):
        """``acc[corner] += w_corner(frac) * g`` for the 8 corners (the table's gradient of one point)."""
        for corner in ti.static(range(8)):
            wx, wy, wz = axis_weights(frac, corner)
            for f in ti.static(range(F)):
                acc[corner, f] += (wx * wy * wz) * g[f]

    def make_backward(by_level: bool):
        """The backward kernel; ``by_level`` (table only, the CPU's): one task per level over all
        points (``run_len`` = N), plain adds, since no other thread writes that level's rows."""
        block_dim = 1 if by_level else None  # by level: each level its own CPU task
        atomic = not by_level
        with_positions = position_grad and not by_level

        @ti.kernel
        def backward(
            positions: ti.types.ndarray(dtype=ti.f32, ndim=2),
            table: ti.types.ndarray(dtype=row_t, ndim=2),
            resolutions: ti.types.ndarray(dtype=ti.i32, ndim=1),
            max_dense_side: ti.i32,
            run_len: ti.i32,
            grad_out_t: ti.types.ndarray(dtype=ti.f32, ndim=2),
            grad_table: ti.types.ndarray(dtype=row_t, ndim=2),
            grad_positions: ti.types.ndarray(dtype=ti.f32, ndim=2),
        ):
            mask = ti.cast(table.shape[1] - 1, ti.u32)
            n_points = positions.shape[0]
            n_runs = (n_points + run_len - 1) // run_len
            ti.loop_config(block_dim=block_dim)
            for i in range(table.shape[0] * n_runs):
                # thread = (level, run_len consecutive points), level-major; while consecutive points stay
                # in one cell their corner gradients add up in registers and reach the table in one add
                # per corner (ray samples in order share the coarse levels' cells)
                level = i // n_runs
                first = (i - level * n_runs) * run_len
                res = resolutions[level]
                side = res + 1
                dense = side <= max_dense_side
                acc = ti.Matrix.zero(ti.f32, 8, F)
                held = ti.Vector([-1, -1, -1])
                for point in range(first, ti.min(first + run_len, n_points)):
                    cell, frac, bad = locate(positions, point, res)
                    if bad:  # a non-finite position: no table gradient, a NaN position gradient
                        if ti.static(with_positions):
                            for d in ti.static(range(3)):
                                grad_positions[point, d] = ti.bit_cast(F32_NAN_BITS, ti.f32)
                        continue
                    if held[0] >= 0 and (cell != held).any():
                        add_corners(grad_table, level, held, side, dense, mask, acc, atomic)
                        acc = ti.Matrix.zero(ti.f32, 8, F)
                    held = cell
                    g = ti.Vector([grad_out_t[level * F + f, point] for f in ti.static(range(F))])
                    accumulate(acc, frac, g)
                    if ti.static(with_positions):
                        dfrac = ti.Vector.zero(ti.f32, 3)
                        for corner in ti.static(range(8)):
                            wx, wy, wz = axis_weights(frac, corner)
                            row = vertex_row(cell, corner, side, dense, mask)
                            gdot = g.dot(table[level, row])
                            sx = 1.0 if corner & 1 else -1.0
                            sy = 1.0 if corner & 2 else -1.0
                            sz = 1.0 if corner & 4 else -1.0
                            dfrac += gdot * ti.Vector([sx * wy * wz, wx * sy * wz, wx * wy * sz])
                        scale = ti.cast(res, ti.f32)
                        for d in ti.static(range(3)):
                            p = positions[point, d]
                            if 0.0 <= p and p <= 1.0:
                                # Taichi makes += in a parallel loop atomic: the levels of a point add
                                # into one row (float32 rounding differs from the reference's sum order:
                                # tests/kernels/test_hash_encoding.py, its float64 test)
                                grad_positions[point, d] += dfrac[d] * scale
                if held[0] >= 0:
                    add_corners(grad_table, level, held, side, dense, mask, acc, atomic)

        return backward

    return planned(forward, make_backward(False), make_backward(True))


class _HashEncode(torch.autograd.Function):
    @staticmethod
    def forward(ctx, positions: Tensor, table: Tensor, resolutions: Tensor, half_reads: bool) -> Tensor:
        positions, table, resolutions = detached(positions), detached(table), detached(resolutions)
        n_levels, table_size, n_features = table.shape
        ensure_taichi(positions.device)
        forward_kernel = _kernels(n_features, False, half_reads)[0]
        out_t = torch.empty(n_levels * n_features, positions.shape[0], dtype=torch.float32, device=positions.device)
        if positions.shape[0] > 0:
            rows = table.half() if half_reads else table  # one cast per call: [L, T, F] float16
            forward_kernel(positions, rows, resolutions, _max_dense_side(table_size), out_t)
            testing.note_launch("hash_encode.forward")
        ctx.half_reads = half_reads
        ctx.save_for_backward(positions, table, resolutions)  # the float32 table: no copy kept
        return out_t.t()

    @staticmethod
    @first_order_backward("hash_encode")
    def backward(ctx, grad_out: Tensor):
        positions, table, resolutions = ctx.saved_tensors
        position_grad = ctx.needs_input_grad[0]
        grad_out_t = detached(grad_out).t().contiguous()  # [L*F, N]; free when it is out_t's layout
        grad_table = torch.zeros_like(table)
        if ctx.half_reads and position_grad:
            # the position gradient takes the values the forward interpolated (the reference's
            # straight-through rounding); the table gradient reads no value
            table = table.half().float()
        # the position-free kernel never touches its grad_positions argument: any 2-D float32 array stands in
        grad_positions = torch.zeros_like(positions) if position_grad else grad_out_t
        if positions.shape[0] > 0:
            _, atomic_kernel, by_level_kernel = _kernels(table.shape[2], position_grad)
            by_level = positions.device.type == "cpu" and not position_grad and testing.hash_cpu_backward_by_level()
            kernel, run_len = (by_level_kernel, positions.shape[0]) if by_level else (atomic_kernel, _BACKWARD_RUN)
            kernel(
                positions,
                table,
                resolutions,
                _max_dense_side(table.shape[1]),
                run_len,
                grad_out_t,
                grad_table,
                grad_positions,
            )
            testing.note_launch("hash_encode.backward")
            if by_level:
                testing.note_launch("hash_encode.backward_by_level")
        return (grad_positions if position_grad else None), grad_table, None, None


def hash_encode(
    positions: Tensor,  # [N, 3] float32, in [0, 1]^3 (values outside are clamped)
    table: Tensor,  # [L, 2**T, F] float32, the trainable feature tables
    resolutions: Tensor,  # [L] int32, grid resolution per level (cells per axis, >= 1)
    half_reads: bool = False,
) -> Tensor:  # [N, L*F] float32, level-major (level 0 features first); a
    # transposed view of [L*F, N] storage (.contiguous() if needed)
    """Encode points with a multi-resolution hash grid (trilinear interpolation per level).

    Differentiable (once) with respect to ``table`` and, when it requires grad, ``positions``
    (units: feature per unit of the normalised [0, 1] coordinate). All tensors on one device
    (cpu or cuda), contiguous. ``half_reads``: the forward interpolates the table rounded to float16
    (a float16 copy made per call, read at half the bytes); the gradients stay float32, as if the
    rounding were not there (straight through).

    Value checks (``fastev_kernels.value_checks``): a non-finite position raises
    :class:`KernelInputError`; with the checks off its point gets NaN features (NaN in, NaN out, as
    torch ops), contributes nothing to the table's gradient and gets a NaN position gradient; the
    other points are unaffected. ``resolutions`` is range-checked whatever the switch says, once per
    tensor and version (a module's buffer: once).

    Args:
        positions: [N, 3] float32 points in the normalised unit cube [0, 1]^3 (values outside are clamped).
        table: [L, 2**T, F] float32 trainable feature tables, one per level (the size a power of two).
        resolutions: [L] int32 grid resolution per level, cells per axis, in [1, 2**24].
        half_reads: interpolate a float16 copy of the table (see above); False: float32 reads.

    Returns:
        [N, L*F] float32 features, level-major (level 0's F features first); a transposed view of
        [L*F, N] storage (``.contiguous()`` if needed).

    Raises:
        KernelInputError: for a wrong dtype, shape, device or layout, a table size that is not a power
            of two, sizes that overflow 32-bit indices, resolutions out of range and (value checks on)
            non-finite positions.

    Example::

        >>> import torch
        >>> table = torch.zeros(2, 2**10, 2)
        >>> table[0, :, 0] = 1.0  # level 0, feature 0 is 1 at every vertex
        >>> out = hash_encode(torch.rand(5, 3), table, torch.tensor([4, 16], dtype=torch.int32))
        >>> out.shape, bool(torch.allclose(out[:, 0], torch.ones(5)))
        (torch.Size([5, 4]), True)
    """
    _check_inputs(positions, table, resolutions)
    if force_reference():
        return _hash_encode_reference(positions, table, resolutions, half_reads)
    return _HashEncode.apply(positions, table, resolutions, bool(half_reads))


def _hash_encode_reference(positions: Tensor, table: Tensor, resolutions: Tensor, half_reads: bool = False) -> Tensor:
    """Pure-torch :func:`hash_encode` (same rows, same weights), differentiable by autograd."""
    if half_reads:  # float16 values forward, the float32 gradient backward
        table = table + (table.detach().half().to(table.dtype) - table.detach())
    n_levels, table_size, n_features = table.shape
    max_side = _max_dense_side(table_size)
    bad = ~torch.isfinite(positions).all(dim=1, keepdim=True)  # [N, 1]: NaN features, as the kernel's
    p = torch.where(bad, 0.0, positions).clamp(0.0, 1.0)
    bits = torch.arange(8, device=positions.device)
    offsets = torch.stack([bits & 1, (bits >> 1) & 1, (bits >> 2) & 1], dim=-1)  # [8, 3]
    upper = offsets.bool()
    features = []
    for level, res in enumerate(resolutions.tolist()):
        scaled = p * float(res)
        cell = torch.floor(scaled).clamp(max=res - 1).long()  # [N, 3]
        frac = scaled - cell.to(scaled.dtype)
        vertices = cell[:, None, :] + offsets  # [N, 8, 3]
        side = res + 1
        if side <= max_side:
            rows = vertices[..., 0] + side * (vertices[..., 1] + side * vertices[..., 2])
        else:
            h = vertices[..., 0] ^ (vertices[..., 1] * _PRIME_Y) ^ (vertices[..., 2] * _PRIME_Z)
            rows = (h & 0xFFFFFFFF) & (table_size - 1)
        axis_w = torch.where(upper, frac[:, None, :], 1.0 - frac[:, None, :])  # [N, 8, 3]
        weights = axis_w[..., 0] * axis_w[..., 1] * axis_w[..., 2]  # [N, 8]
        corner_features = table[level][rows]  # [N, 8, F]
        features.append((weights[..., None] * corner_features).sum(dim=1))
    # NaN on the non-finite rows, whose position gradient is NaN too (the where keeps it off the others)
    poison = torch.where(bad, positions, 0.0).sum(dim=1, keepdim=True) * math.nan
    return torch.where(bad, poison, torch.cat(features, dim=1))


def _level_resolutions(n_levels: int, base_resolution: int, finest_resolution: int) -> list[int]:
    """``floor(base * b**l)`` with ``b = exp((ln finest - ln base) / (L - 1))``.

    A relative 1e-9 guard keeps rounding error from dropping an exact power (finest itself)
    to the integer below.
    """
    if n_levels == 1:
        return [base_resolution]
    growth = math.exp((math.log(finest_resolution) - math.log(base_resolution)) / (n_levels - 1))
    return [int(math.floor(base_resolution * growth**level * (1.0 + 1e-9))) for level in range(n_levels)]


class HashGridEncoding(torch.nn.Module):
    """Trainable multi-resolution hash grid: ``[N, 3]`` positions in [0, 1] -> ``[N, L*F]`` features.

    Defaults follow Instant-NGP (16 levels x 2 features, 2**19 rows per level, resolutions 16 to
    2048 cells per axis in geometric progression). The table is initialised uniform in
    ``[-init_scale, init_scale]``.

    Args:
        n_levels: L, the number of levels (1 to 1024).
        n_features: F, features per level (1 to 1024); the output has ``out_dim = L * F`` features.
        log2_table_size: T: each level's table has 2**T rows (0 to 30).
        base_resolution: cells per axis of the coarsest level.
        finest_resolution: cells per axis of the finest level (>= ``base_resolution``, at most 2**24);
            level l has ``floor(base * b**l)`` cells with ``b = (finest / base) ** (1 / (L - 1))``.
        init_scale: half-width of the uniform initialisation, >= 0, finite.
        half_reads: the forward reads a float16 copy of the table (:func:`hash_encode`'s ``half_reads``).

    Attributes:
        table: ``torch.nn.Parameter`` [L, 2**T, F] float32, the feature tables.
        resolutions: buffer [L] int32, cells per axis of each level.
        out_dim: L * F, the width of the output.

    Raises:
        KernelInputError: for a setting out of range, or a table too large for 32-bit indices.

    Example::

        >>> enc = HashGridEncoding(n_levels=4, log2_table_size=12, finest_resolution=64)
        >>> enc(torch.rand(8, 3)).shape
        torch.Size([8, 8])
    """

    def __init__(
        self,
        n_levels: int = 16,
        n_features: int = 2,
        log2_table_size: int = 19,
        base_resolution: int = 16,
        finest_resolution: int = 2048,
        init_scale: float = 1e-4,
        half_reads: bool = False,
    ):
        super().__init__()
        self.half_reads = bool(half_reads)  # the forward reads a float16 copy of the table (hash_encode)
        check_int("n_levels", n_levels, 1, 1 << 10)
        check_int("n_features", n_features, 1, 1 << 10)
        check_int("log2_table_size", log2_table_size, 0, 30)
        check_int("base_resolution", base_resolution, 1, MAX_RESOLUTION)
        check_int("finest_resolution", finest_resolution, base_resolution, MAX_RESOLUTION)
        if n_levels * n_features << log2_table_size >= 2**31:
            raise KernelInputError(
                f"table: expected fewer than 2**31 entries (the kernels' indices are 32-bit), got "
                f"{n_levels} x 2**{log2_table_size} x {n_features}"
            )
        if isinstance(init_scale, bool) or not isinstance(init_scale, (int, float)) or not 0 <= init_scale < math.inf:
            raise KernelInputError(f"init_scale: expected a finite number >= 0, got {init_scale!r}")
        self.n_levels = n_levels
        self.n_features = n_features
        self.out_dim = n_levels * n_features
        table = torch.empty(n_levels, 2**log2_table_size, n_features).uniform_(-init_scale, init_scale)
        self.table = torch.nn.Parameter(table)
        resolutions = _level_resolutions(n_levels, base_resolution, finest_resolution)
        self.register_buffer("resolutions", torch.tensor(resolutions, dtype=torch.int32))

    def forward(self, positions: Tensor) -> Tensor:  # [N, 3] in [0, 1] -> [N, L*F]
        """Encode points: :func:`hash_encode` with this module's table and resolutions.

        Args:
            positions: [N, 3] float32 points in the normalised unit cube [0, 1]^3 (values outside are
                clamped), on the module's device.

        Returns:
            [N, L*F] float32 features, level-major; differentiable in the table (and in ``positions``
            when they require grad).
        """
        return hash_encode(positions, self.table, self.resolutions, self.half_reads)

    def extra_repr(self) -> str:
        """The module's settings in its ``repr``.

        Returns:
            ``n_levels=..., n_features=..., table_size=..., resolutions=[...]`` (and ``half_reads=True``).
        """
        return (
            f"n_levels={self.n_levels}, n_features={self.n_features}, table_size={self.table.shape[1]}, "
            f"resolutions={self.resolutions.tolist()}" + (", half_reads=True" if self.half_reads else "")
        )
