"""A renderer of its own fitted to events, built on fastev_kernels alone (no fastev).

    python -m fastev_kernels.examples.event_loss [--steps 30] [--device cpu]

A tiny hash-grid field (density and log intensity) renders two camera poses through an occupancy grid,
ray marching and compositing. The loss is the event term of EventNeRF and E-NeRF: between two poses a
pixel's events (polarity +-1 each) sum, times the contrast threshold C, to the change of its log
intensity, so the rendered change L(pose 1) - L(pose 0) is held to C x (its pixel's sum of polarities).
The events come from an analytic scene (a ball with a pattern of log intensity) rendered the same way
and read out as an ideal event camera would: one event per threshold crossed.
"""

from __future__ import annotations

import argparse
import math

import torch

from fastev_kernels.compositing import composite
from fastev_kernels.hash_encoding import HashGridEncoding
from fastev_kernels.marching import march_rays
from fastev_kernels.occupancy import OccupancyGrid

AABB = (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0)  # the scene's box, metres
C = 0.05  # contrast threshold: log-intensity change per event
STEP = 0.04  # marching step, metres
POSES = (0.0, 0.4)  # the two poses' turns about the y axis, radians


def camera_rays(angle: float, size: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """A size x size pinhole camera 3 m from the origin, turned by ``angle`` about y, looking at the
    origin: ray origins [size**2, 3] (metres) and unit directions [size**2, 3], row by row."""
    v, u = torch.meshgrid(
        torch.arange(size, device=device) + 0.5, torch.arange(size, device=device) + 0.5, indexing="ij"
    )
    focal = 1.2 * size  # pixels: the ball fills about the middle half of the image
    d_cam = torch.stack(((u - size / 2) / focal, (v - size / 2) / focal, torch.ones_like(u)), -1).reshape(-1, 3)
    c, s = math.cos(angle), math.sin(angle)
    cam_to_world = torch.tensor([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]], device=device)
    d = torch.nn.functional.normalize(d_cam @ cam_to_world.T, dim=1)
    return (-3.0 * cam_to_world[:, 2]).expand_as(d).contiguous(), d


def target_field(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # [N, 3] metres
    """The analytic scene: density [N] (1/m) of a ball of radius 0.6, log intensity [N, 1]."""
    sigma = 40.0 * torch.sigmoid(30.0 * (0.6 - x.norm(dim=1)))
    return sigma, (0.6 * torch.sin(5.0 * x[:, 0]) * torch.cos(4.0 * x[:, 1]))[:, None]


class Field(torch.nn.Module):
    """Hash grid over the box, then a small MLP: density [N] (softplus) and log intensity [N, 1]."""

    def __init__(self):
        super().__init__()
        self.encoding = HashGridEncoding(
            n_levels=4, log2_table_size=12, base_resolution=4, finest_resolution=32, init_scale=0.1
        )
        self.mlp = torch.nn.Sequential(
            torch.nn.Linear(self.encoding.out_dim, 32), torch.nn.ReLU(), torch.nn.Linear(32, 2)
        )

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:  # [N, 3] metres
        h = self.mlp(self.encoding(((x + 1.0) / 2.0).clamp(0.0, 1.0)))
        return 10.0 * torch.nn.functional.softplus(h[:, 0]), h[:, 1:].contiguous()


def render(field, grid: OccupancyGrid, rays: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """Log intensity [R] of each ray: the field composited over the samples the grid lets through."""
    samples = march_rays(*rays, grid, near=1.0, far=5.0, step_size=STEP)
    sigma, log_intensity = field(samples.positions(*rays))
    return composite(sigma, log_intensity, samples.t_starts, samples.t_ends, samples.packed_info)[0][:, 0]


def simulate_events(size: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """The target scene's events from pose 0 to pose 1: pixel index [E] (int64) and polarity [E] (+-1.0)."""
    full = OccupancyGrid(AABB, resolution=16).to(device)  # new: every cell occupied
    with torch.no_grad():
        change = render(target_field, full, camera_rays(POSES[1], size, device)) - render(
            target_field, full, camera_rays(POSES[0], size, device)
        )
    crossings = torch.trunc(change / C).long()  # [P] signed thresholds crossed
    pixels = torch.repeat_interleave(torch.arange(change.numel(), device=device), crossings.abs())
    return pixels, torch.sign(crossings[pixels]).float()


def fit(steps: int = 30, size: int = 16, device: str | torch.device = "cpu", seed: int = 0) -> list[float]:
    """Fit a new Field to the target's events for ``steps`` Adam steps; returns the loss of each step
    (mean over pixels of the squared error of the log-intensity change). Seeds torch's generator (the
    occupancy grid draws the cells it refreshes from it)."""
    device = torch.device(device)
    torch.manual_seed(seed)
    pixels, polarity = simulate_events(size, device)
    measured = C * torch.zeros(size * size, device=device).index_add_(0, pixels, polarity)  # [P]
    field, grid = Field().to(device), OccupancyGrid(AABB, resolution=16, warmup_steps=8).to(device)
    rays = [camera_rays(angle, size, device) for angle in POSES]
    optimiser = torch.optim.Adam(field.parameters(), lr=1e-2)
    losses = []
    for step in range(steps):
        grid.update(step, lambda x: field(x)[0], step_size=STEP)
        loss = (render(field, grid, rays[1]) - render(field, grid, rays[0]) - measured).square().mean()
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    return losses


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    losses = fit(args.steps, device=args.device)
    print(f"event loss: {losses[0]:.4g} at the first step, {losses[-1]:.4g} after {len(losses)}")
