"""Robust e-NeRF's npz trio, as its preprocessing scripts write it (one folder):

    raw_events.npz          position [N, 2] uint16 (x, y), timestamp [N] int nanoseconds, polarity [N] bool
    camera_poses.npz        T_wc_position [F, 3] metres, T_wc_orientation [F, 4] quaternion x y z w,
                            T_wc_timestamp [F] int nanoseconds: camera-to-world, OpenCV camera axes
                            (Robust e-NeRF converts only its posed images from OpenGL axes, not these)
    camera_calibration.npz  intrinsics [3, 3], distortion_model ("plumb_bob"), distortion_params [0, 4 or 5]
                            (k1 k2 p1 p2 [k3]), img_height, img_width, pos_contrast_threshold,
                            neg_contrast_threshold, refractory_period (ns), bayer_pattern ("" or "RGGB")

Timestamps are nanoseconds (the format's unit; ReadOptions.time_unit is ignored), shifted so the
first event is t = 0 (poses by the same amount). Unequal positive and negative thresholds become
their mean as the scene's contrast threshold (both kept in ``extra``). The posed images (views/)
are not imported. The path may be the folder or its raw_events.npz. A missing array is an error
that lists the arrays found.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...errors import InputError
from ..events import EventStream
from .base import Clock, ReadOptions, Recording, sensor_size
from .poses import camera_from_matrix, load_npz_any, poses_from_quaternions

__all__ = ["NAME", "detect", "read"]

NAME = "robust_enerf"
EVENTS, POSES, CALIBRATION = "raw_events.npz", "camera_poses.npz", "camera_calibration.npz"


def _folder(path: Path) -> Path:
    return path.parent if path.is_file() else path


def detect(path: Path) -> bool:
    if path.is_file() and path.name != EVENTS:
        return False
    folder = _folder(path)
    return (folder / EVENTS).is_file() and (folder / CALIBRATION).is_file()


def _need(z: dict, keys: tuple[str, ...], where: Path) -> None:
    missing = [k for k in keys if k not in z]
    if missing:
        raise InputError(where, missing[0], f"arrays {', '.join(keys)} (Robust e-NeRF's names)", f"arrays {sorted(z)}")


def _scalar(z: dict, key: str, where: Path) -> float:
    a = np.asarray(z[key])
    if a.size != 1 or a.dtype.kind not in "iuf" or not np.isfinite(a).all():
        raise InputError(where, key, "one finite number", f"{a!r}")
    return float(a.reshape(()))


def read(path: Path, opts: ReadOptions) -> Recording:
    folder = _folder(path)
    ev_file, cal_file, pose_file = folder / EVENTS, folder / CALIBRATION, folder / POSES
    cal = load_npz_any(cal_file)
    _need(cal, ("intrinsics", "img_height", "img_width"), cal_file)
    recorded = (int(_scalar(cal, "img_width", cal_file)), int(_scalar(cal, "img_height", cal_file)))
    width, height = sensor_size(opts, cal_file, recorded)
    model = str(cal["distortion_model"]) if "distortion_model" in cal else "plumb_bob"
    dist = np.asarray(cal.get("distortion_params", np.zeros(0)), np.float64).ravel()
    if len(dist) and model != "plumb_bob":
        raise InputError(
            cal_file, "distortion_model", "plumb_bob (radial-tangential; fastev has no fisheye model)", repr(model)
        )
    camera = camera_from_matrix(cal["intrinsics"], dist, width, height, cal_file)

    z = load_npz_any(ev_file)
    _need(z, ("position", "timestamp", "polarity"), ev_file)
    pos, ts = np.asarray(z["position"]), np.asarray(z["timestamp"])
    if pos.ndim != 2 or pos.shape[1] != 2 or len(pos) != len(ts):
        raise InputError(ev_file, "position", f"shape [{len(ts)}, 2] (x, y per event)", f"shape {list(pos.shape)}")
    if ts.dtype.kind not in "iu":
        raise InputError(ev_file, "timestamp", "integer nanoseconds", f"dtype {ts.dtype}")
    clock = Clock(scale=1e-9, origin=int(ts[0]) if len(ts) else 0, unit="ns")
    pol = np.asarray(z["polarity"])
    events = EventStream.from_arrays(
        pos[:, 0],
        pos[:, 1],
        clock.seconds(ts),
        pol.astype(np.int8),
        width=width,
        height=height,
        source=str(ev_file),
        polarity="binary",
        sort=opts.sort,
    )

    trajectory = None
    if pose_file.is_file():
        pz = load_npz_any(pose_file)
        _need(pz, ("T_wc_position", "T_wc_orientation", "T_wc_timestamp"), pose_file)
        trajectory = poses_from_quaternions(
            clock.seconds(np.asarray(pz["T_wc_timestamp"])), pz["T_wc_position"], pz["T_wc_orientation"], pose_file
        )

    extra: dict = {"time_unit": "ns"}
    c = None
    if "pos_contrast_threshold" in cal and "neg_contrast_threshold" in cal:
        cp, cn = _scalar(cal, "pos_contrast_threshold", cal_file), _scalar(cal, "neg_contrast_threshold", cal_file)
        c = 0.5 * (cp + cn)
        extra.update(pos_contrast_threshold=cp, neg_contrast_threshold=cn)
    if "refractory_period" in cal:
        extra["refractory_period_s"] = _scalar(cal, "refractory_period", cal_file) * 1e-9
    bayer = str(cal["bayer_pattern"]) if "bayer_pattern" in cal else ""
    if bayer not in ("", "RGGB"):
        raise InputError(cal_file, "bayer_pattern", "'' (monochrome) or 'RGGB'", repr(bayer))
    return Recording(
        events=events,
        camera=camera,
        trajectory=trajectory,
        time_origin_s=clock.origin_s,
        contrast_threshold=c,
        color="bayer_rggb" if bayer else "mono",
        name=folder.name,
        extra=extra,
    )
