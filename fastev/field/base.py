"""What every radiance field of fastev provides to the renderer and the trainer."""

from __future__ import annotations

import torch


class Field(torch.nn.Module):
    """A field maps world points (metres) to density (1/m) and colour / intensity in [0, 1].

    Subclasses set ``channels`` (1 for mono, 3 for colour) and ``arch`` ("hashgrid" | "mlp"), and
    implement ``density(positions [N, 3]) -> sigma [N]`` and
    ``forward(positions [N, 3], directions [N, 3]) -> (sigma [N], colour [N, channels])``.
    """

    arch: str = ""
    channels: int = 1


class TruncExp(torch.autograd.Function):
    """exp with its gradient clamped (instant-ngp's density activation)."""

    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return torch.exp(x)

    @staticmethod
    def backward(ctx, g):
        (x,) = ctx.saved_tensors
        return g * torch.exp(x.clamp(-15, 15))


def trunc_exp(x: torch.Tensor) -> torch.Tensor:
    return TruncExp.apply(x)
