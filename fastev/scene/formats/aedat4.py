"""aedat4 recordings of iniVation cameras (DV software, DAVIS / DVXplorer), read with ``dv-processing``.

dv-processing is optional (extra ``aedat``: pip install dv-processing). The recording's event stream
gives x, y, polarity (bool) and timestamps in microseconds of the Unix epoch; fastev shifts them so
the first event is t = 0 and keeps the shift as the time origin (pose files given to convert are
read in the recording's Unix-epoch clock, in seconds). The sensor size comes from the stream's
metadata. aedat4 files carry no intrinsics; IMU, frame and pose streams are not read.
"""
from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np

from ...errors import InputError
from ..events import EventStream
from .base import Clock, MissingDependencyError, ReadOptions, Recording, sensor_size

__all__ = ["NAME", "detect", "read"]

NAME = "aedat4"


def detect(path: Path) -> bool:
    return path.is_file() and path.suffix.lower() == ".aedat4"


def _dv():
    try:
        return importlib.import_module("dv_processing")
    except ModuleNotFoundError:
        raise MissingDependencyError("reading aedat4 needs dv-processing: pip install 'fastev[aedat]' "
                                     "(or pip install dv-processing)") from None


def read(path: Path, opts: ReadOptions) -> Recording:
    dv = _dv()
    if not path.is_file():
        raise InputError(path, "file", "an existing aedat4 recording", "no such file")
    try:
        rec = dv.io.MonoCameraRecording(str(path))
        if not rec.isEventStreamAvailable():
            raise InputError(path, "events", "an event stream in the recording", f"streams {rec.getStreamNames()}")
        resolution = rec.getEventResolution()
        camera_name = rec.getCameraName()
        batches = []
        while rec.isRunning():
            batch = rec.getNextEventBatch()
            if batch is None:
                break
            if len(batch):
                batches.append(batch.numpy())
    except RuntimeError as e:
        raise InputError(path, "file", "a readable aedat4 recording (truncated or corrupt?)",
                         str(e).strip().splitlines()[-1]) from None
    recorded = (int(resolution[0]), int(resolution[1])) if resolution is not None else None
    width, height = sensor_size(opts, path, recorded)
    a = np.concatenate(batches) if batches else np.zeros(0, dtype=[("timestamp", "<i8"), ("x", "<i2"),
                                                                    ("y", "<i2"), ("polarity", "i1")])
    ts = a["timestamp"]
    clock = Clock(scale=1e-6, origin=int(ts[0]) if len(ts) else 0, unit="us")
    events = EventStream.from_arrays(a["x"], a["y"], clock.seconds(ts), a["polarity"].astype(np.int8), width=width,
                                     height=height, source=str(path), polarity="binary", sort=opts.sort)
    return Recording(events=events, time_origin_s=clock.origin_s, name=path.stem,
                     extra={"time_unit": "us", "camera_model": str(camera_name)})
