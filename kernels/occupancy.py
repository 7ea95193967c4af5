"""Cascaded occupancy grid (instant-ngp style) that lets ray marching skip empty space.

Geometry. The grid covers an axis-aligned box ``aabb = (xmin, ymin, zmin, xmax, ymax, zmax)`` in
world units (metres). Cascade ``c`` covers that box scaled by ``2**c`` about its centre (``c = 0``
is the given box) with ``R**3`` cells. A point belongs to the finest cascade whose box contains it
(``max_k |p_k - centre_k| / half_k <= 2**c``); inside it, the cell is
``floor(((p - centre) / half / 2**c + 1) / 2 * R)`` per axis, clamped to ``[0, R - 1]``.

Cell order (``density``, ``occupied`` and ``bitfield``): linear, ``i = ((c*R + x)*R + y)*R + z``
(z fastest). Bit ``i % 8`` (least significant first) of byte ``i // 8`` of ``bitfield`` is cell
``i``'s occupancy.

State. ``density`` holds an exponential moving maximum of each cell's opacity
``1 - exp(-sigma * step_size)``; ``-1`` marks a cell that no training camera sees (never occupied).
A new grid is fully occupied, so that marching works before the first :meth:`OccupancyGrid.update`.

Example::

    >>> grid = OccupancyGrid([-1, -1, -1, 1, 1, 1], resolution=32)
    >>> sphere = lambda x: 100.0 * (x.norm(dim=-1) < 0.5).float()     # sigma in 1/m
    >>> grid.update(0, sphere, step_size=3 ** 0.5 / 1024)            # True: it acted at this step
    True
    >>> 0.0 < grid.occupancy_fraction() < 0.1
    True
"""

import functools
import math
from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from . import testing
from .backend import (
    KernelInputError,
    check_int,
    check_tensor,
    check_values,
    ensure_taichi,
    force_reference,
    taichi_nonfinite_row,
    value_checks_enabled,
)
from .taichi_launch import planned

__all__ = ["OccupancyGrid"]

# density queries per call of density_fn during update()
_QUERY_CHUNK = 1 << 18
# camera x cell pairs projected at once in mark_invisible_cells()
_PROJECT_CHUNK = 1 << 22
# a direction component below this (in magnitude) counts as parallel to that axis, and the inverse
# direction used along it (finite: Taichi's fast math assumes no infinities); marching uses both too
_PARALLEL = 1e-9
_BIG = 1e9
# relative margin below the occupancy threshold that still counts as occupied (see _rebuild)
FLAT_MARGIN = 1e-3


