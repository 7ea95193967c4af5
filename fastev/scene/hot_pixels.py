"""Hot pixels: sensor pixels that fire far more often than their neighbours, whatever the scene does.

Real event cameras (DAVIS, DVXplorer, Prophesee) have a few such pixels; in the DVXplorer recording
shipped with the tonic project's tests 56 of 76,800 pixels hold 8.5 % of the events and 78 % of the sum of
squared per-pixel counts, which is what the contrast of an image of events measures. Their events
follow no motion, so they dilute the motion prior's contrast and give the event loss a blinking
target that no radiance field can explain.

A pixel is hot when, over the whole stream, its event count is at least ``factor`` times the median
count of the active pixels and more than ``factor`` times (the mean count of its 8 neighbours + 1).
An edge of the scene sweeps over neighbouring pixels alike, so it never passes the second test.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .events import EventStream

__all__ = ["HotPixels", "find_hot_pixels", "drop_hot_pixels", "hot_pixel_warning", "DEFAULT_FACTOR", "WARN_SHARE"]

#: a pixel is hot at this many times the median active pixel's count and its neighbours' mean count
DEFAULT_FACTOR = 10.0
#: ``fastev priors`` and ``fastev train`` warn when hot pixels hold at least this share of a scene's events
WARN_SHARE = 0.01


@dataclass(frozen=True)
class HotPixels:
    """The hot pixels of a stream: rows ``y`` [K] and columns ``x`` [K] (pixels), their event counts
    ``counts`` [K] (worst first), and the stream's total event count ``total``."""

    y: np.ndarray
    x: np.ndarray
    counts: np.ndarray
    total: int
    factor: float

    def __len__(self) -> int:
        return len(self.counts)

    @property
    def event_share(self) -> float:
        """Fraction of the stream's events that fall on hot pixels (0 for an empty stream)."""
        return float(self.counts.sum()) / self.total if self.total else 0.0

    def mask(self, height: int, width: int) -> np.ndarray:
        """[height, width] bool, True on the hot pixels."""
        out = np.zeros((height, width), dtype=bool)
        out[self.y, self.x] = True
        return out

    def to_dict(self) -> dict:
        """Plain types for scene.yaml / JSON: the rule, how many, their share, the worst ten."""
        return {
            "factor": self.factor,
            "pixels": len(self),
            "events": int(self.counts.sum()),
            "event_share": round(self.event_share, 6),
            "worst": [[int(x), int(y), int(c)] for x, y, c in zip(self.x[:10], self.y[:10], self.counts[:10])],
        }


def _neighbour_mean(counts: np.ndarray) -> np.ndarray:  # counts: [H, W] -> [H, W] float64
    """Mean count of each pixel's 8 neighbours (those inside the image: 3 at a corner, 5 on a side)."""
    c = counts.astype(np.float64)
    pad = np.pad(c, 1)
    ones = np.pad(np.ones_like(c), 1)
    h, w = c.shape
    total = np.zeros_like(c)
    n = np.zeros_like(c)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy == 0 and dx == 0:
                continue
            total += pad[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
            n += ones[1 + dy : 1 + dy + h, 1 + dx : 1 + dx + w]
    return total / np.maximum(n, 1.0)


def find_hot_pixels(events: EventStream, factor: float = DEFAULT_FACTOR) -> HotPixels:
    """The hot pixels of the whole stream under the rule of the module docstring (``factor`` > 1)."""
    if not (np.isfinite(factor) and factor > 1.0):
        raise ValueError(f"hot-pixel factor must be a number > 1, got {factor!r}")
    counts = events.counts()
    active = counts[counts > 0]
    if active.size == 0:
        empty = np.zeros(0, dtype=np.int64)
        return HotPixels(empty, empty, empty, len(events), float(factor))
    floor = factor * float(np.median(active))
    hot = (counts >= floor) & (counts > factor * (_neighbour_mean(counts) + 1.0))
    ys, xs = np.nonzero(hot)
    c = counts[ys, xs].astype(np.int64)
    order = np.argsort(-c, kind="stable")
    return HotPixels(ys[order].astype(np.int64), xs[order].astype(np.int64), c[order], len(events), float(factor))


def drop_hot_pixels(events: EventStream, hot: HotPixels) -> EventStream:
    """The stream without the events of the pixels in ``hot`` (order and everything else kept)."""
    if len(hot) == 0:
        return events
    keep = ~hot.mask(events.height, events.width)[events.y.astype(np.int64), events.x.astype(np.int64)]
    return EventStream(
        x=events.x[keep],
        y=events.y[keep],
        t=events.t[keep],
        p=events.p[keep],
        width=events.width,
        height=events.height,
        source=events.source,
    )


def hot_pixel_warning(events: EventStream, scene: str) -> str | None:
    """A one-line warning naming ``scene`` when its hot pixels hold >= WARN_SHARE of the events, else None."""
    hot = find_hot_pixels(events)
    if len(hot) == 0 or hot.event_share < WARN_SHARE:
        return None
    return (
        f"warning: {scene}: {len(hot):,} hot pixels hold {100 * hot.event_share:.1f} % of the events "
        "(they follow no motion); `fastev convert SRC DST --drop-hot-pixels` writes a scene without them"
    )
