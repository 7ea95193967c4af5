"""Benchmark cases for rendering: occupancy-grid update and ray walk, ray marching, volume compositing.

``bench_cases(device, quick)`` returns zero-argument callables over pre-built inputs; a runner
times them (CUDA-synchronised medians). Realistic sizes (quick=False): a 128**3 grid over
[-1, 1]**3 whose occupied cells form a spherical shell, 4096 rays from 16 cameras around it,
step sqrt(3)/1024 (about 2**18 samples); compositing of 4096 rays x 64 samples, 3 channels.

Marching and the grid update have no backward: their ``*_fwdbwd`` entries run the forward. The
grid update is torch code (no Taichi kernel): its ``ref_*`` entries are the same call. The walk of
``OccupancyGrid.open_along_rays`` (the cells 4096 camera rays cross, visited every quarter cell) is
timed as the Taichi kernel against its torch reference, without the grid-wide update that follows.
"""

import math

import torch

from fastev_kernels.compositing import _composite_reference, composite
from fastev_kernels.marching import _march_rays_reference, march_rays
from fastev_kernels.occupancy import OccupancyGrid, _touched_cells_kernel, _touched_cells_reference

_STEP = math.sqrt(3) / 1024
_SHELL_RADIUS = 0.6
_SHELL_HALF_WIDTH = 0.02


def _shell_density(x: torch.Tensor) -> torch.Tensor:
    """sigma (1/m): 200 inside a spherical shell of radius 0.6 m and width 0.04 m, 0 elsewhere."""
    return 200.0 * ((x.norm(dim=-1) - _SHELL_RADIUS).abs() < _SHELL_HALF_WIDTH).float()


def _camera_rays(n_rays: int, n_cameras: int, device: str, generator: torch.Generator):
    """Rays through random pixels of cameras on a 2.5 m sphere looking at the origin (30 deg fov)."""
    k = torch.arange(n_cameras, dtype=torch.float32)
    z = 1.0 - 2.0 * (k + 0.5) / n_cameras  # Fibonacci sphere
    phi = k * math.pi * (3.0 - math.sqrt(5.0))
    centres = 2.5 * torch.stack((torch.sqrt(1 - z * z) * torch.cos(phi), torch.sqrt(1 - z * z) * torch.sin(phi), z), 1)
    forward = -centres / centres.norm(dim=1, keepdim=True)
    up = torch.tensor([0.0, 0.0, 1.0]).expand_as(forward)
    right = torch.linalg.cross(forward, up)
    right = right / right.norm(dim=1, keepdim=True).clamp(min=1e-6)
    down = torch.linalg.cross(forward, right)
    cam = torch.randint(n_cameras, (n_rays,), generator=generator)
    pix = (torch.rand(n_rays, 2, generator=generator) * 2 - 1) * math.tan(math.radians(15))
    d = forward[cam] + pix[:, :1] * right[cam] + pix[:, 1:] * down[cam]
    d = d / d.norm(dim=1, keepdim=True)
    return centres[cam].to(device).contiguous(), d.to(device).contiguous()


def _grid_update_case(device: str, resolution: int, step: int, label: str) -> dict:
    grid = OccupancyGrid([-1, -1, -1, 1, 1, 1], resolution=resolution, warmup_steps=256).to(device)
    grid.update(0, _shell_density, _STEP)

    def run():
        grid.update(step, _shell_density, _STEP)

    items = grid.n_cells if step < grid.warmup_steps else 2 * int(grid.occupied.sum())
    return {
        "op": f"occupancy_update[{label}]",
        "size": f"{resolution}^3 cells",
        "items": items,
        "unit": "points",
        "kernel_fwd": run,
        "kernel_fwdbwd": run,
        "ref_fwd": run,
        "ref_fwdbwd": run,
    }


