"""The fast field: a Taichi multi-resolution hash encoding with tiny MLPs (instant-ngp style)."""

from __future__ import annotations

import torch
from torch import nn

from fastev_kernels.hash_encoding import HashGridEncoding

from ..settings.train import HashGridSettings
from .base import Field, trunc_exp

__all__ = ["HashGridField"]


def _mlp(d_in: int, hidden: int, d_out: int, layers: int) -> nn.Sequential:
    mods: list[nn.Module] = []
    d = d_in
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.ReLU(inplace=True)]
        d = hidden
    mods.append(nn.Linear(d, d_out))
    return nn.Sequential(*mods)


class HashGridField(Field):
    """Density from hash features -> 1 x ``hidden`` MLP; colour from its geometric features ->
    ``color_layers`` x ``hidden`` MLP. View-independent (event scenes are mostly Lambertian).

    aabb: (xmin, ymin, zmin, xmax, ymax, zmax) metres; points outside get density 0.
    """

    arch = "hashgrid"

    def __init__(self, aabb, channels: int, cfg: HashGridSettings):
        super().__init__()
        self.channels = channels
        self.register_buffer("aabb", torch.tensor(aabb, dtype=torch.float32))
        self.encoding = HashGridEncoding(
            n_levels=cfg.n_levels,
            n_features=cfg.n_features,
            log2_table_size=cfg.log2_table_size,
            base_resolution=cfg.base_resolution,
            finest_resolution=cfg.finest_resolution,
            half_reads=cfg.half_table_reads,
        )
        self.geo_features = cfg.geo_features
        self.density_bias = float(cfg.density_bias)
        self.density_net = _mlp(self.encoding.out_dim, cfg.hidden, 1 + self.geo_features, 1)
        self.color_net = _mlp(self.geo_features, cfg.hidden, channels, cfg.color_layers)

    def _normalise(self, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        lo, hi = self.aabb[:3], self.aabb[3:]
        u = (positions - lo) / (hi - lo)
        clamped = u.clamp(0, 1)
        inside = (clamped == u).all(dim=-1)  # 0 <= u <= 1 (NaN: outside): two ops, not four
        return clamped.contiguous(), inside

    def _geometry(self, positions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        u, inside = self._normalise(positions)
        h = self.density_net(self.encoding(u))
        # one split, not two slices: its backward is one cat, theirs a zero tensor and a copy each, then their sum
        raw, geo = h.split([1, self.geo_features], dim=1)
        sigma = trunc_exp(raw.squeeze(1) + self.density_bias) * inside
        return sigma, geo

    def density(self, positions: torch.Tensor) -> torch.Tensor:
        return self._geometry(positions)[0]

    def forward(self, positions: torch.Tensor, directions: torch.Tensor):
        sigma, geo = self._geometry(positions)
        return sigma, torch.sigmoid(self.color_net(geo))

    def param_groups(self, cfg: HashGridSettings) -> list[dict]:
        """Adam groups: the hash table without weight decay, the MLPs with it."""
        return [
            {"params": [self.encoding.table], "weight_decay": 0.0},
            {
                "params": list(self.density_net.parameters()) + list(self.color_net.parameters()),
                "weight_decay": cfg.weight_decay,
            },
        ]
