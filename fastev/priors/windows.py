"""Training windows: the event-loss windows of EventNeRF, shared by the priors and the trainer.

A window ends at a pose frame ``i`` (the "end view") and starts ``L_i`` frames earlier, with
``L_i`` drawn once per end view, uniformly from [min_frames, max_frames] (EventNeRF: U[1, 50]
synthetic, U[1, 100] real), from a seeded generator so that the priors and the trainer agree.
End views are every frame after the first (``end_frames`` all) or, as EventNeRF's loader takes
them, the frames from 1 + max_frames on (``after_max``); a frame's window is the same either way.
The events of window w are those with ``t0[w] <= t < t1[w]``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from ..errors import InputError

__all__ = ["Windows", "make_windows", "END_FRAMES"]

END_FRAMES = ("all", "after_max")


@dataclass(frozen=True)
class Windows:
    """W windows over a trajectory's frames.

    start_frames, end_frames: [W] int64 indices into the frame times (start < end)
    t0, t1: [W] float64 seconds (frame_times[start], frame_times[end])
    """

    start_frames: np.ndarray
    end_frames: np.ndarray
    t0: np.ndarray
    t1: np.ndarray
    max_frames: int
    seed: int

    def __post_init__(self) -> None:
        n = len(np.asarray(self.t0))
        for name in ("start_frames", "end_frames", "t0", "t1"):
            a = np.asarray(getattr(self, name))
            if a.ndim != 1 or len(a) != n:
                raise InputError("windows", name, f"a 1-D array of length {n} (as t0)", f"shape {a.shape}")
        t0, t1 = np.asarray(self.t0, dtype=np.float64), np.asarray(self.t1, dtype=np.float64)
        bad = ~(np.isfinite(t0) & np.isfinite(t1) & (t1 > t0))
        if bad.any():
            w = int(np.flatnonzero(bad)[0])
            raise InputError(
                "windows",
                "t0, t1",
                "finite times with t1 > t0 for every window",
                f"window {w}: t0 = {float(t0[w])!r}, t1 = {float(t1[w])!r}",
            )

    def __len__(self) -> int:
        return len(self.end_frames)

    def take(self, idx: np.ndarray) -> "Windows":
        """The windows at ``idx`` ([K] int indices), in that order."""
        idx = np.asarray(idx, dtype=np.int64)
        return Windows(
            self.start_frames[idx], self.end_frames[idx], self.t0[idx], self.t1[idx], self.max_frames, self.seed
        )

    def key(self) -> str:
        """A short hash of the window definition, for cache keys."""
        h = hashlib.sha1()
        for a in (self.start_frames, self.end_frames, self.t0, self.t1):
            h.update(np.ascontiguousarray(a).tobytes())
        return h.hexdigest()[:16]


def make_windows(
    frame_times: np.ndarray, max_frames: int, seed: int = 0, min_frames: int = 1, end_frames: str = "all"
) -> Windows:
    """Windows ending at every frame but the first (``end_frames`` all), or at every frame from
    1 + max_frames on (after_max, EventNeRF's: none starts before frame 1).

    frame_times: [F] float64 seconds, increasing. ``max_frames`` >= ``min_frames`` >= 1.
    A window that would start before frame 0 is clipped to start at frame 0.

    >>> w = make_windows(np.linspace(0, 1, 5), max_frames=2, seed=0)
    >>> w.end_frames.tolist(), bool(np.all(w.end_frames - w.start_frames >= 1))
    ([1, 2, 3, 4], True)
    """
    frame_times = np.asarray(frame_times, dtype=np.float64)
    if frame_times.ndim != 1 or len(frame_times) < 2:
        raise InputError("trajectory", "timestamps", "at least two frame times")
    if np.any(np.diff(frame_times) <= 0):
        raise InputError("trajectory", "timestamps", "strictly increasing frame times")
    if not 1 <= min_frames <= max_frames:
        raise InputError("config", "window.max_frames", f"an integer >= min_frames ({min_frames})", str(max_frames))
    if end_frames not in END_FRAMES:
        raise InputError("config", "train.window.end_frames", " or ".join(END_FRAMES), repr(end_frames))
    rng = np.random.default_rng(seed)
    n = len(frame_times)
    lengths = rng.integers(min_frames, max_frames + 1, size=n)  # one per frame: its window whichever frames end one
    first = 1 if end_frames == "all" else 1 + max_frames
    if first >= n:
        raise InputError(
            "config",
            "train.window.end_frames",
            f"all on a trajectory of at most 1 + max_frames ({1 + max_frames}) frames (after_max leaves no window)",
            f"{end_frames!r} on {n} frames",
        )
    end = np.arange(first, n, dtype=np.int64)
    start = np.maximum(0, end - lengths[end]).astype(np.int64)
    return Windows(
        start_frames=start,
        end_frames=end,
        t0=frame_times[start],
        t1=frame_times[end],
        max_frames=int(max_frames),
        seed=int(seed),
    )
