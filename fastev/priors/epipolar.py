"""The known camera motion of a window, as the line each point's flow must lie on (epipolar lines).

A static point seen from a moving camera moves, over a window, along a line fixed by the camera's
motion alone: the rotation moves it by a displacement that does not depend on its depth, and the
translation adds a multiple of a direction (towards or away from the epipole) whose size is its
inverse depth. With the scene's poses, the motion prior's grid_flow therefore needs one unknown per
node (the displacement along its line) instead of two: the component across the line, which the
contrast of a window constrains poorly (an edge slides along itself), is given by the poses.

``CameraMotion.node_lines`` gives, for the nodes of a grid and a batch of windows, the rotation's
displacement ``a`` and the unit direction ``e`` of the translation's, so a node's flow over its
window is ``a + d e`` with d in pixels. Both are first order in the inverse depth: the displacement
over the window is x(t1) - x(t0) of the point seen at the node at the window's reference time
t_ref = t0 + T_REF (t1 - t0) (``fastev.priors.cmax``), and ``e`` is its derivative with respect to
the point's inverse depth at infinite depth.

Units: pixels (OpenCV axes, pixel centres at integers; grid nodes span the sensor border to border,
as ``fastev_kernels.event_warp``'s grid_flow), poses camera-to-world (OpenCV axes), seconds.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import InputError
from ..scene.camera import PinholeCamera
from ..scene.trajectory import Trajectory
from .cmax import T_REF, node_positions

__all__ = ["CameraMotion", "MAX_LINE_ERROR_PX", "scene_motion"]

_INV_DEPTH_STEP = 1e-4  # finite-difference step of the inverse depth, as a fraction of 1 / |camera travel|
_MIN_TRAVEL = 1e-12  # a window whose camera centre moves less (world units) only rotates
MAX_LINE_ERROR_PX = 0.25  # a window has lines only where they are this close to the exact flow of a point at
# the depth its camera would orbit: they are first order, and a camera that turns far
# within a window bends them (`python tools/prior_error_parts.py --orbit` prints how far)


@dataclass(frozen=True)
class CameraMotion:
    """The scene's camera: its intrinsics and trajectory (camera-to-world, OpenCV axes)."""

    camera: PinholeCamera
    trajectory: Trajectory
    t_ref: float = T_REF  # reference time as a fraction of the window

    def check_covers(self, t0: np.ndarray, t1: np.ndarray) -> None:
        """An InputError naming the trajectory unless its poses span every window [t0, t1) (seconds, [B] each)."""
        if len(t0) and not self.trajectory.covers(float(np.min(t0)), float(np.max(t1))):
            raise InputError(
                self.trajectory.source,
                "timestamps",
                "poses over every window of the prior",
                f"windows from {float(np.min(t0))} to {float(np.max(t1))} s, poses from "
                f"{self.trajectory.t_start} to {self.trajectory.t_end} s",
            )

    def node_lines(
        self,
        t0: np.ndarray,  # [B] window starts, seconds
        t1: np.ndarray,  # [B] window ends, seconds
        nodes: tuple[int, int],
        height: int,
        width: int,
        max_error_px: float = MAX_LINE_ERROR_PX,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(a [B, R C, 2], e [B, R C, 2], ok [B, R C] bool) at the nodes of a grid on a height x width sensor.

        a: the rotation's displacement over the window, pixels (the flow of a point at infinity);
        e: the unit direction of the translation's (zero where the camera does not move, so the
        flow is a alone); ok: False where the point, or the point at infinity, is behind the camera
        at t0 or t1, and where the line is more than ``max_error_px`` from the exact flow of
        the point at the test depth travel / turn (the lines are first order in the inverse depth:
        a camera that turns far within the window bends them). A window with a node without a line is
        fitted as without poses.
        """
        if (height, width) != (self.camera.height, self.camera.width):
            raise InputError(
                "motion prior",
                "camera",
                f"a {width} x {height} sensor (the events')",
                f"{self.camera.width} x {self.camera.height}",
            )
        t0 = np.asarray(t0, dtype=np.float64)
        t1 = np.asarray(t1, dtype=np.float64)
        self.check_covers(t0, t1)
        b = len(t0)
        tr = t0 + self.t_ref * (t1 - t0)
        poses = self.trajectory.interpolate(np.concatenate([t0, tr, t1])).reshape(3, b, 4, 4)
        p0, pr, p1 = poses
        u, v = node_positions(nodes, height, width)
        x, y = self.camera.undistort_points(u, v)
        ray = np.stack([x, y, np.ones_like(x)], axis=-1)  # [N, 3], depth-1 ray
        world = np.einsum("bij,nj->bni", pr[:, :3, :3], ray)  # [B, N, 3]
        travel = np.linalg.norm(p1[:, :3, 3] - p0[:, :3, 3], axis=-1)  # [B]
        step = _INV_DEPTH_STEP / np.maximum(travel, _MIN_TRAVEL)  # [B] inverse depth

        def seen(pose: np.ndarray, inv_depth: np.ndarray) -> np.ndarray:
            """[B, N, 2] pixels of the points world / inv_depth + c_ref in camera ``pose`` (scaled by
            inv_depth, so inv_depth = 0 is the point at infinity); NaN behind the camera."""
            rel = world + inv_depth[:, None, None] * (pr[:, None, :3, 3] - pose[:, None, :3, 3])
            cam = np.einsum("bji,bnj->bni", pose[:, :3, :3], rel)  # R^T rel
            pu, pv = self.camera.project(cam.reshape(-1, 3))
            return np.stack([pu, pv], axis=-1).reshape(b, -1, 2)

        zero = np.zeros(b)
        a = seen(p1, zero) - seen(p0, zero)
        db = (seen(p1, step) - seen(p0, step) - a) / step[:, None, None]
        ok = np.isfinite(a).all(axis=-1) & np.isfinite(db).all(axis=-1)
        norm = np.linalg.norm(np.where(ok[..., None], db, 0.0), axis=-1, keepdims=True)
        moves = (travel > _MIN_TRAVEL)[:, None, None] & (norm > 0)
        e = np.where(moves, db / np.where(norm > 0, norm, 1.0), 0.0)
        # the line against the exact flow of a point at the depth an orbit of this turn and travel would keep
        # in view (travel / turn; a camera that does not turn bends no line)
        rot = np.einsum("bji,bjk->bik", p0[:, :3, :3], p1[:, :3, :3])  # R0^T R1
        turn = np.arccos(np.clip((np.trace(rot, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0))  # [B] radians
        orbit = turn / np.maximum(travel, _MIN_TRAVEL)  # [B] inverse depth
        r = seen(p1, orbit) - seen(p0, orbit) - a
        across = np.abs(r[..., 0] * e[..., 1] - r[..., 1] * e[..., 0])  # [B, N] px
        with np.errstate(invalid="ignore"):
            ok &= np.isfinite(across) & (across <= max_error_px)
        return np.where(ok[..., None], a, 0.0), np.where(ok[..., None], e, 0.0), ok

    def batch_lines(
        self,
        t0: np.ndarray,  # [B] window starts, seconds
        t1: np.ndarray,  # [B] window ends, seconds
        height: int,
        width: int,
        device: torch.device,
    ) -> Callable:
        """``cmax.NodeLines`` of the windows [t0, t1): nodes -> (a, e, ok) as float32 / bool tensors on
        ``device`` (see :meth:`node_lines`)."""

        def lines(nodes: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
            a, e, ok = self.node_lines(t0, t1, nodes, height, width)
            return (
                torch.from_numpy(a.astype(np.float32)).to(device),
                torch.from_numpy(e.astype(np.float32)).to(device),
                torch.from_numpy(ok).to(device),
            )

        return lines


def scene_motion(scene) -> CameraMotion | None:
    """The camera motion of a ``fastev.scene.Scene`` (None for an events-only scene, which has no poses)."""
    return None if scene.trajectory is None else CameraMotion(scene.camera, scene.trajectory)
