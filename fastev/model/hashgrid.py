"""The fast model: a hash-grid field rendered by occupancy-grid marching (``train.arch: hashgrid``)."""

from __future__ import annotations

import torch

from ..settings.train import TrainSettings
from .base import Model
from .fused_adam import FusedAdam

__all__ = ["HashGridModel"]


class HashGridModel(Model):
    """A hash-grid field: one Adam over the table (no weight decay) and the MLPs; samples marched through
    the occupancy grid before rendering, so a step can be cut to a sample budget."""

    arch = "hashgrid"

    def march(self, rays_o, rays_d, jitter):
        return self.renderer.march(rays_o, rays_d, jitter)

    @staticmethod
    def samples_per_ray(samples) -> torch.Tensor:
        return samples.packed_info[:, 1]

    def optimizers(self, settings: TrainSettings) -> list[FusedAdam]:
        hc = settings.hashgrid
        groups = self.field.param_groups(hc)
        extra = self._learned_threshold()
        if extra:
            groups.append({"params": extra, "weight_decay": 0.0})
        return [FusedAdam(groups, lr=hc.lr, eps=hc.eps, betas=(0.9, 0.99))] + self.threshold_optimizers(settings)

    @property
    def adapts_rays(self) -> bool:
        return True

    def update_grid(self, step: int) -> bool:
        return self.renderer.update_grid(step)

    def reopen_grid(self, rays_o, rays_d) -> int:
        return self.renderer.reopen_grid(rays_o, rays_d)

    @property
    def has_grid(self) -> bool:
        return True

    def occupancy(self) -> float:
        return self.renderer.grid.occupancy_fraction()
