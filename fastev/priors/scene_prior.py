"""The motion prior of a scene folder for the trainer's windows (``fastev priors SCENE``)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from ..config import Config
from ..scene import Scene
from ..scene.hot_pixels import hot_pixel_warning
from ..scene.trajectory import time_tolerance
from ..settings.train import WindowSettings
from .epipolar import scene_motion
from .prior import MotionPrior, load_or_compute_prior
from .windows import Windows, make_windows

__all__ = ["scene_windows", "compute_scene_prior"]


def scene_windows(scene: Scene, wc: WindowSettings) -> Windows:
    """The training windows of a scene (``train.window``). An events-only scene has no frames:
    its windows are cut at ``train.window.events_only_fps`` frames per second over the events."""
    if scene.trajectory is not None:
        times = scene.trajectory.timestamps
    else:
        ev = scene.events
        n = max(2, int(round(ev.duration * wc.events_only_fps)) + 1)
        # the last window ends just after the last event, so that it holds it (windows are [t0, t1))
        times = np.linspace(ev.t_start, ev.t_end + time_tolerance(ev.t_end), n)
    return make_windows(times, wc.max_frames, wc.seed, wc.min_frames, wc.end_frames)


def compute_scene_prior(
    scene_dir: Path, cfg: Config | dict, device: str = "auto", progress: bool = True, n_images: int = 4
) -> tuple[MotionPrior, list[Path]]:
    """Compute (or reload from the scene's cache) the prior and write images of ``n_images`` windows
    into ``scene_dir/priors/images``. ``cfg`` is the full config (``priors`` and ``train.window``)."""
    settings = Config.from_dict(cfg)
    import torch

    from .images import write_prior_images

    scene = Scene.load(scene_dir, load_gt=False)
    warning = hot_pixel_warning(scene.events, str(scene_dir)) if progress else None
    if warning:
        print(f"fastev priors: {warning}", file=sys.stderr)
    windows = scene_windows(scene, settings.train.window)
    dev = ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device
    prior = load_or_compute_prior(
        Path(scene_dir),
        scene.events,
        windows,
        settings.priors,
        device=dev,
        progress=progress,
        motion=scene_motion(scene),
    )
    images = (
        write_prior_images(prior, scene.events, windows, Path(scene_dir) / "priors" / "images", n_images)
        if n_images
        else []
    )
    return prior, images
