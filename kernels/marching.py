"""Ray marching through an :class:`fastev_kernels.occupancy.OccupancyGrid` into packed samples.

Sample lattice. Each ray is clipped to the outermost cascade's box and to ``[near, far]``, giving
``[t0, t_max]`` (metres along the unit direction). Samples sit on a fixed lattice: sample ``k``
(integer, from 0) spans ``[T(k + j), T(k + j + 1)]`` where ``j`` in [0, 1) is the ray's jitter and

- fixed steps (``cone_angle = 0``, the default): ``T(u) = t0 + u * step_size``;
- exponential steps (``cone_angle = a > 0``, instant-ngp's cone tracing): the same until the step
  ``a * t`` exceeds ``step_size``, i.e. up to ``t_sw = max(t0, step_size / a)``; beyond it
  ``T(u) = t_sw * (1 + a) ** (u - u_sw)`` with ``u_sw = (t_sw - t0) / step_size``.

A sample is kept when its midpoint lies before ``t_max`` and in an occupied cell, up to
``max_samples_per_ray`` per ray, in order. The Taichi kernel skips empty cells DDA-style: from a
sample in an empty cell it jumps to the first sample whose midpoint may lie past that cell's exit
(samples before it have their midpoint in the same empty cell), so it produces the samples of
dense stepping (``_march_rays_reference``) with far fewer lookups. The two agree exactly except
where a midpoint lies within float rounding of a cell face or of ``t_max`` (the Taichi and torch
arithmetic may round differently there).

Cells are looked up as :meth:`OccupancyGrid.query` describes, in the grid's ``bitfield``.

Bad rays. A ray with a non-finite origin, direction or jitter (tested on the float bits, which fast
math cannot fold away), or a jitter outside [0, 1), gets no samples: the kernel never starts its
walk, so no value can make it loop unbounded. With the value checks on (the default,
``fastev_kernels.value_checks``) such rays, and directions that are not unit, raise
:class:`KernelInputError` instead; their flags come to the host in the transfer of the sample count
that packing needs anyway (no synchronisation of their own). With the checks off a finite direction
that is not unit is numeric only (t in units of its length), its walk still bounded by
``far / step_size`` lattice steps.

Packing: two launches over all rays (count, then write at the exclusive cumsum of the counts); no
``[n_rays, max_samples]`` buffer. Marching has no gradient.
"""

import functools
import math
from dataclasses import dataclass

import torch
from torch import Tensor

from . import testing
from .backend import (
    KernelInputError,
    check_int,
    check_tensor,
    check_values,
    detached,
    ensure_taichi,
    fetch_checked,
    force_reference,
    value_checks_enabled,
)

# _PARALLEL: a direction component below it (in magnitude) counts as parallel to that axis; _BIG: the
# inverse direction used along such an axis (finite: Taichi's fast math assumes no infinities)
from .occupancy import _BIG, _PARALLEL, OccupancyGrid, _grid_funcs
from .taichi_launch import planned

__all__ = ["PackedSamples", "march_rays"]


@dataclass
class PackedSamples:
    """Samples of many rays, packed ray after ray.

    Attributes:
        ray_indices: [S] int64, the ray of each sample (sorted, ascending).
        t_starts: [S] float32, interval start, metres along the unit ray direction.
        t_ends: [S] float32, interval end, metres.
        packed_info: [R, 2] int32, (index of the ray's first sample, number of samples) per ray.
    """

    ray_indices: Tensor
    t_starts: Tensor
    t_ends: Tensor
    packed_info: Tensor

    def positions(
        self,
        rays_o: Tensor,  # [R, 3] float32 world origins
        rays_d: Tensor,  # [R, 3] float32 unit directions
    ) -> Tensor:
        """World positions of the sample midpoints (no gradient flows through the intervals).

        Args:
            rays_o: [R, 3] float32 world origins of the rays the samples were marched on, metres.
            rays_d: [R, 3] float32 unit directions of those rays.

        Returns:
            World positions [S, 3] of the sample midpoints, metres: ``o + (t_start + t_end) / 2 * d``.
        """
        mid = (self.t_starts + self.t_ends) * 0.5
        return rays_o[self.ray_indices] + mid[:, None] * rays_d[self.ray_indices]


