"""EventNeRF's field, the baseline: positional encoding + 8 x 256 MLPs, coarse and fine networks.

As in EventNeRF (and NeRF): 12 position / 4 direction frequencies, a skip connection into layer 4,
density from the trunk, colour from trunk features + encoded view direction through one 128-wide
layer, coarse 64 + fine 128 samples (the renderer does the hierarchical sampling).
"""
from __future__ import annotations

import torch
from torch import nn

from .base import Field

__all__ = ["NeRFMLP", "MLPField", "positional_encoding"]


def positional_encoding(x: torch.Tensor,  # [N, D]
                        n_freqs: int) -> torch.Tensor:  # [N, D * (1 + 2 n_freqs)]
    freqs = 2.0 ** torch.arange(n_freqs, device=x.device, dtype=x.dtype)
    xb = x[:, None, :] * freqs[None, :, None]
    return torch.cat([x, torch.sin(xb).flatten(1), torch.cos(xb).flatten(1)], dim=-1)


class NeRFMLP(nn.Module):
    def __init__(self, channels: int, cfg: dict):
        super().__init__()
        self.pos_freqs, self.dir_freqs = cfg["pos_freqs"], cfg["dir_freqs"]
        self.use_viewdirs = bool(cfg["use_viewdirs"])
        d_pos = 3 * (1 + 2 * self.pos_freqs)
        d_dir = 3 * (1 + 2 * self.dir_freqs)
        w, self.skip = cfg["width"], cfg["skip"]
        self.trunk = nn.ModuleList()
        for i in range(cfg["depth"]):
            d_in = d_pos if i == 0 else (w + d_pos if i == self.skip else w)
            self.trunk.append(nn.Linear(d_in, w))
        self.sigma = nn.Linear(w, 1)
        if self.use_viewdirs:
            self.feature = nn.Linear(w, w)
            self.view = nn.Linear(w + d_dir, w // 2)
            self.rgb = nn.Linear(w // 2, channels)
        else:
            self.rgb = nn.Linear(w, channels)

    def forward(self, positions: torch.Tensor, directions: torch.Tensor):
        xe = positional_encoding(positions, self.pos_freqs)
        h = xe
        for i, layer in enumerate(self.trunk):
            if i == self.skip:
                h = torch.cat([h, xe], dim=-1)
            h = torch.relu(layer(h))
        sigma = torch.relu(self.sigma(h)[:, 0])
        if self.use_viewdirs:
            de = positional_encoding(directions, self.dir_freqs)
            h = torch.relu(self.view(torch.cat([self.feature(h), de], dim=-1)))
        return sigma, torch.sigmoid(self.rgb(h))


class MLPField(Field):
    """Coarse and fine NeRF MLPs (separate networks and optimisers, as EventNeRF)."""

    arch = "mlp"

    def __init__(self, aabb, channels: int, cfg: dict):
        super().__init__()
        self.channels = channels
        self.register_buffer("aabb", torch.tensor(aabb, dtype=torch.float32))
        self.coarse = NeRFMLP(channels, cfg)
        self.fine = NeRFMLP(channels, cfg)

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        dummy = torch.zeros_like(positions)
        dummy[:, 2] = 1
        return self.fine(positions, dummy)[0]

    def forward(self, positions: torch.Tensor, directions: torch.Tensor):
        return self.fine(positions, directions)

    def param_groups(self, cfg: dict) -> list[list[nn.Parameter]]:
        """Two optimisers' parameter lists: coarse, fine."""
        return [list(self.coarse.parameters()), list(self.fine.parameters())]
