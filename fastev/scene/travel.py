"""Whether a camera trajectory can give a radiance field its depth: a camera that only rotates cannot.

Depth comes from parallax: the same point seen from camera centres some distance apart. A camera
that turns about its centre (a tripod pan, the Event Camera Dataset's ``*_rotation`` recordings)
moves every point by a displacement that does not depend on its depth, so the events fit any depth
equally well. ``camera_travel`` measures how far the centre moves against how far the scene is;
``require_camera_travel`` refuses a trajectory that moves less than a given share of that distance
(``train.min_camera_travel``). Units: metres (world), radians.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .trajectory import Trajectory

__all__ = ["CameraTravel", "camera_travel", "require_camera_travel"]


@dataclass(frozen=True)
class CameraTravel:
    """span_m: the diagonal of the box the camera centres fill (at least the largest distance between two
    of them); distance_m: from the camera centres to the scene (the median distance to the bounds'
    centre, at least the bounds' half-diagonal: a camera inside its box sees points that far); turn_rad:
    the largest rotation of the camera away from its first pose."""

    span_m: float
    distance_m: float
    turn_rad: float

    @property
    def share(self) -> float:
        """span / distance: the parallax angle (radians) between the farthest camera centres."""
        return self.span_m / self.distance_m


def camera_travel(trajectory: Trajectory, aabb: tuple[float, ...]) -> CameraTravel:
    """How far the camera centre of ``trajectory`` moves against its distance to the box ``aabb``
    (xmin ymin zmin xmax ymax zmax, metres) the scene lies in."""
    c = trajectory.centres  # [F, 3]
    lo, hi = np.asarray(aabb[:3], np.float64), np.asarray(aabb[3:], np.float64)
    span = float(np.linalg.norm(c.max(axis=0) - c.min(axis=0)))
    distance = max(float(np.median(np.linalg.norm(c - 0.5 * (lo + hi), axis=1))), 0.5 * float(np.linalg.norm(hi - lo)))
    R = trajectory.poses[:, :3, :3]
    cos = (np.einsum("ji,nji->n", R[0], R) - 1.0) / 2.0  # trace(R0^T Rn) = 1 + 2 cos(angle)
    return CameraTravel(span, distance, float(np.arccos(np.clip(cos, -1.0, 1.0)).max()))


def require_camera_travel(trajectory: Trajectory, aabb: tuple[float, ...], min_share: float) -> CameraTravel:
    """The trajectory's ``camera_travel``, or an InputError naming its file when the camera centre moves
    less than ``min_share`` x its distance to the scene (``train.min_camera_travel``; 0: never refused).

    Args:
        trajectory: the scene's camera trajectory (its ``source`` names the file in the error).
        aabb: the scene's bounds, metres.
        min_share: the smallest span / distance that can train (a number >= 0).
    """
    travel = camera_travel(trajectory, aabb)
    if travel.share < min_share:
        motion = "only rotates" if travel.turn_rad > 1e-3 else "stands still"
        raise InputError(
            trajectory.source,
            "poses",
            f"camera translation of at least {min_share:g} x the camera's distance to the scene's box "
            f"({travel.distance_m:.3g} m) over the recording: without it a radiance field's depth is "
            "not observable (train.min_camera_travel=0 trains anyway)",
            f"the camera centre moves {travel.span_m:.3g} m over the recording "
            f"({travel.share:.2g} x the distance), {motion}"
            + (f" ({np.degrees(travel.turn_rad):.3g} degrees)" if motion == "only rotates" else ""),
        )
    return travel
