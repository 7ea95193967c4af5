"""Scoring a motion prior against known motion: the true displacement of a window, and its error.

The true displacement follows the prior's flow convention (``fastev.priors.prior``): for each pixel
(x, y) of the view at the window's start, where the static point seen there moves over the window,
in pixels. ``window_displacement`` gives it from a depth map and the window's poses;
``rotation_displacement`` for a camera that only rotates (or points at infinity), from the poses'
rotations and the intrinsics alone. ``window_errors`` scores each window of a prior on its event
pixels (``scored_pixels``) and ``error_summary`` reduces the windows to the figures of the
benchmark tables. Units: pixels (OpenCV axes, pixel centres at integers), poses camera-to-world.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..scene.camera import PinholeCamera

__all__ = [
    "MIN_SCORED_PIXELS",
    "view_pixels_at",
    "window_displacement",
    "rotation_displacement",
    "scored_pixels",
    "window_errors",
    "error_summary",
]

MIN_SCORED_PIXELS = 20  # a window with fewer scored pixels gives no EPE (one edge's few pixels say little)


def view_pixels_at(
    camera: PinholeCamera,
    depth: np.ndarray,  # [H, W] depth along the optical axis at the view, metres (0: none)
    c2w_view: np.ndarray,  # [4, 4] camera-to-world pose of the view
    poses: np.ndarray,  # [P, 4, 4] camera-to-world poses to project into
) -> np.ndarray:
    """[P, H, W, 2] px: where the static point each pixel of the view sees (unprojected with its depth)
    appears in each of ``poses``; NaN where no depth or behind the camera."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    x, y = camera.undistort_points(u.ravel(), v.ravel())
    z = np.where(depth.ravel() > 0, depth.ravel().astype(np.float64), np.nan)
    world = np.stack([x * z, y * z, z], axis=-1) @ c2w_view[:3, :3].T + c2w_view[:3, 3]
    return np.stack([np.stack(camera.project((world - P[:3, 3]) @ P[:3, :3]), axis=-1).reshape(h, w, 2) for P in poses])


def window_displacement(
    camera: PinholeCamera,
    depth: np.ndarray,  # [H, W] depth along the optical axis at the view, metres (0: none)
    c2w_view: np.ndarray,  # [4, 4] camera-to-world pose of the view
    c2w_0: np.ndarray,  # [4, 4] pose at the window's start
    c2w_1: np.ndarray,  # [4, 4] pose at its end
) -> np.ndarray:
    """[H, W, 2] px: the exact displacement over a window of the static point each pixel of the view sees
    (``view_pixels_at`` the window's two poses); NaN where no depth."""
    start, end = view_pixels_at(camera, depth, c2w_view, np.stack([c2w_0, c2w_1]))
    return end - start


def rotation_displacement(
    camera: PinholeCamera,
    c2w_0: np.ndarray,  # [4, 4] camera-to-world pose at the window's start
    c2w_1: np.ndarray,  # [4, 4] pose at its end
) -> np.ndarray:
    """[H, W, 2] px: the displacement over a window of each pixel's content at the start when the camera
    only rotates (the poses' translations are ignored; exact for points at infinity): the pixel is
    undistorted, its ray turned by R1^T R0 (the homography K R1^T R0 K^-1 on ideal pixels), projected
    and distorted again. NaN where the ray turns behind the camera.

    Args:
        camera: the intrinsics and distortion of the sensor (its width x height sets the output).
        c2w_0, c2w_1: only their rotations are used.
    """
    turn_0, turn_1 = np.eye(4), np.eye(4)
    turn_0[:3, :3], turn_1[:3, :3] = c2w_0[:3, :3], c2w_1[:3, :3]
    unit = np.ones((camera.height, camera.width))
    return window_displacement(camera, unit, turn_0, turn_0, turn_1)


def scored_pixels(
    density: np.ndarray,  # [H, W] events per pixel in the window
    mask: np.ndarray | None = None,  # [H, W] bool pixels that may be scored (None: all)
) -> np.ndarray | None:
    """[H, W] bool: the window's event pixels (inside ``mask``), or None with fewer than MIN_SCORED_PIXELS."""
    m = np.asarray(density) > 0
    if mask is not None:
        m &= mask
    return m if m.sum() >= MIN_SCORED_PIXELS else None


def window_errors(
    prior,
    truth: Callable[[int], tuple[np.ndarray, np.ndarray] | None],
) -> tuple[np.ndarray, np.ndarray, dict[int, np.ndarray]]:
    """(EPE [W], true displacement [W], scored pixels {window: [H, W] bool}) of a ``MotionPrior``:
    px means over each window's scored pixels, against ``truth(i)`` = (displacement [H, W, 2] px over
    window i, scored pixels [H, W] bool), or None for a window not to score. NaN (and no mask) where
    the window has no prior or no truth."""
    epe, mag, masks = np.full(len(prior), np.nan), np.full(len(prior), np.nan), {}
    for i in np.flatnonzero(prior.valid):
        t = truth(int(i))
        if t is None:
            continue
        ref, m = t
        masks[int(i)] = m
        epe[i] = float(np.mean(np.linalg.norm(prior.flow[i].astype(np.float32) - ref, axis=-1)[m]))
        mag[i] = float(np.mean(np.linalg.norm(ref, axis=-1)[m]))
    return epe, mag, masks


def error_summary(
    epe: np.ndarray,  # [W] px mean EPE per window (NaN: not scored)
    mag: np.ndarray,  # [W] px mean true displacement per window
) -> dict:
    """The tables' figures over the scored windows: their count, the median and mean EPE (px), the
    median relative EPE (EPE / true displacement, per window) and the median true displacement (px);
    NaN figures when no window was scored."""
    scored = np.isfinite(epe)
    e, m = np.asarray(epe)[scored], np.asarray(mag)[scored]
    if not e.size:
        nan = float("nan")
        return {
            "windows": 0,
            "median_epe_px": nan,
            "mean_epe_px": nan,
            "median_relative_epe": nan,
            "median_flow_px": nan,
        }
    return {
        "windows": int(e.size),
        "median_epe_px": float(np.median(e)),
        "mean_epe_px": float(np.mean(e)),
        "median_relative_epe": float(np.median(e / np.maximum(m, 1e-6))),
        "median_flow_px": float(np.median(m)),
    }
