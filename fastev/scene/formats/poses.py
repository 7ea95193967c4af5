"""Pose and intrinsics files that convert accepts on their own (``--poses``, ``--intrinsics``).

Poses (camera-to-world, OpenCV camera axes: x right, y down, z forward):
  * text, one pose a line ``t px py pz qx qy qz qw`` (t seconds, position metres, unit quaternion
    x y z w; lines starting with # are comments) -- the Event Camera Dataset's groundtruth.txt;
  * npz with ``timestamps`` [F] seconds and ``poses`` [F, 4, 4] (fastev's trajectory.npz);
  * npz with ``T_wc_timestamp`` [F] nanoseconds, ``T_wc_position`` [F, 3], ``T_wc_orientation``
    [F, 4] x y z w (Robust e-NeRF's camera_poses.npz).
Intrinsics (pixels; pixel centres at integer coordinates, as OpenCV):
  * text, one line ``fx fy cx cy [k1 k2 p1 p2 [k3]]`` (the Event Camera Dataset's calib.txt);
  * text, 3 lines of 3 numbers: the 3 x 3 matrix K;
  * text, 4 or 5 lines of 4 numbers: EventNeRF's intrinsics file (see ``eventnerf.parse_intrinsics``);
  * npz with ``intrinsics`` or ``K`` [3, 3] and optional ``distortion_params`` (Robust e-NeRF's
    camera_calibration.npz).
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from ...errors import InputError
from ..camera import PinholeCamera
from ..scene import load_npz
from ..trajectory import Trajectory, quaternion_to_rotation

__all__ = [
    "read_poses",
    "read_pose_text",
    "poses_from_quaternions",
    "read_intrinsics",
    "camera_from_vector",
    "camera_from_matrix",
    "read_numeric_text",
    "load_npz_any",
]


def read_numeric_text(path: Path, columns: int | None = None, what: str = "numbers") -> np.ndarray:
    """[L, C] float64 from a whitespace-separated text file (# comments); errors name the line."""
    if not path.is_file():
        raise InputError(path, "file", f"an existing text file of {what}", "no such file")
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message="loadtxt: input contained no data")
            rows = np.loadtxt(path, dtype=np.float64, comments="#", ndmin=2)
    except ValueError as e:
        raise InputError(
            path, "text", f"{what}, whitespace-separated", _first_bad_line(path, columns) or str(e).splitlines()[-1]
        ) from None
    if rows.size == 0:
        return np.zeros((0, columns or 0))
    if columns is not None and rows.shape[1] != columns:
        raise InputError(path, "columns", f"{columns} numbers a line ({what})", f"{rows.shape[1]}")
    return rows


def _first_bad_line(path: Path, columns: int | None) -> str | None:
    """Where a text file of numbers that numpy refused goes wrong, by its 1-based line number (numpy
    counts data rows, which skip comments and blank lines): a word that is no number, or a line with
    another count of numbers than ``columns`` (or than the first line's)."""
    want = columns
    with open(path, errors="replace") as f:
        for number, line in enumerate(f, 1):
            words = line.split("#", 1)[0].split()
            if not words:
                continue
            for word in words:
                try:
                    float(word)
                except ValueError:
                    return f"line {number}: {word!r} is not a number ({line.strip()[:80]!r})"
            want = len(words) if want is None else want
            if len(words) != want:
                return f"line {number}: {len(words)} numbers, not {want} ({line.strip()[:80]!r})"
    return None