@functools.cache
def _kernel():
    """The Taichi marching kernel. Compile-time flags: ``write`` selects the write pass (else the
    count pass), ``exponential`` the cone-angle lattice."""
    import taichi as ti

    f32, i32 = ti.f32, ti.i32
    arr = ti.types.ndarray

    @ti.func
    def lattice_t(u, t0, step, t_sw, u_sw, log_growth, exponential: ti.template()):
        """T(u): start of the interval with continuous lattice index u."""
        t = t0 + u * step
        if ti.static(exponential):
            if u > u_sw:
                t = t_sw * ti.exp(log_growth * (u - u_sw))
        return t

    @ti.func
    def lattice_u(t, t0, inv_step, t_sw, u_sw, log_growth, exponential: ti.template()):
        """Inverse of lattice_t (up to rounding; only used to jump ahead)."""
        u = (t - t0) * inv_step
        if ti.static(exponential):
            if t > t_sw:
                u = u_sw + ti.log(t / t_sw) / log_growth
        return u

    ray_chord, locate, nonfinite_ray = _grid_funcs()

    @ti.kernel
    def march(
        rays: arr(dtype=f32, ndim=2),
        aabb: arr(dtype=f32, ndim=1),
        bitfield: arr(dtype=ti.u8, ndim=1),
        res: i32,
        n_cascades: i32,
        near: f32,
        far: f32,
        step: f32,
        switch_t: f32,
        log_growth: f32,
        max_samples: i32,
        counts: arr(dtype=i32, ndim=1),
        packed_info: arr(dtype=i32, ndim=2),
        ray_indices: arr(dtype=ti.i64, ndim=1),
        intervals: arr(dtype=f32, ndim=2),
        write: ti.template(),
        exponential: ti.template(),
    ):
        # rays[R, 7] = (origin, direction, jitter); intervals[2, S] = (t_starts, t_ends): packed, as
        # every array argument adds to a Taichi launch's cost from torch
        for r in range(rays.shape[0]):
            o, d, centre, half, parallel, inv, t_in, t_out = ray_chord(rays, r, aabb, n_cascades)
            inv_half = 1.0 / half
            inv_step = 1.0 / step
            cell_frac = 2.0 / ti.cast(res, f32)
            t0 = ti.max(t_in, near)
            t_max = ti.min(t_out, far)
            if nonfinite_ray(rays, r, 7) or not (
                rays[r, 6] >= 0.0 and rays[r, 6] < 1.0
            ):  # no samples (and no walk: a NaN must not steer the loop)
                t0 = 0.0
                t_max = -1.0
            j = rays[r, 6]
            t_sw = t0
            u_sw = 0.0
            if ti.static(exponential):
                t_sw = ti.max(t0, switch_t)
                u_sw = (t_sw - t0) / step
            base = 0
            cap = max_samples
            if ti.static(write):
                base = packed_info[r, 0]
                # the write pass must fill exactly the slots the count pass reserved, even if
                # fast-math rounding makes it find one sample more or less on a float tie
                cap = counts[r]
            n = 0
            k = 0
            t_last = t0
            while t0 < t_max and n < cap:
                u = ti.cast(k, f32) + j
                ts = lattice_t(u, t0, step, t_sw, u_sw, log_growth, exponential)
                te = lattice_t(u + 1.0, t0, step, t_sw, u_sw, log_growth, exponential)
                mid = (ts + te) * 0.5
                if mid >= t_max:
                    break
                c, scale, ijk = locate((o + mid * d - centre) * inv_half, res, n_cascades)
                if c >= n_cascades:
                    k += 1
                    continue
                cell = ((c * res + ijk[0]) * res + ijk[1]) * res + ijk[2]
                if (ti.cast(bitfield[cell >> 3], i32) >> (cell & 7)) & 1:
                    if ti.static(write):
                        ray_indices[base + n] = r
                        intervals[0, base + n] = ts
                        intervals[1, base + n] = te
                    t_last = te
                    n += 1
                    k += 1
                else:
                    # DDA: leave the empty cell, jumping to the first sample whose midpoint may lie
                    # past the cell's exit (with a margin of 1% of a step for rounding). Fixed
                    # steps have their midpoint at u + 0.5; exponential ones (convex T) between
                    # u + 0.5 and u + 1, so there the jump lands on the sample straddling the exit.
                    cell_size = half * (scale * cell_frac)
                    cell_lo = centre - half * scale + ti.cast(ijk, f32) * cell_size
                    cell_hi = cell_lo + cell_size
                    bound = ti.select(d > 0.0, cell_hi, cell_lo)
                    t_exit = ti.select(parallel, t_max, (bound - o) * inv).min()
                    t_exit = ti.min(t_exit, t_max)
                    u_exit = lattice_u(t_exit, t0, inv_step, t_sw, u_sw, log_growth, exponential)
                    k = ti.max(k + 1, ti.cast(ti.ceil(u_exit - j - ti.static(1.0 if exponential else 0.51)), i32))
            if ti.static(not write):
                counts[r] = n
            if ti.static(write):
                while n < cap:  # zero-width padding: alpha 0, contributes nothing
                    ray_indices[base + n] = r
                    intervals[0, base + n] = t_last
                    intervals[1, base + n] = t_last
                    n += 1

    return planned(march)


