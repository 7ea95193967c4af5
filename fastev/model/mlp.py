"""EventNeRF's model, the baseline: coarse and fine MLPs, each with its own Adam (``train.arch: mlp``)."""

from __future__ import annotations

import torch

from ..field.mlp import empty_networks
from ..settings.train import TrainSettings
from .base import Model
from .fused_adam import FusedAdam

__all__ = ["MLPModel"]


class MLPModel(Model):
    """Coarse and fine networks rendered by stratified + importance sampling; the event loss reads both
    levels' colours (EventNeRF trains the coarse network on the same loss)."""

    arch = "mlp"

    def event_colours(self, out: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        return [out["color"], out["color_coarse"]]

    def regularisers(self, out: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """EventNeRF's distortion loss (ldist) of the end rays, where the renderer computed it
        (``train.losses.ldist.weight`` > 0)."""
        return {"ldist": out["distortion"].mean()} if "distortion" in out else {}

    def optimizers(self, settings: TrainSettings) -> list[FusedAdam]:
        lr = settings.mlp.lr
        coarse, fine = self.field.param_groups(settings.mlp)
        opts = [FusedAdam(coarse, lr=lr), FusedAdam(fine + self._learned_threshold(), lr=lr)]
        return opts + self.threshold_optimizers(settings)

    def initial_report(self) -> dict[str, float]:
        """The starting optical depth per network (``MLPField.initial_optical_depth``)."""
        return self.field.initial_optical_depth()

    def initial_warning(self, report: dict[str, float], seed: int) -> str | None:
        """Says so when a network starts with no density (``empty_networks``)."""
        dead = empty_networks(report)
        if not dead:
            return None
        return (
            f"warning: at train.seed={seed} the MLP's {' and '.join(dead)} "
            f"network starts with no density (optical depth across the box "
            f"{', '.join(f'{k} {v:.2g}' for k, v in report.items())}); EventNeRF's density-head init "
            "N(0, 25) leaves such a network on the background for thousands of steps: try another "
            "train.seed (EventNeRF's configs pick one per scene)"
        )
