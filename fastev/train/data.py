"""The training data of a scene, built once before the loop: windows, pixel sampler, camera directions,
poses, the motion prior (and the geometry loss's table of it), the refractory bound."""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..config import Config
from ..losses import inverse_distance_table
from ..priors.scene_prior import scene_windows
from ..priors.windows import Windows
from ..sampling import PixelSampler
from ..scene import Scene
from ..scene.hot_pixels import hot_pixel_warning
from ..scene.refractory import rate_limited_events, scene_refractory_s
from ..scene.travel import require_camera_travel
from ..settings.train import TrainSettings

__all__ = ["TrainingData", "build_training_data", "open_training_scene", "warn"]


def warn(message: str | None) -> None:
    """A line of the train command on stderr (nothing for None)."""
    if message:
        print(f"fastev train: {message}", file=sys.stderr)


def open_training_scene(scene_path: Path, train: TrainSettings) -> Scene:
    """The scene at ``scene_path``, checked for training: it has poses and its camera travels at least
    ``train.min_camera_travel`` (an InputError otherwise); a warning on stderr when it has hot pixels."""
    scene = Scene.load(scene_path)
    scene.require_poses("training")
    warn(hot_pixel_warning(scene.events, str(scene_path)))
    require_camera_travel(scene.trajectory, scene.meta.aabb, train.min_camera_travel)
    return scene


@dataclass
class TrainingData:
    """What every step draws from (on the training device unless said)."""

    windows: Windows
    start_frames: torch.Tensor  # [W] int64 (the windows' start frames)
    end_frames: torch.Tensor  # [W] int64
    sampler: PixelSampler  # draws on the CPU
    dirs_cam: torch.Tensor  # [H, W, 3] unit camera-frame directions
    poses: torch.Tensor  # [F, 4, 4] float32 c2w of the frames
    flow: torch.Tensor | None  # [W, H, Wd, 2] float16 prior displacement (pixels) per window
    prior_valid: torch.Tensor | None  # [W] bool
    # [W, H, Wd] float16 the geometry loss's de-rotated inverse distance per window (inverse_distance_table),
    # None unless that loss is on with train.losses.geo.flow: derotated
    geo_table: torch.Tensor | None = None
    refractory: dict | None = None  # the refractory bound's figures (train.event.refractory_s), for the summary
    setup_s: dict[str, float] = field(default_factory=dict)  # seconds of set-up by part


def build_training_data(
    scene: Scene, scene_path: Path, settings: Config, device: torch.device, progress: bool = True
) -> TrainingData:
    """The data a run on ``scene`` trains on, the motion prior loaded from the scene's cache or computed
    (only when a loss reads it).

    Args:
        scene: the loaded scene (with poses).
        scene_path: its folder (the prior's cache lives there).
        settings: every stage's settings (``train`` and ``priors``).
        device: the training device.
        progress: a progress bar while the prior is computed.
    """
    train = settings.train
    tr = scene.trajectory
    windows = scene_windows(scene, train.window)
    refractory, setup_s = None, {}
    limited = None
    tau = scene_refractory_s(train.event.refractory_s, scene.meta.extra, str(scene_path / "scene.yaml"))
    if tau is not None:
        t0 = time.perf_counter()
        limited, refractory = _limited_cumulative(scene, tr.timestamps, tau, train.event.refractory_slack)
        setup_s["rate-limited events"] = time.perf_counter() - t0
    # the sampler draws on the CPU (its draw, on a GPU too, runs beside the step: fastev.train.prefetch)
    cum = torch.from_numpy(scene.events.cumulative_at(tr.timestamps))
    sampler = PixelSampler(
        cum,
        torch.from_numpy(windows.start_frames),
        torch.from_numpy(windows.end_frames),
        train.sampling,
        torch.Generator(),
        limited,
    )
    dirs = torch.from_numpy(scene.camera.pixel_directions()).to(device)
    poses = torch.from_numpy(tr.poses).float().to(device)
    flow = valid = geo_table = None
    if train.losses.uses_prior:
        from ..priors.epipolar import scene_motion
        from ..priors.prior import load_or_compute_prior

        t0 = time.perf_counter()
        prior = load_or_compute_prior(
            scene_path,
            scene.events,
            windows,
            settings.priors,
            device=str(device),
            progress=progress,
            motion=scene_motion(scene),
        )
        flow = prior.device_flow.to(device)  # already there: the prior was computed or loaded on it
        valid = torch.from_numpy(prior.valid).to(device)
        setup_s["prior (load or compute)"] = time.perf_counter() - t0
    start = torch.from_numpy(windows.start_frames).to(device)
    end = torch.from_numpy(windows.end_frames).to(device)
    if flow is not None and train.losses.geo.weight > 0 and train.losses.geo.flow == "derotated":
        t0 = time.perf_counter()
        geo_table = inverse_distance_table(flow, dirs, poses[start], poses[end], scene.camera.fx, scene.camera.fy)
        if geo_table.is_cuda:  # its time, not its launches' (once, before the loop)
            torch.cuda.synchronize(geo_table.device)
        setup_s["geometry prior table"] = time.perf_counter() - t0
    return TrainingData(windows, start, end, sampler, dirs, poses, flow, valid, geo_table, refractory, setup_s)


def _limited_cumulative(
    scene: Scene,
    times: np.ndarray,  # [F] frame times, s
    tau: float,
    slack: float,
) -> tuple[torch.Tensor, dict]:
    """([F, H, W] cumulative count of the rate-limited events, the bound's figures for the summary)."""
    flags = rate_limited_events(scene.events, tau, slack)
    figures = {
        "refractory_s": tau,
        "slack": slack,
        "rate_limited_event_share": round(float(flags.mean()) if len(flags) else 0.0, 4),
    }
    return torch.from_numpy(scene.events.cumulative_at(times, weights=flags)), figures