_MAX_LATTICE = 2**30  # lattice steps from t = 0 to far at most


def _check_inputs(
    rays_o: Tensor,
    rays_d: Tensor,
    grid: OccupancyGrid,
    near: float,
    far: float,
    step_size: float,
    max_samples_per_ray: int,
    jitter: Tensor | None,
    cone_angle: float,
) -> list[tuple[Tensor, str]]:
    """Check the arguments; return the value checks (flags not yet read: see :func:`fetch_checked`),
    none when the value checks are off."""
    check_tensor("rays_o", rays_o, dtype=torch.float32, shape=(None, 3))
    device = rays_o.device
    check_tensor("rays_d", rays_d, dtype=torch.float32, shape=(rays_o.shape[0], 3), device=device)
    if jitter is not None:
        check_tensor("jitter", jitter, dtype=torch.float32, shape=(rays_o.shape[0],), device=device)
    if not isinstance(grid, OccupancyGrid):
        raise KernelInputError(f"grid: expected an OccupancyGrid, got {type(grid).__name__}")
    check_tensor("grid.bitfield", grid.bitfield, dtype=torch.uint8, device=device)
    check_tensor("grid.aabb", grid.aabb, dtype=torch.float32, shape=(6,), device=device)
    if not step_size > 0.0:
        raise KernelInputError(f"step_size: expected > 0 metres, got {step_size}")
    if not 0.0 <= near <= far < math.inf:
        raise KernelInputError(f"near, far: expected 0 <= near <= far, finite, got near={near}, far={far}")
    if far / step_size >= _MAX_LATTICE:  # the lattice index is an int32: beyond it the march stops advancing
        raise KernelInputError(
            f"step_size: expected far / step_size < 2**30 lattice steps, got far={far}, step_size={step_size}"
        )
    check_int("max_samples_per_ray", max_samples_per_ray, 1, 2**31 - 1)
    if not 0.0 <= cone_angle < math.inf:
        raise KernelInputError(f"cone_angle: expected a finite number >= 0, got {cone_angle}")
    checks = []
    if rays_o.numel() and value_checks_enabled():
        checks = [
            (~torch.isfinite(rays_o).all(), "rays_o: expected finite origins (no NaN or inf)"),
            # "not close to 1" also catches NaN, inf and zero directions
            (
                ~((rays_d.norm(dim=1) - 1.0).abs() < 1e-3).all(),
                "rays_d: expected unit directions (|d| within 1e-3 of 1; no NaN, inf or zero)",
            ),
        ]
        if jitter is not None:
            checks.append(
                (~((jitter >= 0.0) & (jitter < 1.0)).all(), "jitter: expected values in [0, 1) (a fraction of a step)")
            )
    return checks


def _cone_constants(step_size: float, cone_angle: float) -> tuple[float, float]:
    """(t where exponential steps start, log(1 + cone_angle)); unused when cone_angle == 0."""
    if cone_angle == 0.0:
        return 0.0, 0.0
    return step_size / cone_angle, math.log1p(cone_angle)


