"""The background-activity filter: drop events that no neighbouring pixel supports.

An edge of the scene sweeping over the sensor makes events at neighbouring pixels within a short
time of each other; shot noise and leak events are isolated (a pixel fires, none of its 8
neighbours did shortly before). An event is kept when one of its 8 neighbours fired at most
``dt`` seconds before it (Delbruck 2008's filter; the pixel's own earlier events do not count, so a
hot pixel does not support itself). At a noise rate r per pixel, about 1 - exp(-8 r dt) of the
noise events survive.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from .events import EventStream

__all__ = ["supported_events", "filter_background_activity"]

_NEIGHBOURS = [(dx, dy) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dx, dy) != (0, 0)]


def supported_events(events: EventStream, dt: float) -> np.ndarray:
    """[N] bool: events with an event of one of their 8 neighbours at most ``dt`` seconds (and not
    after them) before them, in the stream's order."""
    if not (np.isfinite(dt) and dt > 0):
        raise InputError("options", "noise filter dt", "a time window in seconds > 0", repr(dt))
    n = len(events)
    keep = np.zeros(n, dtype=bool)
    if n == 0:
        return keep
    W, H = events.width, events.height
    x, y = events.x.astype(np.int64), events.y.astype(np.int64)
    t = events.t - events.t[0]  # float64 s from the first event: the key stays exact
    span = float(t[-1]) + 1.0
    pix = y * W + x
    key = pix * span + t  # sorted by pixel, then time
    order = np.argsort(key, kind="stable")
    skey, spix, st = key[order], pix[order], t[order]
    for dx, dy in _NEIGHBOURS:
        nx, ny = x + dx, y + dy
        inside = (nx >= 0) & (nx < W) & (ny >= 0) & (ny < H)
        q = np.flatnonzero(inside & ~keep)
        if len(q) == 0:
            continue
        npix = ny[q] * W + nx[q]
        # the last event of the neighbour at or before t: the one before the insertion point
        pos = np.searchsorted(skey, npix * span + t[q], side="right") - 1
        ok = pos >= 0
        prev = np.clip(pos, 0, None)
        ok &= (spix[prev] == npix) & (t[q] - st[prev] <= dt)
        keep[q[ok]] = True
    return keep


def filter_background_activity(events: EventStream, dt: float) -> tuple[EventStream, int]:
    """The events ``supported_events`` keeps, as a stream (same order), and how many were dropped."""
    keep = supported_events(events, dt)
    kept = EventStream.from_arrays(
        events.x[keep],
        events.y[keep],
        events.t[keep],
        events.p[keep],
        width=events.width,
        height=events.height,
        source=f"{events.source} (background-activity filter, dt {dt:g} s)",
    )
    return kept, int(len(keep) - keep.sum())
