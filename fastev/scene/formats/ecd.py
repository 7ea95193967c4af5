"""Event Camera Dataset / ESIM text layout: a folder with ``events.txt`` and optional calibration and poses.

    events.txt       one event a line: ``t x y p`` (t seconds, x column, y row, p in {0, 1})
    calib.txt        one line ``fx fy cx cy k1 k2 p1 p2 k3`` (pixels; OpenCV radial-tangential)
    groundtruth.txt  ``t px py pz qx qy qz qw`` a line: the camera's pose in the world (camera-to-world;
                     position metres, unit quaternion x y z w; the camera frame is the sensor's optical
                     frame, x right, y down, z forward, as OpenCV), in the clock of events.txt
    images.txt       ``t images/frame_NNNNNNNN.png`` (only used for the sensor size)

Timestamps follow ReadOptions.time_unit (default "auto": the dataset's fractional seconds stay
seconds; whole-number clocks are microseconds, see ``base.resolve_clock``); groundtruth.txt is read
in the same clock. The sensor size is not recorded: --width/--height, else the first image's size,
else the Event Camera Dataset's sensor, DAVIS240C, 240 x 180 (marked ``extra.sensor_size``; events
outside it are an error asking for --width/--height). The APS frames are not imported as ground
truth (they are not calibrated intensity). The path may be the folder or its events.txt.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ...errors import InputError
from ..scene import Scene
from ..trajectory import rotation_to_quaternion
from .base import ReadOptions, Recording, atomic_folder, read_events, resolve_clock, sensor_size
from .poses import camera_from_vector, poses_from_quaternions, read_numeric_text

__all__ = ["NAME", "detect", "read", "write", "ECD_SENSOR"]

NAME = "ecd"
EVENTS, CALIB, GROUNDTRUTH, IMAGES = "events.txt", "calib.txt", "groundtruth.txt", "images.txt"
#: (width, height) of the Event Camera Dataset's DAVIS240C: the sensor of a folder without images.txt
ECD_SENSOR = (240, 180)


def _folder(path: Path) -> Path:
    return path.parent if path.is_file() else path


def detect(path: Path) -> bool:
    if path.is_file():
        return path.name == EVENTS
    return (path / EVENTS).is_file()


def _image_size(folder: Path) -> tuple[int, int] | None:
    listing = folder / IMAGES
    if not listing.is_file():
        return None
    for line in listing.read_text().splitlines():
        parts = line.split()
        if len(parts) >= 2 and not line.lstrip().startswith("#"):
            img = cv2.imread(str(folder / parts[1]), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise InputError(folder / parts[1], "image", "a readable image (listed in images.txt)", "unreadable")
            return int(img.shape[1]), int(img.shape[0])
    return None


def read(path: Path, opts: ReadOptions) -> Recording:
    folder = _folder(path)
    ev_file = path if path.is_file() else folder / EVENTS
    rows = read_numeric_text(ev_file, 4, "t x y p")
    recorded = _image_size(folder)
    width, height = sensor_size(opts, ev_file, recorded or ECD_SENSOR)
    extra = {}
    if opts.width is None and recorded is None:
        _check_fits_davis240(rows, ev_file)
        extra["sensor_size"] = "the Event Camera Dataset's DAVIS240C, assumed (no images.txt)"
    clock = resolve_clock(rows[:, 0], opts.time_unit, ev_file)
    p = rows[:, 3]
    events = read_events(rows[:, 1], rows[:, 2], clock.seconds(rows[:, 0]), p, width, height, ev_file, opts)
    camera = None
    if (folder / CALIB).is_file():
        calib = read_numeric_text(folder / CALIB, None, "fx fy cx cy k1 k2 p1 p2 k3")
        if calib.shape[0] != 1:
            raise InputError(
                folder / CALIB, "calibration", "one line fx fy cx cy k1 k2 p1 p2 k3", f"{calib.shape[0]} lines"
            )
        camera = camera_from_vector(calib[0], width, height, folder / CALIB)
    trajectory = None
    if (folder / GROUNDTRUTH).is_file():
        gt = read_numeric_text(folder / GROUNDTRUTH, 8, "t px py pz qx qy qz qw")
        if len(gt):
            trajectory = poses_from_quaternions(clock.seconds(gt[:, 0]), gt[:, 1:4], gt[:, 4:8], folder / GROUNDTRUTH)
    return Recording(
        events=events,
        camera=camera,
        trajectory=trajectory,
        time_origin_s=clock.origin_s,
        name=folder.name,
        extra={"time_unit": clock.unit, **extra},
    )


def _check_fits_davis240(
    rows: np.ndarray,  # [N, 4] t x y p as read
    where: Path,
) -> None:
    """An InputError asking for the sensor size unless every event lies on the assumed DAVIS240C."""
    if not len(rows):
        return
    xmax, ymax = float(rows[:, 1].max()), float(rows[:, 2].max())
    if xmax >= ECD_SENSOR[0] or ymax >= ECD_SENSOR[1]:
        raise InputError(
            where,
            "sensor size",
            f"--width W --height H (no images.txt records it, and the Event "
            f"Camera Dataset's {ECD_SENSOR[0]} x {ECD_SENSOR[1]} DAVIS240C does not hold these events)",
            f"x up to {xmax:g}, y up to {ymax:g}",
        )


def write(scene: Scene, dst: str | Path, *, overwrite: bool = False) -> dict:
    """Write ``scene`` as an Event Camera Dataset folder: events.txt, calib.txt and, with poses,
    groundtruth.txt (times in seconds, atomically)."""
    ev, cam = scene.events, scene.camera
    with atomic_folder(dst, overwrite) as tmp:
        table = np.empty((len(ev), 4))
        table[:, 0], table[:, 1], table[:, 2], table[:, 3] = ev.t, ev.x, ev.y, ev.p > 0
        np.savetxt(tmp / EVENTS, table, fmt=["%.9f", "%d", "%d", "%d"])
        vals = (cam.fx, cam.fy, cam.cx, cam.cy, *cam.distortion)
        (tmp / CALIB).write_text(" ".join(f"{v:.10g}" for v in vals) + "\n")
        if scene.trajectory is not None:
            tr = scene.trajectory
            q = rotation_to_quaternion(tr.poses[:, :3, :3])
            gt = np.concatenate([tr.timestamps[:, None], tr.centres, q], 1)
            np.savetxt(tmp / GROUNDTRUTH, gt, fmt="%.9f", header="timestamp px py pz qx qy qz qw")
    return {"path": str(dst), "events": len(ev), "poses": 0 if scene.trajectory is None else len(scene.trajectory)}
