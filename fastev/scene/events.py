"""The event stream: what an event camera records.

An event (x, y, t, p) says that at pixel column ``x``, row ``y`` (pixels, origin top-left), at time
``t`` (seconds, float64), the log brightness moved by one contrast threshold up (p = +1) or down
(p = -1) since that pixel's last event.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import InputError

__all__ = ["EventStream"]

_SORTED = "timestamps sorted in time"


@dataclass(frozen=True, eq=False)
class EventStream:
    """A validated, time-sorted event stream of one sensor.

    Arrays (all of length N) as below: :meth:`from_arrays` builds a stream from array-likes (it converts
    them); the constructor takes numpy arrays of these kinds and validates them.

    Attributes:
        x: [N] int16 column, 0 <= x < width.
        y: [N] int16 row, 0 <= y < height.
        t: [N] float64 seconds, non-decreasing.
        p: [N] int8 polarity, +1 or -1.
        width: sensor columns, pixels.
        height: sensor rows, pixels.
        source: names where the events came from (a file path), used in error messages.

    Raises:
        InputError: naming ``source`` and the field, for the first array or size that is not as above.

    >>> ev = EventStream.from_arrays([1, 2], [0, 1], [0.0, 0.5], [1, -1], width=4, height=3)
    >>> ev.accumulate().tolist()
    [[0, 1, 0, 0], [0, 0, -1, 0], [0, 0, 0, 0]]
    """

    x: np.ndarray
    y: np.ndarray
    t: np.ndarray
    p: np.ndarray
    width: int
    height: int
    source: str = field(default="<memory>")

    # ---------------------------------------------------------------- construction
    @classmethod
    def from_arrays(
        cls,
        x,
        y,
        t,
        p,
        *,
        width: int,
        height: int,
        source: str = "<memory>",
        polarity: str = "signed",
        sort: bool = False,
    ) -> "EventStream":
        """Build and validate a stream from array-likes.

        Args:
            x: [N] pixel columns (integers).
            y: [N] pixel rows (integers).
            t: [N] timestamps, seconds.
            p: [N] polarities, as ``polarity`` says.
            width: sensor columns, pixels.
            height: sensor rows, pixels.
            source: where the events came from (a file path), named in errors.
            polarity: "signed" expects p in {-1, +1}; "binary" expects p in {0, 1} (0 -> -1).
            sort: stably sort by time first (for formats that do not guarantee order); otherwise
                unsorted times are an error.

        Returns:
            The validated EventStream (x, y int16, t float64, p int8).

        Raises:
            InputError: naming ``source`` and the field, for arrays of unequal length, values out of
                range, or unsorted times without ``sort``.
        """
        x = np.asarray(x)
        y = np.asarray(y)
        t = np.asarray(t)
        p = np.asarray(p)
        n = len(t)
        for name, a in (("x", x), ("y", y), ("p", p)):
            if a.ndim != 1 or len(a) != n:
                raise InputError(source, name, f"a 1-D array of length {n} (as t)", f"shape {a.shape}")
        if t.ndim != 1:
            raise InputError(source, "t", "a 1-D array", f"shape {t.shape}")
        if polarity == "binary":
            if n and not np.all((p == 0) | (p == 1)):
                raise InputError(source, "p", "polarity in {0, 1}", f"values {np.unique(p)[:5].tolist()}")
            p = np.where(p > 0, 1, -1)
        elif polarity != "signed":
            raise ValueError(f"polarity must be 'signed' or 'binary', got {polarity!r}")
        if sort and n:
            order = np.argsort(t, kind="stable")
            x, y, t, p = x[order], y[order], t[order], p[order]
        try:
            return cls(
                x=_as_int(x, source, "x"),
                y=_as_int(y, source, "y"),
                t=_as_time(t, source),
                p=_as_pol(p, source),
                width=_size(width, source, "width"),
                height=_size(height, source, "height"),
                source=source,
            )
        except InputError as e:
            if e.field != "t" or e.expected != _SORTED:
                raise
            raise InputError(
                source, "t", f"{_SORTED} (or sort=True to sort them: fastev convert --sort)", e.got
            ) from None

    def __post_init__(self) -> None:
        src = self.source
        want = {"x": "iu", "y": "iu", "t": "f", "p": "i"}  # from_arrays converts; a direct build must match
        for name, kinds in want.items():
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.ndim != 1 or a.dtype.kind not in kinds:
                raise InputError(
                    src,
                    name,
                    f"a 1-D numpy array of {'integers' if kinds != 'f' else 'float seconds'} "
                    "(EventStream.from_arrays converts array-likes)",
                    f"{type(a).__name__}" + (f" of {a.dtype}, shape {a.shape}" if isinstance(a, np.ndarray) else ""),
                )
        _size(self.width, src, "width")
        _size(self.height, src, "height")
        if self.width <= 0 or self.height <= 0:
            raise InputError(src, "sensor size", "positive width and height", f"{self.width} x {self.height}")
        n = len(self.t)
        for name in ("x", "y", "p"):
            if len(getattr(self, name)) != n:
                raise InputError(src, name, f"length {n} (as t)", f"length {len(getattr(self, name))}")
        if n == 0:
            return
        if not np.all(np.isfinite(self.t)):
            bad = int(np.flatnonzero(~np.isfinite(self.t))[0])
            raise InputError(src, "t", "finite timestamps", f"t[{bad}] = {self.t[bad]}")
        dt = np.diff(self.t)
        if np.any(dt < 0):
            bad = int(np.flatnonzero(dt < 0)[0]) + 1
            raise InputError(
                src, "t", _SORTED, f"t[{bad}] = {float(self.t[bad])!r} s < t[{bad - 1}] = {float(self.t[bad - 1])!r} s"
            )
        for name, lim in (("x", self.width), ("y", self.height)):
            a = getattr(self, name)
            out = (a < 0) | (a >= lim)
            if np.any(out):
                bad = int(np.flatnonzero(out)[0])
                raise InputError(
                    src,
                    name,
                    f"coordinates in [0, {lim}) for a {self.width} x {self.height} sensor",
                    f"{name}[{bad}] = {int(a[bad])}",
                )
        if not np.all((self.p == 1) | (self.p == -1)):
            bad = int(np.flatnonzero((self.p != 1) & (self.p != -1))[0])
            raise InputError(src, "p", "polarity +1 or -1", f"p[{bad}] = {int(self.p[bad])}")

    # ---------------------------------------------------------------- basic facts
    def __len__(self) -> int:
        return len(self.t)

    @property
    def t_start(self) -> float:
        """Time of the first event, seconds (0.0 for an empty stream)."""
        return float(self.t[0]) if len(self) else 0.0

    @property
    def t_end(self) -> float:
        """Time of the last event, seconds (0.0 for an empty stream)."""
        return float(self.t[-1]) if len(self) else 0.0

    @property
    def duration(self) -> float:
        """Seconds between the first and the last event."""
        return self.t_end - self.t_start

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of the sensor in pixels."""
        return (self.height, self.width)

    # ---------------------------------------------------------------- time windows
    def index_range(self, t0: float, t1: float) -> tuple[int, int]:
        """Indices [i0, i1) of the events with t0 <= t < t1 (binary search, O(log N)).

        Args:
            t0: start of the window, seconds (inclusive).
            t1: end of the window, seconds (exclusive).

        Returns:
            ``(i0, i1)`` with ``i0 <= i1`` (equal for an empty window).
        """
        i0 = int(np.searchsorted(self.t, t0, side="left"))
        i1 = int(np.searchsorted(self.t, t1, side="left"))
        return i0, max(i0, i1)

    def slice_time(self, t0: float, t1: float) -> "EventStream":
        """The events with t0 <= t < t1 (views, no copy; already validated).

        Args:
            t0: start of the window, seconds (inclusive).
            t1: end of the window, seconds (exclusive).

        Returns:
            An EventStream of the same sensor and source.
        """
        i0, i1 = self.index_range(t0, t1)
        return self.slice_index(i0, i1)

    def slice_index(self, i0: int, i1: int) -> "EventStream":
        """The events i0 to i1 - 1 (views, no copy; already validated, so not checked again).

        Args:
            i0: index of the first event kept.
            i1: one past the last event kept.

        Returns:
            An EventStream of the same sensor and source.
        """
        s = slice(i0, i1)
        out = object.__new__(EventStream)
        for name, val in (
            ("x", self.x[s]),
            ("y", self.y[s]),
            ("t", self.t[s]),
            ("p", self.p[s]),
            ("width", self.width),
            ("height", self.height),
            ("source", self.source),
        ):
            object.__setattr__(out, name, val)
        return out

    # ---------------------------------------------------------------- accumulation
    def accumulate(self, t0: float | None = None, t1: float | None = None, *, signed: bool = True) -> np.ndarray:
        """Per-pixel sum of polarities (``signed``) or event counts over [t0, t1).

        Args:
            t0: start of the window, seconds (inclusive); ``None`` bounds mean the whole stream.
            t1: end of the window, seconds (exclusive); None: up to the last event.
            signed: sum the polarities; False: count the events.

        Returns:
            [height, width] int32.
        """
        ev = (
            self
            if t0 is None and t1 is None
            else self.slice_time(self.t_start if t0 is None else t0, np.inf if t1 is None else t1)
        )
        idx = ev.y.astype(np.int64) * self.width + ev.x.astype(np.int64)
        w = ev.p.astype(np.int64) if signed else None
        flat = np.bincount(idx, weights=w, minlength=self.width * self.height)
        return flat.astype(np.int32).reshape(self.height, self.width)

    def counts(self, t0: float | None = None, t1: float | None = None) -> np.ndarray:
        """Number of events per pixel over [t0, t1).

        Args:
            t0: start of the window, seconds (inclusive); None: from the first event.
            t1: end of the window, seconds (exclusive); None: up to the last event.

        Returns:
            [height, width] int32 number of events per pixel over [t0, t1).
        """
        return self.accumulate(t0, t1, signed=False)

    def event_mask(self, t0: float | None = None, t1: float | None = None) -> np.ndarray:
        """Pixels whose net polarity over [t0, t1) is non-zero.

        Args:
            t0: start of the window, seconds (inclusive); None: from the first event.
            t1: end of the window, seconds (exclusive); None: up to the last event.

        Returns:
            [height, width] bool: pixels whose net polarity over [t0, t1) is non-zero.
        """
        return self.accumulate(t0, t1) != 0

    def cumulative_at(
        self,
        times: np.ndarray,
        weights: np.ndarray | None = None,  # [N] int weight of each event instead of its polarity
    ) -> np.ndarray:
        """Cumulative signed polarity sum of every pixel at each time (events with t < times[k]);
        with ``weights``, the cumulative sum of those instead (e.g. 0/1 flags: a count of flagged events).

        The accumulated polarity of a window [times[j], times[i]) is ``out[i] - out[j]``. One pass over
        the events, O(N + F * H * W).

        Args:
            times: [F] float64 seconds, non-decreasing.
            weights: [N] integer weight of each event instead of its polarity; None: the polarities.

        Returns:
            [F, height, width] int16 (int32 if a pixel would overflow int16).

        Raises:
            InputError: for ``times`` that are not a non-decreasing 1-D array.
        """
        times = np.asarray(times, dtype=np.float64)
        if times.ndim != 1 or np.any(np.diff(times) < 0):
            raise InputError(self.source, "times", "a non-decreasing 1-D array of seconds")
        bounds = np.searchsorted(self.t, times, side="left")
        hw = self.width * self.height
        idx = self.y.astype(np.int64) * self.width + self.x.astype(np.int64)
        pol = self.p.astype(np.int32) if weights is None else np.asarray(weights).astype(np.int32)
        if len(pol) != len(self.t):
            raise ValueError(f"weights: {len(pol)} values for {len(self.t)} events")
        running = np.zeros(hw, dtype=np.int32)
        out = np.empty((len(times), hw), dtype=np.int32)
        prev = 0
        for k, b in enumerate(bounds):
            if b > prev:
                running += np.bincount(idx[prev:b], weights=pol[prev:b], minlength=hw).astype(np.int32)
                prev = b
            out[k] = running
        if out.size and np.abs(out).max() < 32767:
            out = out.astype(np.int16)
        return out.reshape(len(times), self.height, self.width)

    def polarity_balance(self) -> float:
        """Fraction of positive events.

        Returns:
            The share of events with p = +1 (0.5 = balanced); NaN for an empty stream.
        """
        return float(np.mean(self.p > 0)) if len(self) else float("nan")


