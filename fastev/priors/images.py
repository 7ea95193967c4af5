"""Pictures of the motion prior: accumulated events, image of warped events, flow colour wheel.

All functions return 8-bit BGR images (OpenCV order) and never modify their inputs.
Flow colours: hue = direction (right = red, down = yellow-green, left = cyan, up = violet, with
image rows pointing down), saturation = magnitude relative to ``max_magnitude``; white = no motion.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..io_utils import write_image
from ..scene.events import EventStream
from .prior import MotionPrior
from .windows import Windows

__all__ = ["flow_to_color", "flow_wheel", "events_to_image", "iwe_to_image", "write_prior_images"]


def flow_to_color(
    flow: np.ndarray,  # [H, W, 2] (dx, dy) pixels
    max_magnitude: float | None = None,
) -> np.ndarray:  # [H, W, 3] uint8 BGR
    """Colour-wheel image of a flow field (see the module docstring for the colours).

    ``max_magnitude`` (pixels) maps to full saturation; default: the largest magnitude present.

    >>> flow_to_color(np.zeros((2, 3, 2))).tolist()[0][0]
    [255, 255, 255]
    """
    flow = np.nan_to_num(np.asarray(flow, dtype=np.float32))
    dx, dy = flow[..., 0], flow[..., 1]
    mag = np.hypot(dx, dy)
    top = float(mag.max()) if max_magnitude is None else float(max_magnitude)
    sat = np.clip(mag / top, 0.0, 1.0) if top > 0 else np.zeros_like(mag)
    hue = (np.degrees(np.arctan2(dy, dx)) % 360.0) / 2.0  # OpenCV hue in [0, 180)
    hsv = np.stack([hue, sat * 255.0, np.full_like(mag, 255.0)], axis=-1).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)


def flow_wheel(size: int = 129) -> np.ndarray:
    """[size, size, 3] uint8 BGR legend: the colour of each flow vector, radius = max magnitude."""
    r = (size - 1) / 2.0
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float32)
    flow = np.stack([xs - r, ys - r], axis=-1)
    img = flow_to_color(flow, max_magnitude=r)
    img[np.hypot(xs - r, ys - r) > r] = 0
    return img


def events_to_image(accumulated: np.ndarray) -> np.ndarray:  # [H, W] signed polarity sums -> [H, W, 3]
    """Accumulated polarity as colour: positive blue, negative red, zero white (saturating at the
    99th percentile of |sum|)."""
    a = np.asarray(accumulated, dtype=np.float32)
    nz = np.abs(a[a != 0])
    top = float(np.percentile(nz, 99)) if nz.size else 1.0
    v = np.clip(a / max(top, 1e-6), -1.0, 1.0)
    img = np.full(a.shape + (3,), 255.0, dtype=np.float32)
    pos, neg = np.clip(v, 0, 1), np.clip(-v, 0, 1)
    img[..., 1] -= 255.0 * (pos + neg)  # green fades for both signs
    img[..., 2] -= 255.0 * pos  # positive: keep blue
    img[..., 0] -= 255.0 * neg  # negative: keep red
    return np.clip(img, 0, 255).astype(np.uint8)


def iwe_to_image(iwe: np.ndarray) -> np.ndarray:  # [H, W] warped-event counts -> [H, W, 3] uint8
    """Image of warped events as dark edges on white (saturating at the 99th percentile)."""
    a = np.asarray(iwe, dtype=np.float32)
    nz = a[a > 0]
    top = float(np.percentile(nz, 99)) if nz.size else 1.0
    grey = 255.0 * (1.0 - np.clip(a / max(top, 1e-6), 0.0, 1.0))
    return cv2.cvtColor(grey.astype(np.uint8), cv2.COLOR_GRAY2BGR)


def write_prior_images(
    prior: MotionPrior, events: EventStream, windows: Windows, out_dir: Path, n: int = 4
) -> list[Path]:
    """PNG pictures of ``n`` valid windows, evenly spread: ``window_<w>_{events,iwe,flow}.png``,
    plus the colour legend ``flow_wheel.png``. Returns the paths written (atomically)."""
    out_dir = Path(out_dir)
    valid = np.flatnonzero(prior.valid)
    picks = (
        valid[np.unique(np.linspace(0, len(valid) - 1, min(n, len(valid))).round().astype(int))]
        if len(valid)
        else valid
    )
    paths: list[Path] = []
    for w in picks:
        flow = prior.flow[w].astype(np.float32)
        images = {
            "events": events_to_image(events.accumulate(windows.t0[w], windows.t1[w])),
            "iwe": iwe_to_image(prior.iwe[w]),
            "flow": flow_to_color(flow),
        }
        for name, img in images.items():
            path = out_dir / f"window_{int(w):05d}_{name}.png"
            write_image(path, img)
            paths.append(path)
    legend = out_dir / "flow_wheel.png"
    write_image(legend, flow_wheel())
    paths.append(legend)
    return paths
