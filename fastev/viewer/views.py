"""What the viewer shows, without the web server: a run's field rendered at any camera, as intensity
(mapped by EventNeRF's protocol, so it looks like the ground truth), depth or opacity.

Everything here is plain numpy / torch, so it is tested without a browser; ``fastev.viewer.server``
puts it on a web page.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from ..evaluation.protocol import AffineFit, apply_affine, fit_affine
from ..plots import depth_to_color
from ..priors.images import events_to_image
from ..rendering import render_image
from ..scene.camera import PinholeCamera

__all__ = ["MODES", "view_camera", "render_mode", "display_fit", "events_image", "fit_from_metrics", "ViewResult"]

MODES = ("intensity", "depth", "opacity")


def view_camera(fov_y: float, aspect: float, max_side: int) -> PinholeCamera:
    """A distortion-free camera with vertical field of view ``fov_y`` (radians), ``aspect`` = width /
    height, and its longer side ``max_side`` pixels.

    Args:
        fov_y: vertical field of view, radians.
        aspect: width / height of the image.
        max_side: pixels along the longer side.

    Returns:
        The :class:`fastev.scene.camera.PinholeCamera`, principal point at the image centre.
    """
    if aspect >= 1:
        width, height = max_side, max(1, round(max_side / aspect))
    else:
        width, height = max(1, round(max_side * aspect)), max_side
    f = 0.5 * height / math.tan(0.5 * fov_y)
    return PinholeCamera(f, f, (width - 1) / 2, (height - 1) / 2, width, height)


@dataclass
class ViewResult:
    """One rendered view.

    Attributes:
        image: [H, W, 3] uint8 RGB.
        seconds: the seconds it took to render.
    """

    image: np.ndarray
    seconds: float


def _rgb(color: np.ndarray) -> np.ndarray:  # [H, W, C] floats in [0, 1] -> [H, W, 3] uint8 RGB
    c = np.clip(np.nan_to_num(color), 0, 1)
    if c.shape[-1] == 1:
        c = np.repeat(c, 3, -1)
    return (c * 255 + 0.5).astype(np.uint8)


@torch.no_grad()
def render_mode(
    model,
    camera: PinholeCamera,
    c2w: np.ndarray,  # [4, 4] camera-to-world, OpenCV axes
    mode: str,
    fit: AffineFit | None = None,
    chunk: int = 65536,
) -> ViewResult:
    """Render ``model`` (a fastev Model) through ``camera`` at pose ``c2w`` as ``mode`` (one of MODES):
    intensity through ``fit`` (None: the raw render), depth as a colour map, opacity as grey.

    Args:
        model: the fastev Model (a trained field with its renderer); left in the train/eval mode it had.
        camera: the camera to render through.
        c2w: [4, 4] camera-to-world, OpenCV axes (metres).
        mode: "intensity", "depth" or "opacity".
        fit: the affine fit for intensity (:func:`display_fit`, :func:`fit_from_metrics`); None: raw.
        chunk: rays rendered at once (memory, not the result).

    Returns:
        The :class:`ViewResult`: the image and the seconds it took.

    Raises:
        ValueError: for an unknown ``mode``.
    """
    import time

    if mode not in MODES:
        raise ValueError(f"mode {mode!r}: expected one of {MODES}")
    t0 = time.perf_counter()
    dev = next(model.parameters()).device
    dirs = torch.from_numpy(camera.pixel_directions()).to(dev)
    was_training = model.training
    model.eval()
    try:
        r = render_image(model.renderer, dirs, torch.from_numpy(np.asarray(c2w, np.float32)).to(dev), chunk)
    finally:
        model.train(was_training)
    if mode == "intensity":
        color = r["color"].cpu().numpy()
        if fit is not None:
            mapped = apply_affine(color[None, ..., 0] if color.shape[-1] == 1 else color[None], fit)[0]
            color = mapped[..., None] if mapped.ndim == 2 else mapped
        image = _rgb(color)
    elif mode == "depth":
        opacity = r["opacity"].cpu().numpy()
        image = depth_to_color(r["depth"].cpu().numpy(), opacity > 0.5)[..., ::-1]
    else:
        image = _rgb(r["opacity"].cpu().numpy()[..., None])
    return ViewResult(np.ascontiguousarray(image), time.perf_counter() - t0)


def fit_from_metrics(metrics: dict) -> AffineFit | None:
    """The EventNeRF-protocol fit an evaluation stored (``RUN/eval/metrics.json``).

    Args:
        metrics: the parsed metrics.json (its ``"eventnerf"`` entry holds the fit).

    Returns:
        The :class:`fastev.evaluation.protocol.AffineFit`, else None (no such entry, or an incomplete one).
    """
    entry = metrics.get("eventnerf") if isinstance(metrics, dict) else None
    fit = entry.get("fit") if isinstance(entry, dict) else None
    if not isinstance(fit, dict) or not {"A", "B", "gamma", "eps"} <= set(fit):
        return None
    return AffineFit(
        "eventnerf", np.asarray(fit["A"], float), np.asarray(fit["B"], float), float(fit["gamma"]), float(fit["eps"])
    )


def display_fit(
    model, scene, max_side: int = 96, views: int = 2, gamma: float = 2.2, eps: float = 0.1
) -> AffineFit | None:
    """EventNeRF's affine fit of the current field against up to ``views`` ground-truth views at
    ``max_side`` pixels.

    Args:
        model: the fastev Model.
        scene: its Scene (ground-truth intensity and poses).
        max_side: the longer side of the renders, pixels (the ground truth is resized to it).
        views: ground-truth views used at most, spread over the scene's.
        gamma: the exponent of the fit's space, log(v^gamma + eps).
        eps: the offset inside the log.

    Returns:
        The :class:`fastev.evaluation.protocol.AffineFit` (None for a scene without ground-truth
        intensity).
    """
    gt = scene.gt
    if gt is None or gt.intensity is None or len(gt) == 0:
        return None
    cam = scene.camera
    scale = min(1.0, max_side / max(cam.width, cam.height))
    small = PinholeCamera(
        cam.fx * scale,
        cam.fy * scale,
        (cam.cx + 0.5) * scale - 0.5,
        (cam.cy + 0.5) * scale - 0.5,
        max(1, round(cam.width * scale)),
        max(1, round(cam.height * scale)),
    )
    pick = np.unique(np.linspace(0, len(gt) - 1, min(views, len(gt))).round().astype(int))
    preds, refs = [], []
    dev = next(model.parameters()).device
    dirs = torch.from_numpy(small.pixel_directions()).to(dev)
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            for i in pick:
                r = render_image(model.renderer, dirs, torch.from_numpy(gt.poses[i].astype(np.float32)).to(dev))
                c = r["color"].cpu().numpy()
                preds.append(c[..., 0] if c.shape[-1] == 1 else c)
                refs.append(cv2.resize(gt.intensity[i], (small.width, small.height), interpolation=cv2.INTER_AREA))
    finally:
        model.train(was_training)
    pred, ref = np.stack(preds), np.stack(refs)
    if pred.ndim != ref.ndim:  # a colour field on a grey ground truth (or the reverse): fit on the mean
        pred = pred.mean(-1) if pred.ndim == 4 else pred
        ref = ref.mean(-1) if ref.ndim == 4 else ref
    return fit_affine(pred, ref, "eventnerf", gamma, eps)


def events_image(scene, t0: float, t1: float) -> np.ndarray:
    """The events of a time window as an image.

    Args:
        scene: the Scene whose events to show.
        t0: start of the window, seconds (inclusive).
        t1: end of the window, seconds (exclusive).

    Returns:
        [H, W, 3] uint8 RGB: the events of [t0, t1) accumulated (positive blue, negative red).
    """
    return np.ascontiguousarray(events_to_image(scene.events.accumulate(t0, t1))[..., ::-1])
