"""aedat4 recordings of iniVation cameras (DV software, DAVIS / DVXplorer), read with ``dv-processing``.

dv-processing is optional (extra ``aedat``: pip install dv-processing). The recording's event stream
gives x, y, polarity (bool) and timestamps in microseconds of the Unix epoch; fastev shifts them so
the first event is t = 0 and keeps the shift as the time origin (pose files given to convert are
read in the recording's Unix-epoch clock, in seconds). The sensor size comes from the stream's
metadata. aedat4 files carry no intrinsics; IMU, frame and pose streams are not read.
"""

from __future__ import annotations

import importlib
import multiprocessing
import sys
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
        raise MissingDependencyError(
            "reading aedat4 needs dv-processing: pip install 'fastev[aedat]' (or pip install dv-processing)"
        ) from None


STALL_S = 30.0  # seconds without a decoded batch after which the decoder counts as stuck


def _reason(err: Exception) -> str:
    """dv-processing's message without the native stack trace it appends (whose last line said
    nothing, e.g. ``26# _start in .../python3.11``)."""
    head = str(err).split("Stacktrace:")[0].strip().splitlines()
    return head[-1].strip() if head else type(err).__name__


def _decode(path: str, conn) -> None:
    """In a child process: decode the recording batch by batch, each sent over ``conn`` as it comes:
    ("meta", resolution or None, camera name), ("batch", structured array) ..., then ("done",), or
    ("no_events", stream names) / ("error", reason)."""
    try:
        rec = importlib.import_module("dv_processing").io.MonoCameraRecording(path)
        if not rec.isEventStreamAvailable():
            conn.send(("no_events", list(rec.getStreamNames())))
            return
        res = rec.getEventResolution()
        conn.send(("meta", None if res is None else (int(res[0]), int(res[1])), str(rec.getCameraName())))
        while rec.isRunning():
            batch = rec.getNextEventBatch()
            if batch is None:
                break
            if len(batch):
                conn.send(("batch", batch.numpy()))
        conn.send(("done",))
    except RuntimeError as e:
        conn.send(("error", _reason(e)))
    finally:
        conn.close()


def _read_batches(path: Path) -> tuple[tuple[int, int] | None, str, list[np.ndarray]]:
    """(recorded resolution, camera name, event batches) of the recording, decoded in a child process:
    dv-processing can loop for ever inside one call on a corrupt packet (a native call that no signal
    interrupts), so a decoder that sends nothing for ``STALL_S`` seconds is stopped and the file
    reported as corrupt, instead of hanging the command."""
    ctx = multiprocessing.get_context("fork" if sys.platform == "linux" else "spawn")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_decode, args=(str(path), send), daemon=True)
    proc.start()
    send.close()
    resolution, camera, batches, n = None, "", [], 0
    expected = "a readable aedat4 recording (truncated or corrupt?)"
    try:
        while True:
            if not recv.poll(STALL_S):
                raise InputError(
                    path,
                    "file",
                    expected,
                    f"the decoder made no progress for {STALL_S:g} s after {n:,} events (a corrupt packet?)",
                )
            try:
                msg = recv.recv()
            except EOFError:
                proc.join(5)
                raise InputError(
                    path, "file", expected, f"the decoder ended without a result (exit code {proc.exitcode})"
                ) from None
            if msg[0] == "done":
                return resolution, camera, batches
            if msg[0] == "batch":
                batches.append(msg[1])
                n += len(msg[1])
            elif msg[0] == "meta":
                resolution, camera = msg[1], msg[2]
            elif msg[0] == "no_events":
                raise InputError(path, "events", "an event stream in the recording", f"streams {msg[1]}")
            else:
                raise InputError(path, "file", expected, msg[1])
    finally:
        recv.close()
        if proc.is_alive():
            proc.kill()
        proc.join()


def read(path: Path, opts: ReadOptions) -> Recording:
    _dv()  # a missing package is said here, before any child process
    if not path.is_file():
        raise InputError(path, "file", "an existing aedat4 recording", "no such file")
    resolution, camera_name, batches = _read_batches(path)
    width, height = sensor_size(opts, path, resolution)
    a = (
        np.concatenate(batches)
        if batches
        else np.zeros(0, dtype=[("timestamp", "<i8"), ("x", "<i2"), ("y", "<i2"), ("polarity", "i1")])
    )
    ts = a["timestamp"]
    clock = Clock(scale=1e-6, origin=int(ts[0]) if len(ts) else 0, unit="us")
    events = EventStream.from_arrays(
        a["x"],
        a["y"],
        clock.seconds(ts),
        a["polarity"].astype(np.int8),
        width=width,
        height=height,
        source=str(path),
        polarity="binary",
        sort=opts.sort,
    )
    return Recording(
        events=events,
        time_origin_s=clock.origin_s,
        name=path.stem,
        extra={"time_unit": "us", "camera_model": str(camera_name)},
    )
