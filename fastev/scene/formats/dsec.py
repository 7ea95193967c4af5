"""DSEC-style event h5: ``events/{x, y, t, p}``, ``ms_to_idx``, ``t_offset``.

``events/t`` [N] microseconds since ``t_offset`` (a scalar, microseconds); the absolute time of an
event is t + t_offset, the clock DSEC's poses and images use. ``p`` in {0, 1}. ``ms_to_idx`` (index
of the first event of each millisecond) is checked against t when present. DSEC files are
Blosc-compressed: they need ``hdf5plugin`` (see ``h5``). The sensor size is not in the file: DSEC's
event cameras are 640 x 480, used unless --width/--height say otherwise. Intrinsics live in DSEC's
cam_to_cam.yaml: pass them with --intrinsics (fx fy cx cy ...).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...errors import InputError
from .base import ReadOptions, Recording, read_events, sensor_size
from .h5 import H5_SUFFIXES, open_h5, read_dataset

__all__ = ["NAME", "detect", "read", "DSEC_SENSOR"]

NAME = "dsec"
#: (width, height) of DSEC's Prophesee Gen3.1 event cameras
DSEC_SENSOR = (640, 480)


def detect(path: Path) -> bool:
    if not (path.is_file() and path.suffix.lower() in H5_SUFFIXES):
        return False
    with open_h5(path) as f:
        g = f.get("events")
        return g is not None and hasattr(g, "keys") and all(k in g for k in ("x", "y", "t", "p"))


def read(path: Path, opts: ReadOptions) -> Recording:
    with open_h5(path) as f:
        arr = {k: read_dataset(f, f"events/{k}", path, ndim=1) for k in ("x", "y", "t", "p")}
        offset = read_dataset(f, "t_offset", path) if "t_offset" in f else np.int64(0)
        ms_to_idx = read_dataset(f, "ms_to_idx", path, ndim=1) if "ms_to_idx" in f else None
    t = arr["t"]
    if t.dtype.kind not in "iu":
        raise InputError(path, "events/t", "integer microseconds", f"dtype {t.dtype}")
    if np.ndim(offset) != 0 or np.asarray(offset).dtype.kind not in "iu":
        raise InputError(path, "t_offset", "a scalar integer (microseconds)", f"{np.asarray(offset)!r}")
    width, height = sensor_size(opts, path, DSEC_SENSOR)
    events = read_events(
        arr["x"], arr["y"], t.astype(np.int64) * 1e-6, arr["p"], width, height, path, opts, "events/p", f"{path}:events"
    )
    if ms_to_idx is not None and len(events) and not opts.sort:
        _check_ms_to_idx(ms_to_idx, t, path)
    return Recording(
        events=events,
        time_origin_s=int(offset) * 1e-6,
        name=path.stem,
        extra={"time_unit": "us", "dsec_t_offset_us": int(offset)},
    )


def _check_ms_to_idx(
    ms_to_idx: np.ndarray,  # [M] index of the first event at or after m milliseconds
    t: np.ndarray,  # [N] microseconds
    path: Path,
) -> None:
    idx = np.asarray(ms_to_idx, np.int64)
    if np.any(np.diff(idx) < 0) or (len(idx) and (idx[0] < 0 or idx[-1] > len(t))):
        raise InputError(
            path, "ms_to_idx", f"non-decreasing event indices in [0, {len(t)}]", f"range [{idx.min()}, {idx.max()}]"
        )
    expect = np.searchsorted(t, np.arange(len(idx), dtype=np.int64) * 1000, side="left")
    bad = np.flatnonzero(expect != idx)
    if len(bad):
        m = int(bad[0])
        raise InputError(
            path,
            "ms_to_idx",
            "the index of the first event at or after each millisecond of events/t",
            f"ms_to_idx[{m}] = {idx[m]}, events/t gives {expect[m]}",
        )
