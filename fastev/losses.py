"""The losses of PAEv3d on top of EventNeRF's event loss.

Notation: I is a rendered display value in [0, 1]; L = log(I^gamma + eps) its log intensity as the
event camera sees it; E(u) = C * sum(p) the accumulated polarity of a window at pixel u.
"""
from __future__ import annotations

import torch

from fastev_kernels.patch_grad import patch_gradient

__all__ = ["log_intensity", "event_loss", "gradient_loss", "geometry_loss", "opacity_threshold"]


def log_intensity(intensity: torch.Tensor, gamma: float, eps: float) -> torch.Tensor:
    """log(I^gamma + eps), I clamped to >= 0 (any shape)."""
    return torch.log(intensity.clamp(min=0) ** gamma + eps)


def event_loss(log_start: torch.Tensor,  # [R] L at the window's start pose
               log_end: torch.Tensor,    # [R] L at the window's end pose
               target: torch.Tensor,     # [R] C * accumulated polarity of the window
               ) -> torch.Tensor:
    """EventNeRF's event loss: MSE between the rendered log difference and the events."""
    return torch.mean((log_end - log_start - target) ** 2)


def gradient_loss(log_patches: torch.Tensor,  # [P, n, n] L at the window's start, laid out as patches
                  flow: torch.Tensor,         # [P, n, n, 2] prior displacement over the window, pixels (dx, dy)
                  target: torch.Tensor,       # [P, n, n] C * accumulated polarity
                  valid: torch.Tensor | None = None,  # [P] bool: patches whose window has a motion prior
                  max_flow_px: float | None = None,
                  min_flow_px: float = 0.0,
                  ) -> torch.Tensor:
    """The linearised event generation model: E(u) ~ -grad L(u) . v(u) dt (L1).

    grad L is the finite difference inside each rendered patch (Taichi kernel). Only pixels whose
    displacement over the window is at least ``min_flow_px`` and at most ``max_flow_px`` pixels
    count (None: no upper bound). The model is a first-order expansion; on the simulator's ground
    truth it predicts the events worse than "no events" beyond a few pixels, and below about one
    pixel, where a displacement makes at most one quantised event (``tools/check_event_model.py``).
    """
    gx, gy = patch_gradient(log_patches.unsqueeze(-1).contiguous())
    pred = -(gx[..., 0] * flow[..., 0] + gy[..., 0] * flow[..., 1])
    err = (pred - target).abs()
    keep = torch.ones_like(err, dtype=torch.bool)
    if valid is not None:
        keep &= valid[:, None, None]
    if max_flow_px is not None:
        keep &= flow.norm(dim=-1) <= max_flow_px
    if min_flow_px > 0:
        keep &= flow.norm(dim=-1) >= min_flow_px
    if not bool(keep.any()):
        return log_patches.sum() * 0.0
    return err[keep].mean()


def geometry_loss(flow_magnitude: torch.Tensor,  # [R] |prior flow| at event rays, pixels
                  depth: torch.Tensor,           # [R] rendered depth, metres (> 0)
                  opacity: torch.Tensor,         # [R] accumulated opacity AO of the rays
                  threshold: float,
                  ) -> torch.Tensor:
    """L1 between |F| / max|F| and D_min / D over rays with AO >= threshold and non-zero flow.

    Under a locally translating camera flow magnitude is proportional to inverse depth; both sides
    are normalised over the batch, so the unknown scale drops out.
    """
    keep = (opacity >= threshold) & (flow_magnitude > 0) & (depth > 1e-6)
    if int(keep.sum()) < 2:
        return depth.sum() * 0.0
    f = flow_magnitude[keep]
    d = depth[keep]
    inv = d.min().detach() / d
    return (f / f.max() - inv).abs().mean()


def opacity_threshold(step: int, maximum: float, warmup_steps: int) -> float:
    """The opacity gate: ramps linearly from 0 to ``maximum`` over ``warmup_steps`` steps."""
    if warmup_steps <= 0:
        return float(maximum)
    return float(maximum) * min(1.0, step / warmup_steps)