def march_rays(
    rays_o: Tensor,  # [R, 3] float32 world origins, metres
    rays_d: Tensor,  # [R, 3] float32 unit directions
    grid: OccupancyGrid,
    *,
    near: float,
    far: float,
    step_size: float,
    max_samples_per_ray: int = 1024,
    jitter: Tensor | None = None,  # [R] float32 in [0, 1): start offset in steps; None = 0
    cone_angle: float = 0.0,
) -> PackedSamples:
    """March rays through the occupied cells of ``grid``; see the module docstring for the lattice.

    Args:
        rays_o: [R, 3] float32 world origins, metres.
        rays_d: [R, 3] float32 unit directions (the t of the samples are metres along them).
        grid: the occupancy grid whose occupied cells (its ``bitfield``) keep samples, on the rays' device.
        near, far: clip range in metres along each ray (``0 <= near <= far``).
        step_size: lattice step in metres (the minimum step when ``cone_angle > 0``).
        max_samples_per_ray: at most this many samples per ray (the first ones).
        jitter: [R] float32 per-ray offset of the lattice in steps, in [0, 1) (random during training);
            None: 0.
        cone_angle: exponential stepping, step ``max(step_size, cone_angle * t)``; 0 = fixed steps.

    Returns:
        :class:`PackedSamples`; rays that miss the grid's outermost box have no samples, nor (with the
        value checks off) rays with a NaN or infinite entry or a jitter outside [0, 1).

    Raises:
        KernelInputError: for a wrong dtype, shape, device or layout, a setting out of range, more samples
            than int32 indices hold, and (value checks on) the bad rays of the module docstring.

    Example::

        >>> grid = OccupancyGrid([-1, -1, -1, 1, 1, 1], resolution=16)
        >>> o = torch.tensor([[0.0, 0.0, -3.0]])
        >>> d = torch.tensor([[0.0, 0.0, 1.0]])
        >>> s = march_rays(o, d, grid, near=0.0, far=10.0, step_size=0.1)
        >>> s.packed_info.tolist()                        # the box spans t in [2, 4]
        [[0, 20]]
    """
    checks = _check_inputs(rays_o, rays_d, grid, near, far, step_size, max_samples_per_ray, jitter, cone_angle)
    device = rays_o.device
    n_rays = rays_o.shape[0]
    if jitter is None:
        jitter = torch.zeros(n_rays, dtype=torch.float32, device=device)
    if force_reference():
        check_values(*checks)
        return _march_rays_reference(
            rays_o,
            rays_d,
            grid,
            near=near,
            far=far,
            step_size=step_size,
            max_samples_per_ray=max_samples_per_ray,
            jitter=jitter,
            cone_angle=cone_angle,
        )
    if n_rays == 0:
        return _pack(torch.zeros(0, dtype=torch.int32, device=device))
    ensure_taichi(device)
    march = _kernel()
    switch_t, log_growth = _cone_constants(step_size, cone_angle)
    scalars = (grid.resolution, grid.n_cascades, near, far, step_size, switch_t, log_growth, max_samples_per_ray)
    exponential = cone_angle > 0.0
    counts = torch.empty(n_rays, dtype=torch.int32, device=device)
    rays = torch.cat((detached(rays_o), detached(rays_d), detached(jitter)[:, None]), dim=1)  # [R, 7]
    # the count pass never touches the write pass's arrays: stand-ins (a 2-D float32 one is at hand)
    dummy_i32, dummy_i64 = _count_pass_stand_ins(device)
    march(rays, grid.aabb, grid.bitfield, *scalars, counts, dummy_i32, dummy_i64, rays, False, exponential)
    testing.note_launch("march_rays.count")
    samples, intervals = _pack_with_intervals(counts, checks=checks)  # the checks ride on its one sync
    if samples.ray_indices.numel():
        march(
            rays,
            grid.aabb,
            grid.bitfield,
            *scalars,
            counts,
            samples.packed_info,
            samples.ray_indices,
            intervals,
            True,
            exponential,
        )
        testing.note_launch("march_rays.write")
    return samples


_stand_ins: dict[torch.device, tuple[Tensor, Tensor]] = {}


def _count_pass_stand_ins(device: torch.device) -> tuple[Tensor, Tensor]:
    """A [1, 2] int32 and a [1] int64 tensor on ``device`` for the count pass's unread arguments (made once)."""
    pair = _stand_ins.get(device)
    if pair is None:
        pair = _stand_ins[device] = (
            torch.zeros(1, 2, dtype=torch.int32, device=device),
            torch.zeros(1, dtype=torch.int64, device=device),
        )
    return pair


def _pack(
    counts: Tensor, ray_indices: Tensor | None = None, t_starts: Tensor | None = None, t_ends: Tensor | None = None
) -> PackedSamples:
    """PackedSamples from per-ray counts; fresh (uninitialised) sample buffers when not given."""
    return _pack_with_intervals(counts, ray_indices, t_starts, t_ends)[0]


def _pack_with_intervals(
    counts: Tensor,
    ray_indices: Tensor | None = None,
    t_starts: Tensor | None = None,
    t_ends: Tensor | None = None,
    checks: list[tuple[Tensor, str]] = (),
) -> tuple[PackedSamples, Tensor | None]:
    """:func:`_pack`, and the [2, S] buffer whose rows are the fresh ``t_starts`` and ``t_ends``
    (contiguous views; None when the caller gave the buffers), for the write pass. ``checks``: value
    checks whose flags come to the host with the sample count (one transfer; raised first)."""
    counts64 = counts.to(torch.int64)
    ends = torch.cumsum(counts64, 0)
    total = fetch_checked(ends[-1], *checks) if counts.numel() else 0
    if total >= 2**31:
        raise KernelInputError(
            f"march_rays: expected fewer than 2**31 samples in all (int32 indices), got {total}; march fewer rays"
        )
    device = counts.device
    packed_info = torch.stack((ends - counts, counts64), dim=1).to(torch.int32)
    intervals = None
    if ray_indices is None:
        ray_indices = torch.empty(total, dtype=torch.int64, device=device)
        intervals = torch.empty(2, total, dtype=torch.float32, device=device)
        t_starts, t_ends = intervals[0], intervals[1]
    return PackedSamples(ray_indices, t_starts, t_ends, packed_info.contiguous()), intervals


