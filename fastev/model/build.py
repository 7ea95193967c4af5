"""The model a configuration describes, for a scene: ``build_model(scene, settings, device)``."""

from __future__ import annotations

import torch

from ..errors import InputError
from ..field import make_field
from ..rendering import Renderer, scene_near_far
from ..scene import Scene
from ..scene.bayer import layout_channels
from ..settings.train import TrainSettings
from ..sphere import scene_sphere
from .base import Model
from .hashgrid import HashGridModel
from .mlp import MLPModel

__all__ = ["build_model", "event_settings", "resolve_device", "MODELS"]

MODELS: dict[str, type[Model]] = {"hashgrid": HashGridModel, "mlp": MLPModel}  # train.arch -> model class


def resolve_device(name: str) -> torch.device:
    """The torch device of ``train.device`` (auto: CUDA where a device is visible, else the CPU)."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("config", "train.device", "a device that exists (no CUDA device is visible)", "cuda")
    if name not in ("cpu", "cuda"):
        raise InputError("config", "train.device", "auto, cpu or cuda", repr(name))
    return torch.device(name)


def event_settings(scene: Scene, train: TrainSettings) -> tuple[float, float, float]:
    """(contrast threshold C, log eps, gamma): the config's, else the scene's, else ``train.event.default_*``."""
    e = train.event
    C = e.contrast_threshold if e.contrast_threshold is not None else scene.meta.contrast_threshold
    eps = e.log_eps if e.log_eps is not None else scene.meta.extra.get("log_eps")
    gamma = e.gamma if e.gamma is not None else scene.meta.extra.get("gamma")
    return (
        float(e.default_contrast_threshold if C is None else C),
        float(e.default_log_eps if eps is None else eps),
        float(e.default_gamma if gamma is None else gamma),
    )


def build_model(scene: Scene, settings, device: torch.device) -> Model:
    """The field, renderer and thresholds that the ``train`` settings describe, for a scene (its bounds,
    colour, camera path).

    Args:
        scene: the scene (its poses place the near and far bounds and the MLP's sphere).
        settings: the ``train`` settings (a ``TrainSettings``, a ``Config``, or a configuration mapping).
        device: where the model lives.
    Returns:
        the model of ``train.arch`` (``MODELS``), on ``device``.
    """
    train = _train_settings(settings)
    channels = layout_channels(scene.meta.color)
    field = make_field(train.arch, scene.meta.aabb, channels, train)
    centres = torch.from_numpy(scene.require_poses().centres)
    near, far = scene_near_far(scene.meta.aabb, centres)
    near = train.near if train.near is not None else near
    far = train.far if train.far is not None else far
    C, _, _ = event_settings(scene, train)
    sphere = scene_sphere(scene.meta.aabb, centres.numpy(), train.mlp.sphere) if train.arch == "mlp" else None
    renderer = Renderer(field, train, near, far, train.event.background, sphere)
    e = train.event
    pixel_shape = (scene.camera.height, scene.camera.width) if e.pixel_thresholds else None
    return MODELS[train.arch](renderer, C, e.learn_threshold, pixel_shape, e.pixel_threshold_local_px).to(device)


def _train_settings(settings) -> TrainSettings:
    if isinstance(settings, TrainSettings):
        return settings
    from ..config import Config  # a Config or a configuration mapping

    return Config.from_dict(settings).train
