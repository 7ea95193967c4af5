"""The motion prior's settings (``priors`` in ``configs/priors.yaml``), typed; the method is
``fastev.priors.cmax``'s."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Literal

from .core import Settings, build, setting

__all__ = ["CMaxSettings", "MODELS"]

MODELS = ("translation", "homography", "patch_flow", "grid_flow")  # fastev_kernels.event_warp.MODELS


@dataclass(frozen=True)
class CMaxSettings(Settings):
    """Every setting of the motion prior (``priors`` in ``configs/priors.yaml``, which holds the defaults:
    ``defaults()``; a config's section: ``build(CMaxSettings, cfg["priors"], "priors", sources)``).

    model: "grid_flow" (default, chosen by ground-truth flow error on the benchmark scenes),
        "homography" (the paper's), "patch_flow" (separate parallax layers) or "translation".
    patch_grid: (rows, cols) of flow patches for patch_flow.
    grid_nodes: (rows, cols) of flow nodes for grid_flow (each >= 2).
    grid_smooth: weight of grid_flow's smoothness penalty (0: none).
    grid_events_per_node: grid_flow moves a node of a stage only if at least this many events lie
        around it (bilinear weights); the others keep the coarser stage's field.
    epipolar: grid_flow with known camera motion: "auto" (use the scene's poses where given), "poses"
        (require them: an events-only scene is an error) or "none" (ignore them). With poses a node's
        flow lies on the line the camera's motion allows it (``fastev.priors.epipolar``): a rotation's
        displacement plus a free multiple of the translation's direction.
    epipolar_smooth, epipolar_events_per_node: grid_smooth and grid_events_per_node for a fit on lines
        (the penalty then acts on the displacements along the lines).
    iterations: Adam steps per pyramid level and stage.
    lr: Adam step in pixels of the current pyramid level (homography: the same displacement in
        normalised units, lr / level size).
    sigma: Gaussian smoothing of the IWE in pixels of the current level.
    min_events: fewer events in a window -> no prior (valid False); fewer in a patch -> the patch
        keeps the window's translation.
    multi_start: translation candidates per axis at the coarsest level (1: start at rest).
    search_radius: the candidates span +- this fraction of max(width, height) pixels per window.
    levels: at most this many pyramid levels (3: 1/4, 1/2, 1 resolution).
    max_events: events per window the optimiser uses (a fixed-stride subsample above that); the
        density and the final IWE always use every event.
    batch_windows: windows whose ascent stages end early together (``stop_tol``); many such groups share
        each launch (the result changes only within the stop's tolerance).
    coarse_thinning: the window's translation and homography fit a pyramid level at scale s < 1 on
        every round(s**-p)-th event of a window (p = coarse_thinning; 0: all events), never fewer
        than 2000 per window (patches and grid nodes always use all).
    stop_tol: an ascent stage of a batch ends before ``iterations`` once no window's best contrast
        rose by more than this fraction over the last 10 steps (0: always every iteration).
    polarity: "together" (one image of warped events per window, every event a vote of 1) or "split"
        (one image per polarity, the objective the sum of their contrasts: a positive and a negative
        edge passing one pixel no longer fill each other in).
    anchor_frames: 0 fits every window itself; A > 0 fits anchor windows of A frames instead, their
        centres ``anchor_stride`` frames apart, and gives each window the integral of their
        velocities over its span (``fastev.priors.anchors``).
    anchor_stride: frames between the centres of neighbouring anchors (anchor_frames > 0).
    refit_below: with anchors, a window whose contrast gain under the anchors' motion is below this
        (the anchors left it blurrier than at rest, by more than noise) is also fitted on its own
        events, and keeps whichever fit scores higher; in (0, 1].
    """

    model: Literal["grid_flow", "homography", "patch_flow", "translation"] = setting()
    patch_grid: tuple[int, int] = setting(ge=1, what="two integers >= 1 (rows, cols)")
    grid_nodes: tuple[int, int] = setting(ge=2, what="two integers >= 2 (rows, cols)")
    grid_smooth: float = setting(ge=0)
    grid_events_per_node: int = setting(ge=1)
    epipolar: Literal["auto", "poses", "none"] = setting()
    epipolar_smooth: float = setting(ge=0)
    epipolar_events_per_node: int = setting(ge=1)
    iterations: int = setting(ge=1)
    lr: float = setting(gt=0)
    sigma: float = setting(ge=0)
    min_events: int = setting(ge=1)
    multi_start: int = setting(ge=1)
    search_radius: float = setting(gt=0)
    levels: int = setting(ge=1)
    max_events: int = setting(ge=1)
    batch_windows: int = setting(ge=1)
    coarse_thinning: float = setting(ge=0)
    stop_tol: float = setting(ge=0)
    polarity: Literal["together", "split"] = setting()
    anchor_frames: int = setting(ge=0)
    anchor_stride: int = setting(ge=1)
    refit_below: float = setting(gt=0, le=1, what="a number in (0, 1] (a contrast gain)")

    @property
    def grid(self) -> tuple[int, int]:
        """The model's grid: patches (patch_flow), nodes (grid_flow), (1, 1) otherwise."""
        return {"patch_flow": self.patch_grid, "grid_flow": self.grid_nodes}.get(self.model, (1, 1))

    @classmethod
    def defaults(cls) -> "CMaxSettings":
        """The defaults of ``configs/priors.yaml``."""
        from ..config import load_defaults

        return build(cls, load_defaults()["priors"], "priors")

    def result_settings(self) -> dict:
        """The settings that change the result (for cache keys): all but batch_windows."""
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "batch_windows"}
        d["patch_grid"] = [int(v) for v in self.patch_grid]
        d["grid_nodes"] = [int(v) for v in self.grid_nodes]
        return d
