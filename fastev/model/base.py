"""What every trainable model of fastev is: a renderer (field + its sampling), the contrast threshold and,
optionally, per-pixel threshold offsets; one subclass per architecture says how it marches, renders,
what it optimises and which of its outputs the event loss reads."""

from __future__ import annotations

import math

import torch

from ..rendering import Renderer
from ..settings.train import TrainSettings
from .fused_adam import FusedAdam

__all__ = ["Model"]


class Model(torch.nn.Module):
    """Everything that trains or is saved: the renderer (field + occupancy grid), log C and, with
    ``pixel_shape`` (H, W), the per-pixel log-threshold offsets ``pixel_log_c`` [2, H, W] (C+, C-).

    Subclasses (one per ``train.arch``) add no weights of their own: a checkpoint's keys are the same
    for every architecture's model class (``renderer.*``, ``log_c``, ``pixel_log_c``, ``pixel_seen``).
    """

    arch: str = ""

    def __init__(
        self,
        renderer: Renderer,
        contrast_threshold: float,
        learn_threshold: bool,
        pixel_shape: tuple[int, int] | None = None,
        local_px: int | None = None,
    ):
        super().__init__()
        self.renderer = renderer
        self.local_px = local_px  # centre_thresholds: None, the global mean; R, the mean within R pixels
        self.log_c = torch.nn.Parameter(torch.tensor(math.log(contrast_threshold)), requires_grad=learn_threshold)
        self.pixel_log_c = None if pixel_shape is None else torch.nn.Parameter(torch.zeros(2, *pixel_shape))
        if pixel_shape is not None:  # [2, H, W] pixel-polarities some step's events have spoken for
            self.register_buffer("pixel_seen", torch.zeros(2, *pixel_shape, dtype=torch.bool))

    @property
    def field(self):
        return self.renderer.field

    # ------------------------------------------------------------------ what each architecture says
    def march(
        self,
        rays_o: torch.Tensor,  # [R, 3] world origins, metres
        rays_d: torch.Tensor,  # [R, 3] unit directions
        jitter: torch.Tensor,  # [R] in [0, 1)
    ):
        """The rays' samples, before rendering (None where the architecture samples while rendering)."""
        return None

    @staticmethod
    def samples_per_ray(samples) -> torch.Tensor | None:  # [R] int32 samples of each ray
        """The number of samples of each ray of ``march``'s result (None: unknown before rendering)."""
        return None

    def render_training(
        self,
        rays_o: torch.Tensor,  # [2R, 3] a window's start rays, then its end rays
        rays_d: torch.Tensor,  # [2R, 3]
        jitter: torch.Tensor,  # [2R]
        samples=None,
    ) -> dict[str, torch.Tensor]:
        """A training step's render of window pairs (``Renderer.forward`` with ``pairs``)."""
        return self.renderer(rays_o, rays_d, jitter=jitter, samples=samples, pairs=True)

    def event_colours(self, out: dict[str, torch.Tensor]) -> list[torch.Tensor]:
        """The rendered colours [2R, C] the event loss compares (each level's, summed)."""
        return [out["color"]]

    def regularisers(self, out: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The architecture's own losses of a training render, by name (none here)."""
        return {}

    def optimizers(self, settings: TrainSettings) -> list[FusedAdam]:
        """The optimisers of this model's weights, log C among them where it learns (and the per-pixel
        thresholds' own Adam last, when the model has them)."""
        raise NotImplementedError

    def threshold_optimizers(self, settings: TrainSettings) -> list[FusedAdam]:
        """The per-pixel thresholds' own Adam (none without train.event.pixel_thresholds)."""
        if self.pixel_log_c is None:
            return []
        return [FusedAdam([self.pixel_log_c], lr=settings.event.pixel_threshold_lr, betas=(0.9, 0.99))]

    def _learned_threshold(self) -> list[torch.nn.Parameter]:
        return [self.log_c] if self.log_c.requires_grad else []

    @property
    def adapts_rays(self) -> bool:
        """Whether a step's ray count follows the samples it marched (``train.sampling.adaptive_rays``)."""
        return False

    def update_grid(self, step: int) -> bool:
        """The occupancy grid's update at ``step`` (False: none, or no grid)."""
        return False

    def reopen_grid(
        self,
        rays_o: torch.Tensor,  # [N, 3] world origins, metres
        rays_d: torch.Tensor,  # [N, 3] unit directions
    ) -> int:
        """Open the occupancy-grid cells these rays cross; the number opened (0 without a grid)."""
        return 0

    @property
    def has_grid(self) -> bool:
        return False

    def occupancy(self) -> float | None:
        """The occupancy grid's occupied fraction (None without a grid)."""
        return None

    def initial_report(self) -> dict[str, float] | None:
        """Figures of the freshly built model for the run's summary (None: nothing to report)."""
        return None

    def initial_warning(self, report: dict[str, float], seed: int) -> str | None:
        """A warning about ``initial_report``'s figures at ``train.seed`` = ``seed`` (None: all is well)."""
        return None

    def scalars(self) -> dict[str, float]:
        """The model's figures for a logged step: C, and the per-pixel thresholds' RMS log offset and the
        occupied fraction of the grid where the model has them."""
        out = {"C": float(torch.exp(self.log_c.detach()))}
        for key, value in (("pixel_threshold_rms", self.threshold_rms()), ("occupancy", self.occupancy())):
            if value is not None:
                out[key] = value
        return out

    def threshold_rms(self) -> float | None:
        """RMS log offset of the pixel-polarities learned so far (None without per-pixel thresholds)."""
        if self.pixel_log_c is None:
            return None
        moved = self.pixel_log_c.detach()[self.pixel_seen]
        return float(moved.square().mean().sqrt()) if moved.numel() else 0.0

    # ------------------------------------------------------------------ per-pixel thresholds
    @torch.no_grad()
    def centre_thresholds(
        self,
        counts: torch.Tensor,  # [R] accumulated polarity of the step's pixels
        y: torch.Tensor,  # [R] int64 rows
        x: torch.Tensor,  # [R] int64 columns
    ) -> None:
        """After a step: mark the step's event pixels as seen and shift the offsets so that their mean
        over every pixel-polarity seen so far is 0. The event loss alone would shrink every threshold
        together with the field's contrast (a smaller C and a flatter field fit the events better and
        better); centred, the offsets are relative and C keeps the scale. With ``local_px`` = R each
        seen offset is shifted by the mean of the seen offsets of its polarity within R pixels (a
        (2R+1)^2 box) instead: what varies smoothly across the image is left to the field, whose own
        errors would otherwise be taken for thresholds, and only the pixel-to-pixel part stays."""
        ev = counts != 0
        self.pixel_seen[(counts[ev] < 0).long(), y[ev], x[ev]] = True
        seen = self.pixel_seen.to(self.pixel_log_c.dtype)
        if self.local_px is None:
            self.pixel_log_c.sub_(seen * ((self.pixel_log_c * seen).sum() / seen.sum().clamp(min=1.0)))
            return
        k = 2 * self.local_px + 1

        def box_sum(a: torch.Tensor) -> torch.Tensor:  # [2, H, W] -> [2, H, W], zero outside the image
            return torch.nn.functional.avg_pool2d(a[:, None], k, 1, self.local_px, count_include_pad=True)[:, 0] * k * k

        # the box applied twice (a tent): its spectrum is >= 0, so repeated centring never amplifies a
        # pattern (one box's negative lobes grew a checkerboard 1.2x a step until training diverged)
        local_mean = box_sum(box_sum(self.pixel_log_c * seen)) / box_sum(box_sum(seen)).clamp(min=1.0)
        self.pixel_log_c.sub_(seen * local_mean)
