"""How many pixels a training step draws: ``train.sampling.rays_per_step``, in whole patches and windows,
and, for a model that marches before rendering with ``adaptive_rays``, adapted after each step so that a
step marches about ``target_samples`` samples."""

from __future__ import annotations

from ..settings.train import SamplingSettings

__all__ = ["RayBudget"]


class RayBudget:
    """The step's pixel count; ``rays_per_step`` is saved in checkpoints."""

    def __init__(self, sampling: SamplingSettings, windows_per_step: int, adapts: bool):
        self.sampling, self.adapts = sampling, adapts and sampling.adaptive_rays
        self.quantum = max(1, sampling.patch_size**2 if sampling.uses_patches else 1) * windows_per_step
        self.rays_per_step = sampling.rays_per_step

    def n_pixels(self) -> int:
        """The pixels of the next step: ``rays_per_step`` rounded down to whole quanta, at least one."""
        return max(self.quantum, (self.rays_per_step // self.quantum) * self.quantum)

    def update(self, n_samples: int, n_pixels: int) -> None:
        """After a step that marched ``n_samples`` samples on ``n_pixels`` pixels (two rays each)."""
        if not self.adapts:
            return
        s = self.sampling
        want = s.target_samples / (2 * (n_samples / (2 * n_pixels)))
        # up slowly (moving average), down at once when a step marched far more than the target
        new = want if n_samples > 1.5 * s.target_samples else 0.9 * self.rays_per_step + 0.1 * want
        self.rays_per_step = int(min(s.max_rays_per_step, max(256, new)))