class OccupancyGrid(torch.nn.Module):
    """Cascaded occupancy grid over an axis-aligned box (world units, metres), instant-ngp style.

    Cascade c covers the box scaled by 2**c about its centre (c = 0 is the given box).

    Args:
        aabb: (xmin, ymin, zmin, xmax, ymax, zmax) in metres.
        resolution: cells per axis per cascade: even (so the bitfield has whole bytes), and a
            multiple of 4 when ``n_cascades > 1`` (so that no cell straddles a finer cascade's box).
        n_cascades: number of cascades, >= 1.
        ema_decay: decay of the moving maximum of each cell's opacity per update.
        threshold: upper bound of the occupancy threshold (opacity units); the threshold used is
            ``min(mean density of visible cells, threshold) * (1 - FLAT_MARGIN)``, so that a flat
            field (a new one) is fully occupied rather than empty.
        warmup_steps: updates at steps below this evaluate every cell.
        update_every: :meth:`update` acts on steps that are multiples of this (and on every step
            below it).

    Buffers (in ``state_dict``, moved by ``.to(device)``): ``aabb`` [6] float32, ``density``
    [C, R, R, R] float32, ``occupied`` [C, R, R, R] bool, ``bitfield`` [C*R**3 // 8] uint8.
    """

    def __init__(
        self,
        aabb: Sequence[float],
        resolution: int = 128,
        n_cascades: int = 1,
        ema_decay: float = 0.95,
        threshold: float = 0.01,
        warmup_steps: int = 256,
        update_every: int = 16,
    ):
        super().__init__()
        box = [float(v) for v in aabb]
        if (
            len(box) != 6
            or not all(math.isfinite(v) for v in box)
            or not all(hi > lo for lo, hi in zip(box[:3], box[3:]))
        ):
            raise KernelInputError(
                f"aabb: expected (xmin, ymin, zmin, xmax, ymax, zmax), finite, with max > min, got {aabb}"
            )
        check_int("resolution", resolution, 2, 1 << 10)
        if resolution % 2:
            raise KernelInputError(f"resolution: expected an even integer >= 2, got {resolution}")
        check_int("n_cascades", n_cascades, 1, 16)  # cascade c spans 2**c times the box
        if n_cascades > 1 and resolution % 4:
            raise KernelInputError(f"resolution: expected a multiple of 4 with several cascades, got {resolution}")
        if not 0.0 <= ema_decay <= 1.0:
            raise KernelInputError(f"ema_decay: expected a number in [0, 1], got {ema_decay}")
        if not 0.0 <= threshold <= 1.0:
            raise KernelInputError(f"threshold: expected an opacity in [0, 1], got {threshold}")
        check_int("warmup_steps", warmup_steps, 0)
        check_int("update_every", update_every, 1)
        self.resolution = int(resolution)
        self.n_cascades = int(n_cascades)
        self.ema_decay = float(ema_decay)
        self.threshold = float(threshold)
        self.warmup_steps = int(warmup_steps)
        self.update_every = int(update_every)
        shape = (self.n_cascades,) + (self.resolution,) * 3
        n_cells = self.n_cascades * self.resolution**3
        self.register_buffer("aabb", torch.tensor(box, dtype=torch.float32))
        self.register_buffer("density", torch.zeros(shape, dtype=torch.float32))
        self.register_buffer("occupied", torch.ones(shape, dtype=torch.bool))
        self.register_buffer("bitfield", torch.full((n_cells // 8,), 255, dtype=torch.uint8))

    @property
    def n_cells(self) -> int:
        """Cells over all cascades, C * R**3."""
        return self.n_cascades * self.resolution**3

    def _centre_half(self) -> tuple[Tensor, Tensor]:
        lo, hi = self.aabb[:3], self.aabb[3:]
        return (lo + hi) * 0.5, (hi - lo) * 0.5

    def cell_points(
        self,
        cells: Tensor,  # [N] int64 linear cell indices
        offsets: Tensor,  # [N, 3] float32 in [0, 1]: position inside the cell
    ) -> Tensor:
        """World positions at ``offsets`` inside ``cells`` (0.5 = cell centre).

        Args:
            cells: [N] int64 linear cell indices (the module docstring's cell order), in [0, n_cells).
            offsets: [N, 3] float32 in [0, 1]: position inside the cell along x, y, z.

        Returns:
            World positions [N, 3] (metres).

        Raises:
            KernelInputError: for a cell index outside [0, n_cells).
        """
        if cells.numel() and not bool(((cells >= 0) & (cells < self.n_cells)).all()):
            raise KernelInputError(f"cells: expected cell indices in [0, {self.n_cells})")
        r = self.resolution
        cascade = cells // r**3
        rem = cells % r**3
        ijk = torch.stack((rem // (r * r), (rem // r) % r, rem % r), dim=-1).to(torch.float32)
        centre, half = self._centre_half()
        scale = torch.pow(2.0, cascade.to(torch.float32))[:, None]
        return centre + ((ijk + offsets) / r * 2.0 - 1.0) * half * scale

    def query(
        self,
        positions: Tensor,  # [N, 3] float32 world positions, metres
    ) -> Tensor:
        """Occupancy [N] bool of the cell holding each point (finest cascade containing it).

        Points outside the outermost cascade, and non-finite ones, are unoccupied. This is the lookup
        that ray marching performs on the bitfield, written in torch.

        Args:
            positions: [N, 3] float32 world positions, metres, on the grid's device.

        Returns:
            Occupancy [N] bool of the cell holding each point.
        """
        check_tensor("positions", positions, dtype=torch.float32, shape=(None, 3), device=self.density.device)
        cells, inside = self._cells_of(positions)
        return self.occupied.reshape(-1)[cells] & inside

    def _cells_of(
        self,
        positions: Tensor,  # [N, 3] float32 world positions, metres
    ) -> tuple[Tensor, Tensor]:
        """Linear cell index [N] int64 of each point (finest cascade containing it, clamped into the
        outermost one for points outside) and [N] bool: the point lies inside the outermost cascade."""
        centre, half = self._centre_half()
        g = (positions - centre) * (1.0 / half)
        m = g.abs().amax(dim=-1)
        cascade = torch.zeros(positions.shape[0], dtype=torch.int64, device=positions.device)
        for c in range(self.n_cascades):
            cascade += (m > 2.0**c).to(torch.int64)
        inside = (cascade < self.n_cascades) & torch.isfinite(m)  # NaN fails every comparison above
        cascade = cascade.clamp(max=self.n_cascades - 1)
        inv_scale = torch.pow(0.5, cascade.to(torch.float32))[:, None]
        r = self.resolution
        ijk = torch.floor((g * inv_scale + 1.0) * 0.5 * r).to(torch.int64).clamp(0, r - 1)
        cells = ((cascade * r + ijk[:, 0]) * r + ijk[:, 1]) * r + ijk[:, 2]
        return cells, inside

    @torch.no_grad()
    def open_along_rays(
        self,
        rays_o: Tensor,  # [N, 3] float32 world origins, metres
        rays_d: Tensor,  # [N, 3] float32 unit directions
        near: float,
        far: float,
    ) -> int:
        """Mark occupied every visible cell that the rays cross between ``near`` and ``far`` metres,
        raising its moving maximum to the current threshold, so that the next rays through them march
        samples again.

        This is the way back for cells pruned while the field was young: once a cell is empty, no
        sample lands in it, no gradient raises its density, and :meth:`update` keeps it empty. A
        caller that knows a ray must see something (an event fired at its pixel, yet it rendered
        nearly transparent) opens the ray's cells; the next :meth:`update` prunes them again unless
        the field has put density there meanwhile. Cells are visited at the points ``near + k *
        spacing`` (``spacing`` a quarter of the finest cell, k = 0, 1, ...) and ``far``; invisible
        cells (density -1) stay closed. A Taichi kernel walks each ray (clipped to the outermost
        cascade's box first); ``_touched_cells_reference`` is the same walk in torch.

        Value checks (``fastev_kernels.value_checks``): a NaN or infinite origin or direction raises
        :class:`KernelInputError`; with the checks off such a ray opens no cell (the walk skips it;
        every walk is bounded by the visiting points anyway). A finite direction that is not unit
        is numeric only (the points ``o + t d`` visited are where they are).

        Args:
            rays_o: [N, 3] float32 world origins, metres, on the grid's device.
            rays_d: [N, 3] float32 unit directions.
            near: start of the stretch visited along each ray, metres (``0 <= near < far``).
            far: its end, metres, finite.

        Returns:
            The number of cells newly opened (occupied now, empty before).
        """
        device = self.density.device
        check_tensor("rays_o", rays_o, dtype=torch.float32, shape=(None, 3), device=device)
        check_tensor("rays_d", rays_d, dtype=torch.float32, shape=(rays_o.shape[0], 3), device=device)
        if not (0.0 <= near < far < math.inf):
            raise KernelInputError(f"near, far: expected 0 <= near < far < inf metres, got {near}, {far}")
        if rays_o.shape[0] == 0:
            return 0
        if value_checks_enabled():
            check_values(
                (
                    ~(torch.isfinite(rays_o).all() & torch.isfinite(rays_d).all()),
                    "rays_o, rays_d: expected finite origins and directions (no NaN or inf)",
                )
            )
        walk = _touched_cells_reference if force_reference() else _touched_cells_kernel
        touched = walk(self, rays_o, rays_d, near, far)
        flat_d, flat_o = self.density.view(-1), self.occupied.view(-1)
        touched &= flat_d >= 0
        opened = int((touched & ~flat_o).sum())
        flat_d.copy_(torch.where(touched, torch.maximum(flat_d, self._threshold()), flat_d))
        if opened:
            flat_o |= touched
            self._pack()
        return opened

    def _walk_spacing(self) -> float:
        """Metres between the points at which :meth:`open_along_rays` visits a ray: a quarter of the
        finest cell's shortest side."""
        _, half = self._centre_half()
        return float(half.min()) * 2.0 / self.resolution / 4.0

    def _walk_points(self, near: float, far: float) -> Tensor:
        """[T] float32 distances (metres) at which :meth:`open_along_rays` visits every ray: ``near + k *
        spacing`` below ``far`` (k = 0, 1, ...), then ``far``."""
        return torch.cat(
            (
                torch.arange(near, far, self._walk_spacing(), dtype=torch.float32),
                torch.tensor([far], dtype=torch.float32),
            )
        ).to(self.density.device)

    @torch.no_grad()
    def update(
        self,
        step: int,
        density_fn: Callable[[Tensor], Tensor],  # [M, 3] world positions -> [M] sigma (1/m)
        step_size: float,
    ) -> bool:
        """Refresh the grid from the field's density; acts every ``update_every`` steps, and at every
        step below ``update_every``: a new field is flat (the grid fully occupied, see ``_rebuild``),
        and its first steps give the grid its first contrast.

        Evaluates ``density_fn`` (in chunks of 2**18 points, without gradients) at one uniformly
        jittered point in each chosen cell: every cell while ``step < warmup_steps``; afterwards
        every occupied cell plus as many uniformly drawn cells (at least 1/64 of all cells, so that
        an emptied grid can recover). The opacity ``1 - exp(-sigma * step_size)`` (``step_size`` in
        metres) enters a moving maximum, as instant-ngp: every visible cell decays by
        ``ema_decay`` and a sampled cell keeps ``max(old * decay, opacity)``. A cell is occupied
        when its value exceeds ``min(mean over visible cells, threshold) * (1 - FLAT_MARGIN)``.
        Invisible cells (density -1) are never queried and stay empty.

        Args:
            step: the training step (it decides whether the grid acts, and the warm-up).
            density_fn: the field's density: [M, 3] float32 world positions (metres) -> [M] sigma (1/m);
                NaN counts as empty this time, negative as 0.
            step_size: marching step in metres, which turns a density into an opacity.

        Returns:
            True when it updated (a step it acts on), else False.

        Raises:
            KernelInputError: for a ``step_size`` that is not a finite number > 0.
        """
        if not 0.0 < step_size < math.inf:
            raise KernelInputError(f"step_size: expected a finite number > 0 metres, got {step_size}")
        if step % self.update_every and step >= self.update_every:
            return False
        flat = self.density.view(-1)
        device = flat.device
        if step < self.warmup_steps:
            cells = torch.arange(self.n_cells, device=device)
        else:
            occupied = torch.nonzero(self.occupied.view(-1)).squeeze(1)
            n_random = max(occupied.numel(), self.n_cells // 64)
            cells = torch.cat((occupied, torch.randint(self.n_cells, (n_random,), device=device)))
        cells = cells[flat[cells] >= 0]
        opacity = torch.empty(cells.numel(), dtype=torch.float32, device=device)
        for a in range(0, cells.numel(), _QUERY_CHUNK):
            chunk = cells[a : a + _QUERY_CHUNK]
            points = self.cell_points(chunk, torch.rand(chunk.numel(), 3, device=device))
            sigma = density_fn(points).reshape(-1)
            if sigma.numel() != chunk.numel():
                raise ValueError(f"density_fn returned {sigma.numel()} values for {chunk.numel()} points")
            # a NaN density (a diverging field) counts as empty this time, not as NaN for good
            sigma = torch.nan_to_num(sigma.to(torch.float32), nan=0.0).clamp(min=0.0)
            opacity[a : a + _QUERY_CHUNK] = 1.0 - torch.exp(-sigma * step_size)
        fresh = torch.zeros_like(flat).scatter_reduce_(0, cells, opacity, reduce="amax")
        visible = flat >= 0
        flat.copy_(torch.where(visible, torch.maximum(flat * self.ema_decay, fresh), flat))
        self._rebuild()
        return True

    @torch.no_grad()
    def mark_invisible_cells(
        self,
        K: Tensor,  # [3, 3] float32 pinhole intrinsics, pixels
        c2w: Tensor,  # [M, 4, 4] camera-to-world, OpenCV axes (x right, y down, z forward)
        width: int,
        height: int,
        near: float = 0.0,
    ) -> None:
        """Mark cells whose centre no camera sees as invisible (density -1, never occupied).

        Other cells keep their density and occupancy (a new grid stays occupied where seen).

        A camera sees a point when it lies more than ``near`` metres in front of it (camera z)
        and projects inside its ``width`` x ``height`` pixel image (``0 <= u < width``,
        ``0 <= v < height``).

        Args:
            K: [3, 3] float32 pinhole intrinsics, pixels (shared by every camera).
            c2w: [M, 4, 4] float32 camera-to-world poses (metres), OpenCV axes (x right, y down, z
                forward), at least one.
            width: image columns, pixels.
            height: image rows, pixels.
            near: distance in front of a camera (along its z, metres) below which it sees nothing.

        Raises:
            KernelInputError: for a wrong dtype, shape or device, no camera, sizes < 1, a ``near`` that is
                not finite and >= 0, or non-finite intrinsics or poses.
        """
        device = self.density.device
        check_tensor("K", K, dtype=torch.float32, shape=(3, 3), device=device)
        check_tensor("c2w", c2w, dtype=torch.float32, shape=(None, 4, 4), device=device)
        if c2w.shape[0] == 0:
            raise KernelInputError("c2w: expected at least one camera")
        check_int("width", width, 1)
        check_int("height", height, 1)
        if not 0.0 <= near < math.inf:
            raise KernelInputError(f"near: expected a finite distance >= 0 metres, got {near}")
        if not (bool(torch.isfinite(K).all()) and bool(torch.isfinite(c2w).all())):
            raise KernelInputError("K, c2w: expected finite intrinsics and poses")
        rot, origin = c2w[:, :3, :3], c2w[:, :3, 3]
        flat = self.density.view(-1)
        chunk = max(1, _PROJECT_CHUNK // c2w.shape[0])
        for a in range(0, self.n_cells, chunk):
            cells = torch.arange(a, min(a + chunk, self.n_cells), device=device)
            centres = self.cell_points(cells, torch.full((cells.numel(), 3), 0.5, device=device))
            cam = (centres[None] - origin[:, None]) @ rot  # [M, N, 3], camera frame
            pix = cam @ K.T
            z = cam[..., 2]
            seen = z > near
            u = pix[..., 0] / torch.where(seen, z, torch.ones_like(z))
            v = pix[..., 1] / torch.where(seen, z, torch.ones_like(z))
            seen &= (u >= 0) & (u < width) & (v >= 0) & (v < height)
            flat[cells[~seen.any(dim=0)]] = -1.0
        self.occupied &= self.density >= 0
        self._pack()

    def occupancy_fraction(self) -> float:
        """Fraction of all cells (every cascade) that are occupied.

        Returns:
            The occupied share of the ``n_cells`` cells, in [0, 1].
        """
        return float(self.occupied.float().mean())

    def _rebuild(self) -> None:
        """Threshold ``density`` into ``occupied`` and pack ``bitfield``."""
        visible = self.density >= 0
        thr = self._threshold()
        # a flat field (a new one: every cell's opacity equal up to float rounding, which puts the
        # mean above most cells) must come out fully occupied, not empty: cells within FLAT_MARGIN
        # of the threshold count as above it
        self.occupied.copy_((self.density > thr * (1.0 - FLAT_MARGIN)) & visible)
        self._pack()

    def _threshold(self) -> Tensor:
        """The occupancy threshold now (0-d tensor): min(mean over visible cells, ``threshold``)."""
        # invisible cells hold -1: clamped to 0 they add nothing to the sum (far cheaper than a
        # boolean-mask select of the visible ones at 128**3 cells)
        n_visible = (self.density >= 0).sum().clamp(min=1)
        mean = self.density.clamp(min=0.0).sum() / n_visible
        return torch.clamp(mean, max=self.threshold)

    def _pack(self) -> None:
        """Pack ``occupied`` into ``bitfield``."""
        bits = self.occupied.view(-1, 8).to(torch.uint8)
        shifts = torch.arange(8, device=bits.device, dtype=torch.uint8)
        self.bitfield.copy_((bits << shifts).sum(dim=1).to(torch.uint8))


def _touched_cells_reference(
    grid: OccupancyGrid,
    rays_o: Tensor,  # [N, 3] float32 world origins, metres
    rays_d: Tensor,  # [N, 3] float32 unit directions
    near: float,
    far: float,
) -> Tensor:
    """[C*R**3] bool: the cells holding a point ``o + t_k d`` (t_k of ``grid._walk_points(near, far)``, the
    point inside the outermost cascade) of some ray; the torch reference of the walk kernel."""
    t = grid._walk_points(near, far)
    touched = torch.zeros(grid.n_cells, dtype=torch.bool, device=grid.density.device)
    good = torch.isfinite(rays_o).all(dim=1) & torch.isfinite(rays_d).all(dim=1)  # the kernel skips the others
    rays_o, rays_d = rays_o[good], rays_d[good]
    chunk = max(1, _QUERY_CHUNK // t.numel())
    for a in range(0, rays_o.shape[0], chunk):
        points = rays_o[a : a + chunk, None] + rays_d[a : a + chunk, None] * t[None, :, None]
        cells, inside = grid._cells_of(points.reshape(-1, 3))
        touched[cells[inside]] = True
    return touched


@functools.cache
def _grid_funcs():
    """Taichi functions shared by the ray walk here and the marching kernel (built on first use, so that
    Taichi is imported only when a kernel runs):

    - ``ray_chord(rays, r, aabb, n_cascades)``: ray r's origin o and direction d (``rays[r, 0:6]``), the
      grid's centre and half size, the parallel-axis mask, the safe inverse direction, and the ray's
      entry and exit distances ``t_in, t_out`` through the outermost cascade's box (``t_in > t_out``:
      a miss);
    - ``locate(g, res, n_cascades)``: for ``g = (p - centre) / half``, the finest cascade c holding p
      (``c == n_cascades``: outside every one), its scale 2**c, and the cell's (i, j, k), clamped, as
      :meth:`OccupancyGrid._cells_of` computes them;
    - ``nonfinite_ray(rays, r, n)``: whether one of ``rays[r, 0:n]`` is NaN or infinite
      (:func:`~fastev_kernels.backend.taichi_nonfinite_row`).
    """
    import taichi as ti

    f32, i32 = ti.f32, ti.i32

    @ti.func
    def ray_chord(rays: ti.template(), r, aabb: ti.template(), n_cascades):
        o = ti.Vector([rays[r, 0], rays[r, 1], rays[r, 2]])
        d = ti.Vector([rays[r, 3], rays[r, 4], rays[r, 5]])
        lo = ti.Vector([aabb[0], aabb[1], aabb[2]])
        hi = ti.Vector([aabb[3], aabb[4], aabb[5]])
        centre = (lo + hi) * 0.5
        half = (hi - lo) * 0.5
        outer = half * ti.cast(1 << (n_cascades - 1), f32)
        parallel = ti.abs(d) <= _PARALLEL
        inv = ti.select(parallel, _BIG, 1.0 / ti.select(parallel, 1.0, d))
        ta = (centre - outer - o) * inv
        tb = (centre + outer - o) * inv
        return o, d, centre, half, parallel, inv, ti.min(ta, tb).max(), ti.max(ta, tb).min()

    @ti.func
    def locate(g, res, n_cascades):
        m = ti.abs(g).max()
        c = 0
        scale = 1.0
        while c < n_cascades and m > scale:
            c += 1
            scale *= 2.0
        ijk = ti.math.clamp(ti.cast(ti.floor((g * (1.0 / scale) + 1.0) * 0.5 * res), i32), 0, res - 1)
        return c, scale, ijk

    return ray_chord, locate, taichi_nonfinite_row()


@functools.cache
def _walk_kernel():
    """The Taichi ray walk of :meth:`OccupancyGrid.open_along_rays`: one thread per ray, visiting only
    the lattice points within the ray's chord of the outermost cascade's box (plus a margin of two
    points each side, so that rounding of the clip never drops one; points outside count for nothing)."""
    import taichi as ti

    f32, i32 = ti.f32, ti.i32
    arr = ti.types.ndarray

    ray_chord, locate, nonfinite_ray = _grid_funcs()

    @ti.func
    def visit(o, d, t, centre, inv_half, res, n_cascades, touched: ti.template()):
        c, _, ijk = locate((o + d * t - centre) * inv_half, res, n_cascades)
        if c < n_cascades:
            touched[((c * res + ijk[0]) * res + ijk[1]) * res + ijk[2]] = ti.u8(1)

    @ti.kernel
    def walk(
        rays: arr(dtype=f32, ndim=2),
        aabb: arr(dtype=f32, ndim=1),
        t: arr(dtype=f32, ndim=1),
        res: i32,
        n_cascades: i32,
        inv_spacing: f32,
        touched: arr(dtype=ti.u8, ndim=1),
    ):
        # rays[N, 6] = (origin, direction); t[T]: near + k * spacing, then far (the last entry)
        n_t = t.shape[0]
        for r in range(rays.shape[0]):
            o, d, centre, half, _, _, t_in, t_out = ray_chord(rays, r, aabb, n_cascades)
            inv_half = 1.0 / half
            if t_in <= t_out and not nonfinite_ray(rays, r, 6):  # a NaN or inf ray opens nothing
                near = t[0]
                k0 = ti.max(0, ti.cast(ti.floor((t_in - near) * inv_spacing), i32) - 2)
                k1 = ti.min(n_t - 2, ti.cast(ti.ceil((ti.min(t_out, t[n_t - 1]) - near) * inv_spacing), i32) + 2)
                for k in range(k0, k1 + 1):
                    visit(o, d, t[k], centre, inv_half, res, n_cascades, touched)
                visit(o, d, t[n_t - 1], centre, inv_half, res, n_cascades, touched)

    return planned(walk)


def _touched_cells_kernel(
    grid: OccupancyGrid,
    rays_o: Tensor,  # [N, 3] float32 world origins, metres
    rays_d: Tensor,  # [N, 3] float32 unit directions
    near: float,
    far: float,
) -> Tensor:
    """[C*R**3] bool: :func:`_touched_cells_reference` by the Taichi walk kernel."""
    device = grid.density.device
    t = grid._walk_points(near, far)
    ensure_taichi(device)
    touched = torch.zeros(grid.n_cells, dtype=torch.uint8, device=device)
    rays = torch.cat((rays_o.detach(), rays_d.detach()), dim=1).contiguous()  # [N, 6]
    _walk_kernel()(rays, grid.aabb, t, grid.resolution, grid.n_cascades, 1.0 / grid._walk_spacing(), touched)
    testing.note_launch("open_along_rays.walk")
    return touched.bool()