def poses_from_quaternions(
    t: np.ndarray,  # [F] seconds
    position: np.ndarray,  # [F, 3] metres, camera centre in the world
    quat: np.ndarray,  # [F, 4] x y z w, camera-to-world rotation
    where: str | Path,
) -> Trajectory:
    """A Trajectory from positions and quaternions; quaternions far from unit length are an error."""
    t = np.asarray(t, np.float64)
    position = np.asarray(position, np.float64)
    quat = np.asarray(quat, np.float64)
    f = len(t)
    if position.shape != (f, 3):
        raise InputError(where, "position", f"shape [{f}, 3]", f"shape {list(position.shape)}")
    if quat.shape != (f, 4):
        raise InputError(where, "orientation", f"shape [{f}, 4] (qx qy qz qw)", f"shape {list(quat.shape)}")
    norm = np.linalg.norm(quat, axis=1)
    bad = np.flatnonzero(~np.isfinite(norm) | (np.abs(norm - 1) > 1e-2))
    if len(bad):
        k = int(bad[0])
        raise InputError(where, f"orientation[{k}]", "a unit quaternion qx qy qz qw", f"norm {norm[k]:.4g}")
    poses = np.tile(np.eye(4), (f, 1, 1))
    poses[:, :3, :3] = quaternion_to_rotation(quat)
    poses[:, :3, 3] = position
    return Trajectory(t, poses, source=str(where))


def read_pose_text(path: Path, time_origin_s: float = 0.0) -> Trajectory:
    """``t px py pz qx qy qz qw`` lines -> Trajectory, times shifted by ``-time_origin_s``."""
    rows = read_numeric_text(path, 8, "t px py pz qx qy qz qw")
    if len(rows) == 0:
        raise InputError(path, "poses", "at least one pose line t px py pz qx qy qz qw", "no lines")
    return poses_from_quaternions(rows[:, 0] - time_origin_s, rows[:, 1:4], rows[:, 4:8], path)


def load_npz_any(path: Path) -> dict[str, np.ndarray]:
    """All arrays of an .npz, with errors naming the file (missing, truncated, corrupt, not an npz)."""
    return load_npz(Path(path), (), None)


def read_poses(path: str | Path, time_origin_s: float = 0.0) -> Trajectory:
    """A pose file (text or npz, see the module docstring) -> Trajectory in the scene's clock.

    The file's times are in the source recording's clock (seconds); ``time_origin_s`` is subtracted.

    Args:
        path: the pose file: text ``t px py pz qx qy qz qw`` a line (seconds, metres, unit quaternion),
            fastev's trajectory.npz (``timestamps``, ``poses``) or Robust e-NeRF's camera_poses.npz.
        time_origin_s: the time, in the file's clock (seconds), that the scene's t = 0 stands for
            (:class:`Recording`'s ``time_origin_s``).

    Returns:
        The :class:`fastev.scene.trajectory.Trajectory`: timestamps [F] seconds in the scene's clock and
        camera-to-world poses [F, 4, 4] (OpenCV axes, metres); ``source`` is the file.

    Raises:
        InputError: naming the file, for a missing, unreadable or malformed file or non-rigid poses.
    """
    path = Path(path)
    if path.suffix.lower() != ".npz":
        return read_pose_text(path, time_origin_s)
    z = load_npz_any(path)
    if "timestamps" in z and "poses" in z:
        return Trajectory(np.asarray(z["timestamps"], np.float64) - time_origin_s, z["poses"], source=str(path))
    robust = ("T_wc_timestamp", "T_wc_position", "T_wc_orientation")
    if all(k in z for k in robust):
        t = np.asarray(z["T_wc_timestamp"], np.float64) * 1e-9 - time_origin_s
        return poses_from_quaternions(t, z["T_wc_position"], z["T_wc_orientation"], path)
    raise InputError(
        path,
        "arrays",
        "timestamps + poses (seconds, [F, 4, 4] camera-to-world) or "
        "T_wc_timestamp + T_wc_position + T_wc_orientation (Robust e-NeRF)",
        f"arrays {sorted(z)}",
    )


