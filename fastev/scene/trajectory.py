"""Camera trajectory: timestamps and camera-to-world poses (OpenCV axes), SE(3)-interpolated."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError

__all__ = [
    "Trajectory",
    "rotation_to_quaternion",
    "quaternion_to_rotation",
    "look_at",
    "time_tolerance",
    "TIME_FLOOR_S",
    "TIME_ULPS",
]

#: Times derived from the same clock by a few float64 operations (pose i at ``i / (F - 1) * max(t)``, an anchor
#: ending at ``(hi - half) + half``) agree to a few ulps, not exactly: every comparison of times, spans and
#: frame boundaries (coverage checks, interpolation, ground-truth view times, trimming to the poses) counts
#: two times as equal within ``time_tolerance`` of them, and lookups clip into the span.
TIME_ULPS = 64
TIME_FLOOR_S = 1e-9


def time_tolerance(*times: float) -> float:
    """Seconds within which times near ``times`` count as equal.

    Args:
        *times: the times compared, seconds (none: the floor).

    Returns:
        ``TIME_ULPS`` ulps of the largest magnitude among them, and at least ``TIME_FLOOR_S`` (far below
        any sensor's clock tick), seconds.

    >>> time_tolerance(59.0) == TIME_FLOOR_S, time_tolerance(1.7e9) > 1e-6
    (True, True)
    """
    m = max((abs(float(t)) for t in times), default=0.0)
    return max(TIME_FLOOR_S, TIME_ULPS * float(np.spacing(m)))


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Camera poses over time: camera-to-world transforms (OpenCV axes: x right, y down, z forward).

    Poses must be rigid: orthonormal rotation with determinant +1 and last row (0, 0, 0, 1).
    Interpolation between samples: slerp on rotation, linear on the camera centre.

    Attributes:
        timestamps: [F] float64 seconds, strictly increasing (F >= 1).
        poses: [F, 4, 4] float64 camera-to-world (translation in world units, metres).
        source: where the poses came from (a file path), named in error messages.

    Raises:
        InputError: naming ``source`` and the field, for shapes that do not match, non-finite or
            non-increasing times, or poses that are not rigid.
    """

    timestamps: np.ndarray
    poses: np.ndarray
    source: str = field(default="<memory>")

    def __post_init__(self) -> None:
        t = np.ascontiguousarray(self.timestamps, dtype=np.float64)
        P = np.ascontiguousarray(self.poses, dtype=np.float64)
        object.__setattr__(self, "timestamps", t)
        object.__setattr__(self, "poses", P)
        src = self.source
        if t.ndim != 1 or len(t) < 1:
            raise InputError(src, "timestamps", "a non-empty 1-D array of seconds", f"shape {t.shape}")
        if P.shape != (len(t), 4, 4):
            raise InputError(
                src,
                "poses",
                f"shape [{len(t)}, 4, 4] (one 4x4 camera-to-world per timestamp)",
                f"shape {list(P.shape)}",
            )
        if not np.all(np.isfinite(t)):
            raise InputError(src, "timestamps", "finite values", "NaN or inf")
        if np.any(np.diff(t) <= 0):
            bad = int(np.flatnonzero(np.diff(t) <= 0)[0]) + 1
            raise InputError(src, "timestamps", "strictly increasing times", f"t[{bad}] = {t[bad]} after {t[bad - 1]}")
        if not np.all(np.isfinite(P)):
            bad = int(np.flatnonzero(~np.isfinite(P).all(axis=(1, 2)))[0])
            raise InputError(src, f"poses[{bad}]", "finite values", "NaN or inf")
        check_rigid(P, src)

    def __len__(self) -> int:
        return len(self.timestamps)

    @property
    def t_start(self) -> float:
        """Time of the first pose, seconds."""
        return float(self.timestamps[0])

    @property
    def t_end(self) -> float:
        """Time of the last pose, seconds."""
        return float(self.timestamps[-1])

    @property
    def centres(self) -> np.ndarray:
        """[F, 3] camera centres in world units."""
        return self.poses[:, :3, 3]

    @property
    def tolerance(self) -> float:
        """Seconds within which a time counts as at the span's ends (``time_tolerance``)."""
        return time_tolerance(self.t_start, self.t_end)

    def covers(self, t0: float, t1: float) -> bool:
        """Whether the trajectory spans a time window.

        Args:
            t0: start of the window, seconds.
            t1: end of the window, seconds.

        Returns:
            True if [t0, t1] (seconds) lies inside the span, to within ``tolerance`` at each end.
        """
        tol = self.tolerance
        return self.t_start - tol <= t0 and t1 <= self.t_end + tol

    def interpolate(self, times: np.ndarray) -> np.ndarray:
        """Poses at any times: slerp on rotation, linear on the camera centre, between the samples around
        each time. Times within ``tolerance`` of the span are clipped into it; times further outside are
        an error.

        Args:
            times: [M] seconds (a scalar: one time).

        Returns:
            [M, 4, 4] float64 camera-to-world poses.

        Raises:
            InputError: for a time outside the span (beyond ``tolerance``).
        """
        times = np.atleast_1d(np.asarray(times, dtype=np.float64))
        if len(times) and not self.covers(float(times.min()), float(times.max())):
            raise InputError(
                self.source,
                "timestamps",
                f"query times inside the trajectory's span [{self.t_start}, {self.t_end}] s",
                f"[{times.min()}, {times.max()}]",
            )
        times = np.clip(times, self.t_start, self.t_end)
        if len(self) == 1:
            return np.repeat(self.poses[:1], len(times), axis=0)
        i = np.clip(np.searchsorted(self.timestamps, times, side="right") - 1, 0, len(self) - 2)
        t0, t1 = self.timestamps[i], self.timestamps[i + 1]
        a = np.clip((times - t0) / (t1 - t0), 0.0, 1.0)
        q0 = rotation_to_quaternion(self.poses[i, :3, :3])
        q1 = rotation_to_quaternion(self.poses[i + 1, :3, :3])
        q = _slerp(q0, q1, a)
        out = np.tile(np.eye(4), (len(times), 1, 1))
        out[:, :3, :3] = quaternion_to_rotation(q)
        out[:, :3, 3] = (1 - a)[:, None] * self.poses[i, :3, 3] + a[:, None] * self.poses[i + 1, :3, 3]
        return out


def check_rigid(P: np.ndarray, src: str, tol: float = 1e-4) -> None:
    """Raise InputError unless every [4, 4] in P is a rigid transform."""
    R = P[:, :3, :3]
    err = np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)).max(axis=(1, 2))
    det = np.linalg.det(R)
    bottom = np.abs(P[:, 3, :] - np.array([0, 0, 0, 1.0])).max(axis=1)
    bad = np.flatnonzero((err > tol) | (det < 0) | (bottom > tol))
    if len(bad):
        k = int(bad[0])
        raise InputError(
            src,
            f"poses[{k}]",
            "a rigid camera-to-world transform (orthonormal rotation, det +1, last row 0 0 0 1)",
            f"|R^T R - I| = {err[k]:.2e}, det = {det[k]:.4f}",
        )


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation matrices to quaternions.

    Args:
        R: [..., 3, 3] rotations.

    Returns:
        [..., 4] float64 unit quaternions (x, y, z, w), w >= 0.
    """
    R = np.asarray(R, dtype=np.float64)
    shp = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    q = np.empty((len(R), 4))
    tr = np.trace(R, axis1=1, axis2=2)
    for n in range(len(R)):
        m = R[n]
        if tr[n] > 0:
            s = 2 * np.sqrt(tr[n] + 1)
            q[n] = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
        else:
            i = int(np.argmax(np.diag(m)))
            j, k = (i + 1) % 3, (i + 2) % 3
            s = 2 * np.sqrt(max(1 + m[i, i] - m[j, j] - m[k, k], 1e-300))
            v = np.empty(4)
            v[i] = s / 4
            v[j] = (m[j, i] + m[i, j]) / s
            v[k] = (m[k, i] + m[i, k]) / s
            v[3] = (m[k, j] - m[j, k]) / s
            q[n] = v
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 3] < 0] *= -1
    return q.reshape(*shp, 4)


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """Quaternions to rotation matrices.

    Args:
        q: [..., 4] quaternions (x, y, z, w), normalised here.

    Returns:
        [..., 3, 3] float64 rotation matrices.
    """
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def _slerp(q0: np.ndarray, q1: np.ndarray, a: np.ndarray) -> np.ndarray:
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-6
    s = np.sin(theta)
    w0 = np.where(small, 1 - a, np.sin((1 - a) * theta) / np.where(small, 1, s))
    w1 = np.where(small, a, np.sin(a * theta) / np.where(small, 1, s))
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """A camera at ``eye`` looking at ``target``.

    Args:
        eye: [3] camera centre, world units (metres).
        target: [3] the point it looks at.
        up: [3] the world direction that appears up in the image (``up`` None: +z).

    Returns:
        [4, 4] float64 camera-to-world (OpenCV axes: z toward target, y down).
    """
    up = np.array([0.0, 0.0, 1.0]) if up is None else up
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    P = np.eye(4)
    P[:3, 0], P[:3, 1], P[:3, 2], P[:3, 3] = x, y, z, eye
    return P
