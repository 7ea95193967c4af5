"""Anchor windows: fit the motion once per stretch of time, and give every training window its share.

The trainer's windows (``windows.make_windows``: one per end frame, U[1, 50] frames long) overlap
heavily, and a short one holds too few events for a sharp contrast. With ``priors.anchor_frames``
= A > 0 the prior fits its motion model on *anchor* windows instead: A frames long, their centres
``anchor_stride`` frames apart, covering the training windows. Each anchor's parameters divided
by its duration are a velocity (the parameters of every model are linear in the motion: pixels
or a velocity matrix per window), taken as piecewise linear in time between the anchors' centres
(constant beyond the first and the last); a training window's parameters are that velocity's
integral over the window, so a window of 2 frames and one of 50 both get the motion of the time
they span. A window that no valid anchor overlaps gets no prior.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .windows import Windows

__all__ = ["Anchors", "anchor_windows", "frame_period", "params_from_anchors"]


@dataclass(frozen=True)
class Anchors:
    """The anchor windows of a set of training windows.

    windows: the anchors as Windows (their frame indices are counted in anchor strides: anchor j
        spans "frames" j .. j + 1; only t0, t1 [J] float64 seconds matter to the fit)
    centres: [J] float64 seconds, the middle of each anchor (increasing)
    """

    windows: Windows
    centres: np.ndarray

    def __len__(self) -> int:
        return len(self.centres)


def frame_period(windows: Windows) -> float:
    """Median seconds per frame of the windows ((t1 - t0) / frames); raises on no windows."""
    if len(windows) == 0:
        raise ValueError("no windows to take a frame period from")
    frames = np.maximum(windows.end_frames - windows.start_frames, 1)
    return float(np.median((windows.t1 - windows.t0) / frames))


def anchor_windows(windows: Windows, frames: int, stride: int) -> Anchors:
    """Anchors of ``frames`` frames (frame period: ``frame_period``), centres ``stride`` frames apart
    from the start of the training windows' span [min t0, max t1], the last one ending at its end
    (one anchor over the whole span if it is shorter); only those overlapping some training window
    are kept."""
    if frames < 1 or stride < 1:
        raise ValueError(f"anchor frames and stride must be >= 1, got {frames}, {stride}")
    period = frame_period(windows)
    lo, hi = float(windows.t0.min()), float(windows.t1.max())
    step = stride * period
    half = min(0.5 * frames * period, 0.5 * (hi - lo))
    first, last = lo + half, hi - half
    c = first + step * np.arange(int(np.floor((last - first) / step + 1e-9)) + 1)
    if last - c[-1] > 1e-6 * step:
        c = np.append(c, last)
    # clipped: (hi - half) + half can exceed hi by an ulp, and the anchors must stay inside the poses' span
    t0, t1 = np.clip(c - half, lo, hi), np.clip(c + half, lo, hi)
    near = _overlap(windows.t0, windows.t1, t0, t1).any(axis=0)
    t0, t1 = t0[near], t1[near]
    idx = np.arange(len(t0), dtype=np.int64)
    aw = Windows(start_frames=idx, end_frames=idx + 1, t0=t0, t1=t1, max_frames=int(frames), seed=0)
    return Anchors(windows=aw, centres=0.5 * (t0 + t1))


def _overlap(t0: np.ndarray, t1: np.ndarray, a0: np.ndarray, a1: np.ndarray) -> np.ndarray:
    """[W, J] bool: window w's span [t0, t1) and anchor j's [a0, a1) share some time."""
    return (a0[None, :] < t1[:, None]) & (a1[None, :] > t0[:, None])


def _interp_rows(c: np.ndarray, vel: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Rows of ``vel`` [G, K] given at increasing times ``c`` [G], linearly interpolated at ``t`` [T]
    (constant outside [c[0], c[-1]]): [T, K], as ``np.interp`` column by column."""
    tc = np.clip(t, c[0], c[-1])
    i = np.clip(np.searchsorted(c, tc, side="right") - 1, 0, len(c) - 1)
    j = np.minimum(i + 1, len(c) - 1)
    gap = c[j] - c[i]
    f = np.where(gap > 0, (tc - c[i]) / np.where(gap > 0, gap, 1.0), 0.0)
    return vel[i] * (1.0 - f)[:, None] + vel[j] * f[:, None]


