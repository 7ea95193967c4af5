"""What every reader returns, the options readers share, time units, and atomic folder output."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...errors import InputError, MissingDependencyError
from ...io_utils import atomic_folder
from ..camera import PinholeCamera
from ..events import EventStream
from ..scene import GroundTruth
from ..trajectory import Trajectory

__all__ = [
    "Recording",
    "ReadOptions",
    "Clock",
    "MissingDependencyError",
    "TIME_UNITS",
    "NOMINAL_FOV_X_DEG",
    "nominal_camera",
    "resolve_clock",
    "sensor_size",
    "polarity_mode",
    "read_events",
    "atomic_folder",
]

#: seconds per tick of each accepted time unit
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}

#: Horizontal field of view (degrees) of the nominal pinhole camera that stands in when a recording
#: carries no intrinsics (aedat4, DSEC h5, PAEv3d h5, plain npz without --intrinsics). Scenes that use it
#: are marked ``extra.intrinsics: nominal`` and ``fastev inspect`` says so.
NOMINAL_FOV_X_DEG = 60.0


@dataclass
class ReadOptions:
    """Options that readers understand (each reader uses those that apply to its format).

    Attributes:
        width, height: sensor size in pixels, for formats that do not record it (None: the format's
            rule); both or neither.
        time_unit: unit of raw timestamps, one of TIME_UNITS or "auto" (see ``resolve_clock``); formats
            whose unit is fixed by their specification (aedat4, DSEC, Robust e-NeRF) ignore "auto".
        dataset: name of the HDF5 dataset holding events (PAEv3d h5), None to look for it.
        sort: stably sort events by time instead of refusing unsorted input.

    Raises:
        InputError: for an unknown time unit, only one of width and height, or a size <= 0.
    """

    width: int | None = None
    height: int | None = None
    time_unit: str = "auto"
    dataset: str | None = None
    sort: bool = False

    def __post_init__(self) -> None:
        if self.time_unit != "auto" and self.time_unit not in TIME_UNITS:
            raise InputError("options", "time_unit", f"'auto' or one of {sorted(TIME_UNITS)}", repr(self.time_unit))
        if (self.width is None) != (self.height is None):
            raise InputError(
                "options",
                "width/height",
                "both width and height, or neither",
                f"width={self.width}, height={self.height}",
            )
        for name in ("width", "height"):
            v = getattr(self, name)
            if v is not None and int(v) <= 0:
                raise InputError("options", name, "a positive number of pixels", str(v))


@dataclass
class Recording:
    """What a reader found, in fastev's units (pixels, seconds, camera-to-world with OpenCV axes).

    Attributes:
        events: the events, time-sorted and validated.
        camera: None when the format carries no intrinsics (convert then needs --intrinsics or uses
            a nominal camera).
        trajectory: None for an events-only recording.
        gt: ground-truth views if the format carries them, else None.
        time_origin_s: the time, in the source's own clock (seconds), that the events' t = 0 stands for
            (non-zero when integer timestamps were shifted to start at the first event, or a format has
            an offset such as DSEC's t_offset); pose files given to convert are read in the source's
            clock and shifted by it.
        contrast_threshold: C of the sensor if the format records it, else None.
        color: "mono" or "bayer_rggb".
        name: the recording's name ("" if it has none).
        aabb: the scene bounds if the format records them (metres), else None (SceneMeta's default).
        extra: facts the format records beyond these (``"format"``: its name), kept in scene.yaml.
    """

    events: EventStream
    camera: PinholeCamera | None = None
    trajectory: Trajectory | None = None
    gt: GroundTruth | None = None
    time_origin_s: float = 0.0
    contrast_threshold: float | None = None
    color: str = "mono"
    name: str = ""
    aabb: tuple[float, ...] | None = None
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Clock:
    """Maps raw timestamps to fastev seconds: ``(raw - origin) * scale``, exact for integer clocks.

    scale: seconds per raw tick; origin: raw value that becomes t = 0 (int for integer clocks).
    """

    scale: float
    origin: int | float = 0
    unit: str = "s"

    def seconds(self, raw: np.ndarray) -> np.ndarray:
        """[N] raw timestamps -> [N] float64 seconds since the origin."""
        raw = np.asarray(raw)
        if raw.dtype.kind in "iu":
            return (raw.astype(np.int64) - np.int64(self.origin)).astype(np.float64) * self.scale
        return (raw.astype(np.float64) - float(self.origin)) * self.scale

    @property
    def origin_s(self) -> float:
        """The origin in the source's clock, in seconds."""
        return float(self.origin) * self.scale


def resolve_clock(raw_t: np.ndarray, unit: str, where: str | Path, field_name: str = "t") -> Clock:
    """Choose how to turn the raw timestamps ``raw_t`` [N] into seconds.

    ``unit`` "auto" applies fastev's rule: whole-number timestamps (integer dtype, or floats with no
    fractional part) are microseconds, the native clock of DAVIS, DVXplorer and Prophesee sensors;
    timestamps with fractional parts are seconds. Nanosecond clocks need an explicit "ns".
    Whole-number clocks are shifted so that the first event is t = 0 (exactly, in integer
    arithmetic); the shift is kept as the recording's time origin. Fractional clocks are kept as
    they are.
    """
    raw_t = np.asarray(raw_t)
    if raw_t.ndim != 1:
        raise InputError(where, field_name, "a 1-D array of timestamps", f"shape {raw_t.shape}")
    if raw_t.dtype.kind not in "iuf" and len(raw_t):
        raise InputError(where, field_name, "numeric timestamps", f"dtype {raw_t.dtype}")
    if len(raw_t) and raw_t.dtype.kind == "f" and not np.all(np.isfinite(raw_t)):
        bad = int(np.flatnonzero(~np.isfinite(raw_t))[0])
        raise InputError(where, field_name, "finite timestamps", f"{field_name}[{bad}] = {raw_t[bad]}")
    integral = raw_t.dtype.kind in "iu" or bool(len(raw_t) and np.all(raw_t == np.round(raw_t)))
    if unit == "auto":
        unit = "us" if integral and len(raw_t) > 1 else "s"
    scale = TIME_UNITS[unit]
    if integral and len(raw_t):
        return Clock(scale=scale, origin=int(raw_t[0]), unit=unit)
    return Clock(scale=scale, origin=0, unit=unit)


def sensor_size(
    opts: ReadOptions, where: str | Path, recorded: tuple[int, int] | None = None, rule: str = ""
) -> tuple[int, int]:
    """(width, height): the options' if given, else the size the file records, else an error.

    ``rule`` says in words what the format's fallback is (for the error message).
    """
    if opts.width is not None:
        return int(opts.width), int(opts.height)
    if recorded is not None:
        return int(recorded[0]), int(recorded[1])
    raise InputError(
        where,
        "sensor size",
        "--width W --height H (this recording does not say its sensor size" + (f"; {rule}" if rule else "") + ")",
    )


def polarity_mode(p: np.ndarray, where: str | Path, field_name: str = "p") -> str:
    """ "signed" if p holds -1, "binary" if it holds 0 (and no -1); all-ones counts as signed.

    Values other than -1, 0, +1 (and both -1 and 0 together) are an error.
    """
    p = np.asarray(p)
    if p.dtype == bool:
        return "binary"
    vals = np.unique(p)
    if not np.all(np.isin(vals, (-1, 0, 1))) or (np.any(vals == -1) and np.any(vals == 0)):
        raise InputError(where, field_name, "polarities in {0, 1} or in {-1, +1}", f"values {vals[:6].tolist()}")
    return "binary" if np.any(vals == 0) else "signed"


def read_events(
    x: np.ndarray,  # [N] columns
    y: np.ndarray,  # [N] rows
    t: np.ndarray,  # [N] seconds
    p: np.ndarray,  # [N] polarities as the file holds them ({-1, +1}, {0, 1} or bool)
    width: int,
    height: int,
    where: str | Path,
    opts: ReadOptions,
    field_name: str = "p",
    source: str | None = None,
) -> EventStream:
    """A reader's events: its arrays as an EventStream, the polarity convention read from ``p``.

    Args:
        x, y, t, p: the events' arrays (t already in seconds).
        width, height: the sensor size, pixels.
        where: the file the events came from (named by errors, and the stream's source by default).
        opts: the read options (``sort``: sort unsorted events instead of refusing them).
        field_name: the polarity array's name in that file, for the error.
        source: the stream's source, when it is not ``where``.

    Returns:
        The EventStream.

    Raises:
        InputError: polarities outside {0, 1} / {-1, +1}, or any check of ``EventStream.from_arrays``.
    """
    return EventStream.from_arrays(
        x,
        y,
        t,
        p,
        width=width,
        height=height,
        source=source or str(where),
        polarity=polarity_mode(p, where, field_name),
        sort=opts.sort,
    )


def nominal_camera(width: int, height: int) -> PinholeCamera:
    """The stand-in camera for recordings without intrinsics (see NOMINAL_FOV_X_DEG)."""
    return PinholeCamera.from_fov(width, height, NOMINAL_FOV_X_DEG)