def _march_case(device: str, resolution: int, n_rays: int) -> dict:
    generator = torch.Generator().manual_seed(0)
    grid = OccupancyGrid([-1, -1, -1, 1, 1, 1], resolution=resolution).to(device)
    torch.manual_seed(0)  # the update's random points in cells: the same grid, hence samples, every run
    grid.update(0, _shell_density, _STEP)
    rays_o, rays_d = _camera_rays(n_rays, 16, device, generator)
    jitter = torch.rand(n_rays, generator=generator).to(device)
    kw = dict(near=0.05, far=10.0, step_size=_STEP, jitter=jitter)
    n_samples = march_rays(rays_o, rays_d, grid, **kw).t_starts.numel()

    def kernel():
        return march_rays(rays_o, rays_d, grid, **kw)

    def reference():
        return _march_rays_reference(rays_o, rays_d, grid, **kw)

    return {
        "op": "march_rays",
        "size": f"R={n_rays} grid={resolution}^3 S={n_samples}",
        "items": n_samples,
        "unit": "samples",
        "kernel_fwd": kernel,
        "kernel_fwdbwd": kernel,
        "ref_fwd": reference,
        "ref_fwdbwd": reference,
    }


def _walk_case(device: str, resolution: int, n_rays: int) -> dict:
    generator = torch.Generator().manual_seed(2)
    grid = OccupancyGrid([-1, -1, -1, 1, 1, 1], resolution=resolution).to(device)
    rays_o, rays_d = _camera_rays(n_rays, 16, device, generator)
    near, far = 0.05, 10.0
    t = grid._walk_points(near, far)
    n_points = int(((t >= 2.5 - math.sqrt(3)) & (t <= 2.5 + math.sqrt(3))).sum()) * n_rays  # about the chords

    def kernel():
        return _touched_cells_kernel(grid, rays_o, rays_d, near, far)

    def reference():
        return _touched_cells_reference(grid, rays_o, rays_d, near, far)

    return {
        "op": "occupancy_walk",
        "size": f"R={n_rays} grid={resolution}^3 T={t.numel()}",
        "items": n_points,
        "unit": "points",
        "kernel_fwd": kernel,
        "kernel_fwdbwd": kernel,
        "ref_fwd": reference,
        "ref_fwdbwd": reference,
    }


def _composite_case(device: str, n_rays: int, per_ray: int, channels: int) -> dict:
    generator = torch.Generator().manual_seed(1)
    n = n_rays * per_ray
    counts = torch.full((n_rays,), per_ray, dtype=torch.int64)
    packed_info = torch.stack((torch.arange(n_rays) * per_ray, counts), 1).to(torch.int32).to(device)
    t_starts = (1.0 + _STEP * torch.arange(per_ray, dtype=torch.float32)).repeat(n_rays).to(device)
    t_ends = t_starts + _STEP
    sigmas = (50.0 * torch.rand(n, generator=generator)).to(device).requires_grad_(True)
    values = torch.rand(n, channels, generator=generator).to(device).requires_grad_(True)
    grad_color = torch.randn(n_rays, channels, generator=generator).to(device)
    grad_depth = torch.randn(n_rays, generator=generator).to(device)

    def forward(fn):
        def run():
            with torch.no_grad():
                return fn(sigmas, values, t_starts, t_ends, packed_info)

        return run

    def forward_backward(fn):
        def run():
            color, depth, opacity, _ = fn(sigmas, values, t_starts, t_ends, packed_info)
            loss = (color * grad_color).sum() + (depth * grad_depth).sum() + opacity.sum()
            return torch.autograd.grad(loss, (sigmas, values))

        return run

    return {
        "op": "composite",
        "size": f"R={n_rays} x {per_ray} samples C={channels}",
        "items": n,
        "unit": "samples",
        "kernel_fwd": forward(composite),
        "kernel_fwdbwd": forward_backward(composite),
        "ref_fwd": forward(_composite_reference),
        "ref_fwdbwd": forward_backward(_composite_reference),
    }


def bench_cases(device: str, quick: bool) -> list[dict]:
    """Grid update (warm-up: every cell; afterwards: occupied plus random cells), marching, compositing;
    marching and compositing also with the value checks off."""
    resolution, n_rays, per_ray = (32, 256, 16) if quick else (128, 4096, 64)
    return [
        _grid_update_case(device, resolution, 0, "warm-up"),
        _grid_update_case(device, resolution, 256, "after warm-up"),
        {**_march_case(device, resolution, n_rays), "checks_off": True},  # also timed with the checks off
        _walk_case(device, resolution, n_rays),
        {**_composite_case(device, n_rays, per_ray, 3), "checks_off": True},
    ]
