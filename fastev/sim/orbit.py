"""Camera trajectories for the simulator: an orbit around the origin, or one read from a file.

Poses are camera-to-world 4x4 matrices in OpenCV axes (x right, y down, z forward), world z up,
metres of the normalised scene (the object fits the sphere of radius ``scene_radius``).
A path gives the view timestamps (the frames of the output trajectory) and the pose at any
time (for the adaptive in-between frames, the test views and the optical-flow differences).
"""

from __future__ import annotations

import math
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..scene.trajectory import Trajectory, look_at, quaternion_to_rotation
from .settings import Section

__all__ = ["Orbit", "OrbitPath", "FilePath", "read_trajectory_file", "make_path"]


@dataclass(frozen=True)
class Orbit:
    """A camera circling the origin, looking at it.

    At time t (seconds) of ``duration``: azimuth = start_azimuth + 360 * turns * t / duration
    (degrees, counter-clockwise seen from +z), elevation = elevation + wobble * sin(2 pi *
    wobble_cycles * t / duration) (degrees above the xy plane), distance ``radius`` (metres).
    """

    radius: float
    elevation_deg: float
    wobble_deg: float
    wobble_cycles: float
    turns: float
    start_azimuth_deg: float
    duration: float

    @classmethod
    def from_section(cls, o: Section, duration: float) -> "Orbit":
        elev = o.number("elevation_deg", lo=-89.0, hi=89.0)
        wobble = o.number("wobble_deg", lo=0.0, hi=89.0)
        if abs(elev) + wobble >= 90.0:
            raise o.fail("wobble_deg", f"|elevation_deg| + wobble_deg < 90 (elevation_deg is {elev})", wobble)
        return cls(
            radius=o.number("radius", lo=0, lo_open=True),
            elevation_deg=elev,
            wobble_deg=wobble,
            wobble_cycles=o.number("wobble_cycles", lo=0),
            turns=o.number("turns"),
            start_azimuth_deg=o.number("start_azimuth_deg"),
            duration=duration,
        )

    def eyes(self, times: np.ndarray) -> np.ndarray:
        """[M] seconds -> [M, 3] camera centres, metres."""
        s = np.asarray(times, np.float64) / self.duration
        az = np.deg2rad(self.start_azimuth_deg + 360.0 * self.turns * s)
        el = np.deg2rad(self.elevation_deg + self.wobble_deg * np.sin(2 * np.pi * self.wobble_cycles * s))
        return self.radius * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)

    def poses_at(self, times: np.ndarray) -> np.ndarray:
        """[M] seconds -> [M, 4, 4] camera-to-world poses looking at the origin (any t, also outside [0, duration])."""
        return np.stack([look_at(e, np.zeros(3)) for e in self.eyes(np.atleast_1d(times))])


class OrbitPath:
    """``views`` frames evenly spaced over [0, duration] (both ends included) on an :class:`Orbit`."""

    def __init__(self, orbit: Orbit, views: int):
        self.orbit = orbit
        self.view_times = np.linspace(0.0, orbit.duration, views)

    def poses_at(self, times: np.ndarray) -> np.ndarray:
        return self.orbit.poses_at(times)

    @property
    def min_distance(self) -> float:
        """Closest approach of the camera to the origin, metres."""
        return self.orbit.radius


class FilePath:
    """A recorded trajectory: its samples are the view frames; poses between them are
    SE(3)-interpolated (slerp + linear), and times outside its span take the end poses."""

    def __init__(self, trajectory: Trajectory):
        if len(trajectory) < 2:
            raise InputError(trajectory.source, "timestamps", "at least 2 poses", str(len(trajectory)))
        self.trajectory = trajectory
        self.view_times = trajectory.timestamps

    def poses_at(self, times: np.ndarray) -> np.ndarray:
        tr = self.trajectory
        return tr.interpolate(np.clip(np.atleast_1d(times), tr.t_start, tr.t_end))

    @property
    def min_distance(self) -> float:
        return float(np.linalg.norm(self.trajectory.centres, axis=1).min())


def read_trajectory_file(path: str | Path) -> Trajectory:
    """Read poses from ``.npz`` (``timestamps`` [F] s, ``poses`` [F, 4, 4] camera-to-world) or from
    text, one pose a line: ``t px py pz qx qy qz qw`` (seconds; camera centre in metres;
    camera-to-world rotation as a unit quaternion, OpenCV axes). Lines starting with # are skipped."""
    path = Path(path)
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as z:
                if "timestamps" not in z.files or "poses" not in z.files:
                    raise InputError(
                        path,
                        "timestamps/poses",
                        "arrays timestamps [F] and poses [F, 4, 4]",
                        f"arrays {sorted(z.files)}",
                    )
                return Trajectory(z["timestamps"], z["poses"], source=str(path))
        except InputError:
            raise  # already names the field (a missing array, or Trajectory's own check of the poses)
        except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
            raise InputError(path, "file", "a readable .npz archive", str(e)) from None
    try:
        lines = path.read_text().splitlines()
    except OSError as e:
        raise InputError(path, "file", "a readable trajectory text file", str(e)) from None
    rows = []
    for n, line in enumerate(lines, 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            vals = [float(a) for a in line.replace(",", " ").split()]
        except ValueError:
            vals = []
        if len(vals) != 8 or not all(math.isfinite(v) for v in vals):
            raise InputError(path, f"line {n}", "8 numbers: t px py pz qx qy qz qw", repr(line.strip()[:80]))
        q = np.array(vals[4:])
        if abs(np.linalg.norm(q) - 1.0) > 1e-3:
            raise InputError(path, f"line {n}", "a unit quaternion qx qy qz qw", f"norm {np.linalg.norm(q):.4f}")
        rows.append(vals)
    if not rows:
        raise InputError(path, "poses", "at least one line t px py pz qx qy qz qw", "no poses")
    a = np.asarray(rows)
    poses = np.tile(np.eye(4), (len(a), 1, 1))
    poses[:, :3, :3] = quaternion_to_rotation(a[:, 4:8])
    poses[:, :3, 3] = a[:, 1:4]
    return Trajectory(a[:, 0], poses, source=str(path))


def make_path(s: Section) -> OrbitPath | FilePath:
    """The camera path of a simulate config: ``trajectory: orbit`` (``orbit``, ``views``, ``duration``)
    or ``trajectory: file`` (``trajectory_file``)."""
    kind = s.choice("trajectory", ("orbit", "file"))
    if kind == "file":
        return FilePath(read_trajectory_file(s.path("trajectory_file", what="trajectory file (.txt or .npz)")))
    duration = s.number("duration", lo=0, lo_open=True)
    return OrbitPath(Orbit.from_section(s.section("orbit"), duration), s.integer("views", lo=2))
