"""Plain npz of events: arrays ``x``, ``y``, ``t``, ``p`` [N] (+ optional scalars ``width``, ``height``).

p in {0, 1} or {-1, +1} (see ``base.polarity_mode``); t follows ReadOptions.time_unit (default "auto":
fractional values are seconds, whole numbers microseconds). The sensor size is --width/--height,
else the file's ``width``/``height``, else an error. No intrinsics, no poses: pass --intrinsics and
--poses. Writing stores t in seconds (float64) with width and height.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...errors import InputError
from ...io_utils import write_npz
from ..scene import Scene
from .base import ReadOptions, Recording, read_events, resolve_clock, sensor_size
from .poses import load_npz_any

__all__ = ["NAME", "detect", "read", "write"]

NAME = "npz"
KEYS = ("x", "y", "t", "p")


def detect(path: Path) -> bool:
    if not (path.is_file() and path.suffix.lower() == ".npz"):
        return False
    try:
        with np.load(path, allow_pickle=False) as z:
            return all(k in z.files for k in KEYS)
    except (ValueError, OSError, EOFError):
        return False


def _size_scalar(z: dict, key: str, where: Path) -> int:
    a = np.asarray(z[key])
    if a.size != 1 or a.dtype.kind not in "iuf" or float(a.reshape(())) <= 0:
        raise InputError(where, key, "one positive number (pixels)", f"{a!r}")
    return int(a.reshape(()))


def read(path: Path, opts: ReadOptions) -> Recording:
    z = load_npz_any(path)
    missing = [k for k in KEYS if k not in z]
    if missing:
        raise InputError(path, missing[0], "arrays x, y, t, p", f"arrays {sorted(z)}")
    recorded = None
    if "width" in z and "height" in z:
        recorded = (_size_scalar(z, "width", path), _size_scalar(z, "height", path))
    width, height = sensor_size(opts, path, recorded)
    clock = resolve_clock(z["t"], opts.time_unit, path)
    events = read_events(z["x"], z["y"], clock.seconds(z["t"]), z["p"], width, height, path, opts)
    return Recording(events=events, time_origin_s=clock.origin_s, name=path.stem, extra={"time_unit": clock.unit})


def write(scene: Scene, dst: str | Path, *, overwrite: bool = False) -> dict:
    """Write the scene's events as a plain npz (t seconds, p +1/-1, width, height), atomically."""
    dst = Path(dst)
    if dst.exists() and not overwrite:
        raise FileExistsError(f"{dst} exists (pass overwrite=True / --overwrite to replace it)")
    ev = scene.events
    write_npz(dst, x=ev.x, y=ev.y, t=ev.t, p=ev.p, width=np.int64(ev.width), height=np.int64(ev.height))
    return {"path": str(dst), "events": len(ev)}
