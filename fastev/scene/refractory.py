"""Where a pixel's refractory period may have hidden crossings.

After an event a real sensor's pixel is blind for its refractory period: crossings in that time
are lost, and its reference level moves on, so the window's sum C * sum(p) under-counts the change
for good (v2e, Robust e-NeRF; fastev's simulator: ``simulate.events.refractory``). A pixel only
loses crossings while it fires at its top rate, so two events of one pixel closer than
``slack * refractory_s`` mark the time between them as rate-limited: a window that holds either of
them may have lost crossings, and its sum is then a lower bound of the change's magnitude, not its
value (``fastev.losses.event_loss``'s ``lower_bound``).
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from .events import EventStream

__all__ = ["rate_limited_events", "pixel_gap_facts", "recorded_refractory", "scene_refractory_s"]


def _successive_pairs(events: EventStream) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(earlier [M] int64, later [M] int64, gap [M] float64 s): the indices of every two successive
    events of one pixel (either polarity) and the time between them. O(N log N), one sort."""
    idx = events.y.astype(np.int64) * events.width + events.x.astype(np.int64)
    order = np.lexsort((events.t, idx))  # by pixel, then time
    same = idx[order][1:] == idx[order][:-1]
    gap = np.diff(events.t[order])[same]
    return order[:-1][same], order[1:][same], gap


def rate_limited_events(events: EventStream, refractory_s: float, slack: float) -> np.ndarray:
    """[N] bool: events with another event of the same pixel (either polarity) less than
    ``slack * refractory_s`` seconds before or after them."""
    if not refractory_s > 0 or not slack >= 1:
        raise ValueError(f"refractory_s must be > 0 and slack >= 1, got {refractory_s}, {slack}")
    out = np.zeros(len(events), bool)
    if len(events) < 2:
        return out
    earlier, later, gap = _successive_pairs(events)
    close = gap < slack * refractory_s
    out[earlier[close]] = True
    out[later[close]] = True
    return out


def pixel_gap_facts(events: EventStream) -> dict | None:
    """The shortest times between two successive events of one pixel (seconds): the minimum and the
    0.1 % quantile, which a refractory period (or a sensor's readout period) puts a floor under;
    None with no pixel firing twice."""
    if len(events) < 2:
        return None
    gap = _successive_pairs(events)[2]
    if not len(gap):
        return None
    return {"pairs": int(len(gap)), "min_s": float(gap.min()), "q0001_s": float(np.quantile(gap, 0.001))}


def recorded_refractory(meta_extra: dict) -> tuple[object, str]:
    """(value, field) of the refractory period a scene records, unchecked: ``extra.refractory_period_s``
    of a converted recording, else ``extra.generator.refractory`` of a simulated one (value None: none)."""
    gen = meta_extra.get("generator")
    if meta_extra.get("refractory_period_s") is None and isinstance(gen, dict):
        return gen.get("refractory"), "extra.generator.refractory"
    return meta_extra.get("refractory_period_s"), "extra.refractory_period_s"


def scene_refractory_s(setting, meta_extra: dict, where: str) -> float | None:
    """The refractory period (seconds) that ``train.event.refractory_s`` asks for (a setting that
    ``check_train_config`` accepted): None (off), a number, or ``scene``: the one the scene records
    (:func:`recorded_refractory`; an error when it has none; None when it is 0)."""
    if setting != "scene":
        return None if setting is None else float(setting)
    value, field = recorded_refractory(meta_extra)
    if value is None:
        raise InputError(
            where,
            "extra.refractory_period_s",
            "a refractory period in seconds for train.event.refractory_s=scene (the scene "
            "records none: give the period as a number instead)",
        )
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
        raise InputError(where, field, "a refractory period in seconds (>= 0)", repr(value))
    return float(value) if value > 0 else None  # a simulation without one: nothing was lost