def _velocity_integral(
    c: np.ndarray,  # [G] float64 increasing times of the velocity's knots, seconds
    vel: np.ndarray,  # [G, K] float64 velocity at each knot, per second
    t: np.ndarray,  # [T] float64 times, seconds
) -> np.ndarray:  # [T, K] float64
    """The integral from c[0] to each t of the velocity piecewise linear through the knots (constant outside
    [c[0], c[-1]]): the cumulative trapezoids up to the knot before t, plus the part of the next one up to t."""
    at_knots = np.zeros_like(vel)
    at_knots[1:] = np.cumsum(0.5 * (vel[1:] + vel[:-1]) * np.diff(c)[:, None], axis=0)
    i = np.clip(np.searchsorted(c, t, side="right") - 1, 0, len(c) - 1)
    return at_knots[i] + 0.5 * (vel[i] + _interp_rows(c, vel, t)) * (t - c[i])[:, None]


def params_from_anchors(
    windows: Windows,
    anchors: Anchors,
    params: np.ndarray,  # [J, K] float32 fitted motion per anchor
    ok: np.ndarray,  # [J] bool anchor valid (enough events, motion defined)
    diverged: np.ndarray,  # [J] bool anchor's ascent diverged
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each training window's parameters from the anchors' velocities (module docstring): the velocity's
    integral at t1 less that at t0, for every window at once.

    Returns (params [W, K] float32, zero where no prior; has_prior [W] bool: a valid anchor overlaps
    the window; diverged [W] bool: such an anchor diverged)."""
    out, has, div, c, vel = _anchor_velocities(windows, anchors, params, ok, diverged)
    if c is None:
        return out, has, div
    t0, t1 = np.asarray(windows.t0, dtype=np.float64)[has], np.asarray(windows.t1, dtype=np.float64)[has]
    out[has] = _velocity_integral(c, vel, t1) - _velocity_integral(c, vel, t0)
    return out, has, div


def _anchor_velocities(
    windows: Windows,
    anchors: Anchors,
    params: np.ndarray,  # [J, K] float32 fitted motion per anchor
    ok: np.ndarray,  # [J] bool anchor valid
    diverged: np.ndarray,  # [J] bool anchor's ascent diverged
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
    """What both forms of ``params_from_anchors`` start from: (zero params [W, K] float32, has_prior [W],
    diverged [W], the valid anchors' centres [G] s and velocities [G, K] per second; None, None when no
    anchor is valid)."""
    out = np.zeros((len(windows), params.shape[1]), dtype=np.float32)
    near = _overlap(windows.t0, windows.t1, anchors.windows.t0, anchors.windows.t1)  # [W, J]
    has = (near & ok[None, :]).any(axis=1)
    div = (near & ok[None, :] & diverged[None, :]).any(axis=1)
    good = np.flatnonzero(ok)
    if good.size == 0:
        return out, has, div, None, None
    dur = (anchors.windows.t1 - anchors.windows.t0)[good]
    return out, has, div, anchors.centres[good], params[good].astype(np.float64) / dur[:, None]


def _params_from_anchors_reference(
    windows: Windows,
    anchors: Anchors,
    params: np.ndarray,  # [J, K] float32 fitted motion per anchor
    ok: np.ndarray,  # [J] bool anchor valid
    diverged: np.ndarray,  # [J] bool anchor's ascent diverged
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``params_from_anchors`` window by window, the trapezoids between the knots inside each window (the
    form it replaces; kept to test against)."""
    out, has, div, c, vel = _anchor_velocities(windows, anchors, params, ok, diverged)
    if c is None:
        return out, has, div
    for w in np.flatnonzero(has):
        a, b = windows.t0[w], windows.t1[w]
        knots = np.concatenate([[a], c[(c > a) & (c < b)], [b]])  # V is linear between these
        v = _interp_rows(c, vel, knots)
        out[w] = (0.5 * (v[1:] + v[:-1]) * np.diff(knots)[:, None]).sum(axis=0)
    return out, has, div
