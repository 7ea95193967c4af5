"""The events of the prior's windows on the compute device: uploaded once, gathered for many windows at once.

Every window's events are a run of the time-sorted stream (``event_ranges``), so the events of a set of
windows are one index array built on the device (a repeat of each run's start plus a count), and their
positions, times relative to each window (``cmax.EventBatch``) and per-pixel counts are gathered with it: no
loop over windows and no copy of the events per window.
"""

from __future__ import annotations

import numpy as np
import torch

from ..scene.events import EventStream
from .cmax import T_REF, EventBatch

__all__ = ["WindowEvents", "event_ranges", "subpixel_jitter"]


def event_ranges(
    events: EventStream,
    t0: np.ndarray,  # [W] float64 window starts, seconds
    t1: np.ndarray,  # [W] float64 window ends, seconds
) -> np.ndarray:  # [W, 2] int64
    """(first, end) indices of each window's events [t0, t1) in the time-sorted stream (as
    ``EventStream.index_range``, every window at once)."""
    i0 = np.searchsorted(events.t, np.asarray(t0, dtype=np.float64), side="left")
    i1 = np.searchsorted(events.t, np.asarray(t1, dtype=np.float64), side="left")
    return np.stack([i0, np.maximum(i0, i1)], axis=1).astype(np.int64).reshape(len(i0), 2)


def subpixel_jitter(idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A fixed offset in [-0.5, 0.5) px per event (R2 low-discrepancy sequence of its index ``idx`` [N]).

    Events are known to a pixel only. Voting them at the exact pixel centres would favour the
    warp at rest (an unwarped event hits one pixel, a warped one splits over four); spreading them
    over their pixel removes that bias. The offset depends on the event only, not on the batching.
    """
    jx = np.mod(0.5 + idx * 0.7548776662466927, 1.0) - 0.5
    jy = np.mod(0.5 + idx * 0.5698402909980532, 1.0) - 0.5
    return jx.astype(np.float32), jy.astype(np.float32)


class WindowEvents:
    """A stream's events on ``device`` for the prior: jittered positions, times, polarities and pixels.

    xs, ys: [N] float32 pixel position plus ``subpixel_jitter``; t: [N] float64 seconds; positive: [N] bool
    polarity > 0; pixel: [N] int64 row-major pixel index.
    """

    def __init__(self, events: EventStream, device: torch.device):
        self.height, self.width, self.device = events.height, events.width, torch.device(device)
        jx, jy = subpixel_jitter(np.arange(len(events)))

        def put(a: np.ndarray) -> torch.Tensor:
            return torch.from_numpy(np.ascontiguousarray(a)).to(self.device)

        self.xs, self.ys = put(events.x + jx), put(events.y + jy)
        self.t = put(events.t)
        self.positive = put(events.p > 0)
        self.pixel = put(events.y.astype(np.int64) * events.width + events.x)

    def gather(
        self,
        t0: np.ndarray,  # [B] float64 window starts, seconds
        t1: np.ndarray,  # [B] float64 window ends, seconds
        ranges: np.ndarray,  # [B, 2] int64 each window's run of events (event_ranges)
        by_polarity: bool = False,
    ) -> tuple[EventBatch, torch.Tensor, np.ndarray]:
        """The events of B windows as one EventBatch (grouped by window, in time order), their per-pixel
        counts ([B, H, Wd] int64, on the device) and the batch's offsets on the host ([B + 1] int64).
        ``by_polarity``: inside each window the negative events first (stable), with ``positive`` set,
        for the split-polarity objective. One copy to the device, of the windows' runs and times."""
        starts, lengths = ranges[:, 0], ranges[:, 1] - ranges[:, 0]
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        b, total = len(lengths), int(offsets[-1])
        # one upload of everything per window (integers below 2^53 are exact in float64)
        per_window = torch.from_numpy(
            np.concatenate([starts - offsets[:-1], lengths, offsets, t0, t1 - t0]).astype(np.float64)
        ).to(self.device)
        shift, count = per_window[:b].long(), per_window[b : 2 * b].long()
        dev_offsets = per_window[2 * b : 3 * b + 1].long()
        w_t0, w_dur = per_window[3 * b + 1 : 4 * b + 1], per_window[4 * b + 1 :]
        window = torch.arange(b, device=self.device)
        wid = torch.repeat_interleave(window, count, output_size=total)  # [N] int64
        idx = torch.repeat_interleave(shift, count, output_size=total) + torch.arange(total, device=self.device)
        if by_polarity:  # (window, polarity) ids stay sorted, so the CPU launches still split at their bounds
            idx = idx[torch.sort(wid * 2 + self.positive[idx].long(), stable=True).indices]
        tau = ((self.t[idx] - w_t0[wid]) / w_dur[wid] - T_REF).to(torch.float32)
        hw = self.height * self.width
        counts = torch.bincount(wid * hw + self.pixel[idx], minlength=b * hw).view(b, self.height, self.width)
        batch = EventBatch(
            xs=self.xs[idx],
            ys=self.ys[idx],
            tau=tau,
            window_ids=wid.to(torch.int32),
            offsets=dev_offsets,
            height=self.height,
            width=self.width,
            positive=self.positive[idx] if by_polarity else None,
        )
        return batch, counts, offsets