def camera_from_vector(v: np.ndarray, width: int, height: int, where: str | Path) -> PinholeCamera:
    """``fx fy cx cy [k1 k2 p1 p2 [k3]]`` -> PinholeCamera."""
    v = np.asarray(v, np.float64).ravel()
    if len(v) not in (4, 8, 9):
        raise InputError(
            where, "intrinsics", "fx fy cx cy, optionally followed by k1 k2 p1 p2 [k3]", f"{len(v)} numbers"
        )
    dist = tuple(v[4:]) + (0.0,) * (9 - len(v)) if len(v) > 4 else (0.0,) * 5
    try:
        return PinholeCamera(*map(float, v[:4]), int(width), int(height), dist)
    except InputError as e:
        raise InputError(where, e.field, e.expected, e.got) from None


def camera_from_matrix(K: np.ndarray, dist, width: int, height: int, where: str | Path) -> PinholeCamera:
    """[3, 3] K (+ up to 5 OpenCV coefficients) -> PinholeCamera, checking K's form."""
    K = np.asarray(K, np.float64)
    if (
        K.shape != (3, 3)
        or not np.all(np.isfinite(K))
        or abs(K[2, 2] - 1) > 1e-9
        or np.any(K[2, :2] != 0)
        or K[1, 0] != 0
    ):
        raise InputError(
            where,
            "intrinsics",
            "a 3 x 3 matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]",
            np.array2string(K.ravel(), precision=4),
        )
    dist = np.asarray(dist if dist is not None else [], np.float64).ravel()
    if len(dist) > 5:
        raise InputError(where, "distortion", "at most 5 OpenCV coefficients k1 k2 p1 p2 k3", f"{len(dist)}")
    try:
        return PinholeCamera.from_matrix(K, width, height, tuple(dist))
    except InputError as e:
        raise InputError(where, e.field, e.expected, e.got) from None


def read_intrinsics(path: str | Path, width: int, height: int) -> PinholeCamera:
    """An intrinsics file (see the module docstring) -> PinholeCamera for a width x height sensor.

    Args:
        path: the intrinsics file: text ``fx fy cx cy [k1 k2 p1 p2 [k3]]``, a 3 x 3 K, EventNeRF's 4 x 4
            (+ distortion row), or an npz with ``intrinsics`` or ``K`` (pixels).
        width: sensor columns, pixels.
        height: sensor rows, pixels.

    Returns:
        The :class:`fastev.scene.camera.PinholeCamera` (focal lengths and principal point in pixels,
        pixel centres at integer coordinates, OpenCV distortion coefficients).

    Raises:
        InputError: naming the file, for a missing or malformed file or a distortion model other than
            plumb_bob.
    """
    from .eventnerf import parse_intrinsics  # here, not at the top: eventnerf imports this module

    path = Path(path)
    if path.suffix.lower() == ".npz":
        z = load_npz_any(path)
        key = "intrinsics" if "intrinsics" in z else "K" if "K" in z else None
        if key is None:
            raise InputError(path, "intrinsics", "an array named intrinsics or K ([3, 3])", f"arrays {sorted(z)}")
        model = str(z["distortion_model"]) if "distortion_model" in z else "plumb_bob"
        dist = z.get("distortion_params")
        if dist is not None and np.size(dist) and model != "plumb_bob":
            raise InputError(path, "distortion_model", "plumb_bob (radial-tangential)", repr(model))
        return camera_from_matrix(z[key], dist, width, height, path)
    rows = read_numeric_text(path, None, "intrinsics")
    if rows.shape[0] == 1:
        return camera_from_vector(rows[0], width, height, path)
    if rows.shape == (3, 3):
        return camera_from_matrix(rows, None, width, height, path)
    if rows.shape in ((4, 4), (5, 4)):
        return parse_intrinsics(rows, width, height, path)
    raise InputError(
        path,
        "intrinsics",
        "one line fx fy cx cy [k1 k2 p1 p2 k3], a 3 x 3 K, or EventNeRF's 4 x 4 (+ distortion row)",
        f"{rows.shape[0]} lines of {rows.shape[1]} numbers",
    )