def _lattice_t(
    u: Tensor, t0: Tensor, step: Tensor, cone: float, t_sw: Tensor, u_sw: Tensor, log_growth: Tensor
) -> Tensor:
    t = t0 + u * step
    if cone > 0.0:
        t = torch.where(u > u_sw, t_sw * torch.exp(log_growth * (u - u_sw)), t)
    return t


def _lattice_u(
    t: Tensor, t0: Tensor, step: Tensor, cone: float, t_sw: Tensor, u_sw: Tensor, log_growth: Tensor
) -> Tensor:
    u = (t - t0) / step
    if cone > 0.0:
        u = torch.where(t > t_sw, u_sw + torch.log(t / t_sw) / log_growth, u)
    return u


def _march_rays_reference(
    rays_o: Tensor,
    rays_d: Tensor,
    grid: OccupancyGrid,
    *,
    near: float,
    far: float,
    step_size: float,
    max_samples_per_ray: int = 1024,
    jitter: Tensor | None = None,
    cone_angle: float = 0.0,
) -> PackedSamples:
    """Dense torch version of :func:`march_rays`: every lattice sample up to ``t_max``, then keep
    those whose midpoint is occupied (``grid.query`` on the bool grid), capped per ray.

    Memory is [R, steps of the longest ray]: for tests and benchmarks, not for training.
    """
    device = rays_o.device
    n_rays = rays_o.shape[0]
    if jitter is None:
        jitter = torch.zeros(n_rays, dtype=torch.float32, device=device)
    f32 = lambda v: torch.tensor(v, dtype=torch.float32, device=device)  # noqa: E731
    step, cone = f32(step_size), float(cone_angle)
    switch_t, log_growth = (f32(v) for v in _cone_constants(step_size, cone_angle))
    lo, hi = grid.aabb[:3], grid.aabb[3:]
    centre, half = (lo + hi) * 0.5, (hi - lo) * 0.5
    outer = half * float(2 ** (grid.n_cascades - 1))
    parallel = rays_d.abs() <= _PARALLEL
    inv = torch.where(parallel, f32(_BIG), 1.0 / torch.where(parallel, f32(1.0), rays_d))
    ta = (centre - outer - rays_o) * inv
    tb = (centre + outer - rays_o) * inv
    t0 = torch.clamp(torch.minimum(ta, tb).amax(dim=1), min=near)
    t_max = torch.clamp(torch.maximum(ta, tb).amin(dim=1), max=far)
    # as the kernel's: a ray with a non-finite entry or a jitter outside [0, 1) has no samples
    good = torch.isfinite(rays_o).all(dim=1) & torch.isfinite(rays_d).all(dim=1) & (jitter >= 0.0) & (jitter < 1.0)
    hit = (t0 < t_max) & good
    t_sw, u_sw = t0, torch.zeros_like(t0)
    if cone > 0.0:
        t_sw = torch.maximum(t0, switch_t)
        u_sw = (t_sw - t0) / step
    args = (t0, step, cone, t_sw, u_sw, log_growth)
    u_last = torch.where(hit, _lattice_u(t_max, *args), torch.zeros_like(t0))
    n_steps = int(torch.ceil(u_last.max()).item()) + 2 if n_rays else 0
    u = torch.arange(n_steps, dtype=torch.float32, device=device)[None] + jitter[:, None]
    cols = [a[:, None] if isinstance(a, Tensor) and a.dim() == 1 else a for a in args]
    ts = _lattice_t(u, *cols)
    te = _lattice_t(u + 1.0, *cols)
    mid = (ts + te) * 0.5
    keep = hit[:, None] & (mid < t_max[:, None])
    points = rays_o[:, None] + mid[..., None] * rays_d[:, None]
    keep &= grid.query(points.reshape(-1, 3)).reshape(keep.shape)
    keep &= torch.cumsum(keep.to(torch.int64), dim=1) <= max_samples_per_ray
    rows, _ = torch.nonzero(keep, as_tuple=True)
    counts = keep.sum(dim=1).to(torch.int32)
    return _pack(counts, rows, ts[keep].contiguous(), te[keep].contiguous())