def _as_int(a: np.ndarray, src: str, name: str) -> np.ndarray:
    if a.dtype.kind == "f":
        if len(a) and (not np.all(np.isfinite(a)) or np.any(a != np.round(a))):
            raise InputError(src, name, "integer pixel coordinates", "non-integer values")
    elif a.dtype.kind not in "iu" and len(a):
        raise InputError(src, name, "integer pixel coordinates", f"dtype {a.dtype}")
    if len(a) and (a.min() < np.iinfo(np.int16).min or a.max() > np.iinfo(np.int16).max):
        raise InputError(src, name, "coordinates that fit int16", f"range [{a.min()}, {a.max()}]")
    return np.ascontiguousarray(a, dtype=np.int16)


def _as_time(t: np.ndarray, src: str) -> np.ndarray:
    if t.dtype.kind not in "fiu" and len(t):
        raise InputError(src, "t", "numeric timestamps (seconds)", f"dtype {t.dtype}")
    return np.ascontiguousarray(t, dtype=np.float64)


def _as_pol(p: np.ndarray, src: str) -> np.ndarray:
    if p.dtype.kind not in "fiub" and len(p):
        raise InputError(src, "p", "numeric polarity", f"dtype {p.dtype}")
    if p.dtype.kind == "f" and len(p) and not np.all(np.isin(p, (-1.0, 1.0))):
        bad = int(np.flatnonzero(~np.isin(p, (-1.0, 1.0)))[0])
        raise InputError(src, "p", "polarity +1 or -1", f"p[{bad}] = {float(p[bad])!r}")
    return np.ascontiguousarray(p, dtype=np.int8)


def _size(v, src: str, name: str) -> int:
    """A sensor size: an integer (or an integral float), never text or a fraction."""
    if (
        isinstance(v, (bool, np.bool_))
        or not isinstance(v, (int, np.integer, float, np.floating))
        or not float(v).is_integer()
    ):
        raise InputError(src, "sensor size", f"an integer {name} in pixels", repr(v))
    return int(v)
