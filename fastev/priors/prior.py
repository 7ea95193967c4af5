"""The motion prior of every training window: compute (contrast maximisation), cache, reload.

``compute_motion_prior`` fits the motion (``fastev.priors.cmax``) of anchor windows of
``anchor_frames`` frames and gives each window the integral of their velocities over its span
(``fastev.priors.anchors``; ``anchor_frames=0``: each window fitted on its own events), then derives
the per-pixel flow, the event density and the image of warped events (IWE: the events moved to the
middle of their window, a sharp edge map there) from each window's own events.
``load_or_compute_prior`` keeps the result in ``scene_dir/priors/motion_<key>.npz``, where the key
hashes the windows, the events and every setting that changes the result; a file that is missing,
unreadable or does not match is recomputed and rewritten atomically, never loaded.

Flow sign convention: ``flow[w, y, x] = (dx, dy)`` is the displacement in pixels, over window w
(from t0 to t1), of the image content that sits at pixel (x, y) at t0: forward optical flow.
"""

from __future__ import annotations

import hashlib
import json
import logging
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from fastev_kernels.event_warp import iwe_contrast

from ..errors import InputError
from ..io_utils import write_npz
from ..progress_bars import progress_bar
from ..scene.events import EventStream
from ..settings.core import build
from .anchors import anchor_windows, params_from_anchors
from .cmax import CMaxSettings, EventBatch, FitResult, fit_windows, param_count, window_flow, window_iwe
from .epipolar import CameraMotion
from .window_events import WindowEvents, event_ranges
from .windows import Windows

__all__ = [
    "MotionPrior",
    "compute_motion_prior",
    "contrast_gain",
    "load_or_compute_prior",
    "prior_cache_key",
    "settings_from_config",
]

log = logging.getLogger(__name__)

_FORMAT = 7  # bump when the cache layout or the algorithm changes
_FINAL_EVENTS = 1 << 24  # events per launch of the final (all-events) pass
_CHECKSUM_SAMPLES = 1 << 16  # events hashed for the cache key


@dataclass
class MotionPrior:
    """Per-window motion prior of W windows on an H x Wd sensor.

    device_flow: [W, H, Wd, 2] float16 tensor on the device the prior was computed or loaded on: the
        displacement (dx, dy) in pixels over the window of the content at each pixel at t0 (forward
        optical flow), from the fitted model; zero where not valid. ``flow`` is its host copy (numpy).
    density: [W, H, Wd] uint16 events per pixel in the window (saturates at 65535).
    iwe: [W, H, Wd] float16 image of the window's events warped to its middle time by the fit
        (bilinear votes: an edge map); zero where not valid.
    params: [W, K] float32 fitted motion per window, K = ``cmax.param_count(model, patch_grid)``
        (translation: px over the window; homography: velocity matrix per window; patch_flow /
        grid_flow: the window's translation then each patch's / node's, px over the window); zero
        where not valid.
    valid: [W] bool, False where the window had fewer than ``min_events`` events, or where the fitted
        motion is undefined on its event pixels (``cmax.flow_and_defined``; counted as implausible).
    gain: [W] float32 IWE contrast (variance, sigma-smoothed, all events) after / before the fit;
        NaN where not valid.
    diverged: [W] bool, the ascent diverged in that window (its best iterate is kept).
    refitted: [W] bool, the anchors' motion left the window's own events blurrier than at rest
        (gain below ``refit_below``), so the window was fitted on its own events instead (anchor_frames > 0
        only).
    epipolar: the fit moved grid_flow's nodes along the lines of the scene's known camera motion
        (``settings["epipolar"]``, ``fastev.priors.epipolar``).
    fits_on_lines: (fitted on lines, given lines): the fits (anchor windows or windows) with poses, and
        how many of them the lines held (a window where a node's line strays more than
        ``epipolar.MAX_LINE_ERROR_PX`` from the exact flow, or a node is behind the camera, is fitted
        without).
    anchors: (anchor windows fitted, seconds an anchor spans) when ``anchor_frames`` > 0, else (0, 0.0).
        One anchor for several windows gives them all one constant velocity (an anchor as long as
        the whole span: too long for this scene's frames).
    model: the motion model; patch_grid: its grid (patches of patch_flow, nodes of grid_flow);
    settings: every setting used.
    """

    device_flow: torch.Tensor
    density: np.ndarray
    iwe: np.ndarray
    params: np.ndarray
    valid: np.ndarray
    gain: np.ndarray
    diverged: np.ndarray
    model: str
    patch_grid: tuple[int, int] = (1, 1)
    settings: dict = field(default_factory=dict)
    refitted: np.ndarray | None = None
    epipolar: bool = False
    fits_on_lines: tuple[int, int] = (0, 0)
    anchors: tuple[int, float] = (0, 0.0)

    def __post_init__(self) -> None:
        if self.refitted is None:
            self.refitted = np.zeros(len(self.valid), dtype=bool)
        if isinstance(self.device_flow, np.ndarray):
            self.device_flow = torch.from_numpy(self.device_flow)
        self._host_flow: np.ndarray | None = None

    @property
    def flow(self) -> np.ndarray:
        """[W, H, Wd, 2] float16 ``device_flow`` on the host (copied once, on first read; a CPU prior's is a view)."""
        if self._host_flow is None:
            self._host_flow = self.device_flow.cpu().numpy()
        return self._host_flow

    @flow.setter
    def flow(self, value: np.ndarray) -> None:  # [W, H, Wd, 2] float16
        self._host_flow = np.asarray(value)
        self.device_flow = torch.from_numpy(self._host_flow)

    def __len__(self) -> int:
        return len(self.valid)

    def summary(self) -> dict:
        """Counts and statistics for logs and reports (plain Python types)."""
        v = self.valid
        gains = self.gain[v]
        mag = np.linalg.norm(self.flow[v].astype(np.float32), axis=-1).mean(axis=(1, 2)) if v.any() else np.zeros(0)
        min_events = self.settings.get("min_events")
        return {
            "model": self.model,
            "epipolar": bool(self.epipolar),
            "fits_on_lines": int(self.fits_on_lines[0]),
            "fits_with_poses": int(self.fits_on_lines[1]),
            "windows": int(len(v)),
            "valid": int(v.sum()),
            "invalid": int((~v).sum()),
            "invalid_reason": (f"fewer than {min_events} events in the window" if min_events else "too few events")
            + (" or in every anchor window overlapping it" if self.settings.get("anchor_frames") else ""),
            "implausible": int((~v & (self.density.sum(axis=(1, 2), dtype=np.int64) >= (min_events or 1))).sum()),
            "implausible_reason": "enough events, but the fitted motion is undefined or moves content by more "
            "than the sensor's size on the window's event pixels",
            "diverged": int(self.diverged.sum()),
            "refitted": int(self.refitted.sum()),
            "anchors": int(self.anchors[0]),
            "anchor_s": float(self.anchors[1]),
            **(
                {
                    "anchor_note": f"one anchor window ({self.anchors[1]:.3g} s) spans all {len(v)} windows, so all "
                    "get one constant velocity; priors.anchor_frames=0 fits each window on its own "
                    "events, a smaller anchor_frames (or, events-only, a higher "
                    "train.window.events_only_fps) gives shorter anchors"
                }
                if self.anchors[0] == 1 and len(v) > 1
                else {}
            ),
            "median_gain": float(np.median(gains)) if gains.size else float("nan"),
            "min_gain": float(gains.min()) if gains.size else float("nan"),
            "median_mean_flow_px": float(np.median(mag)) if mag.size else float("nan"),
            "max_mean_flow_px": float(mag.max()) if mag.size else float("nan"),
        }


def settings_from_config(config: dict | CMaxSettings | None, where: str | None = None) -> CMaxSettings:
    """CMaxSettings from a ``priors`` mapping (its keys are CMaxSettings fields; absent keys: the defaults
    of configs/priors.yaml), each value checked (an InputError naming ``priors.<key>`` and ``where``)."""
    if isinstance(config, CMaxSettings):
        return config
    from ..config import load_defaults, merge

    given = dict(config or {})
    merged = merge(load_defaults()["priors"], given, where or "priors config", "priors.")
    sources = {f"priors.{k}": where or "priors config" for k in given}
    return build(CMaxSettings, merged, "priors", sources)


# ----------------------------------------------------------------------------------- compute
def compute_motion_prior(
    events: EventStream,
    windows: Windows,
    settings: CMaxSettings | None = None,
    *,
    device: str = "cpu",
    motion: CameraMotion | None = None,
    progress: bool = True,
) -> MotionPrior:
    """Fit the motion of every window by contrast maximisation.

    Args:
        events: the scene's events.
        windows: the windows to fit (``fastev.priors.windows``).
        settings: the prior's settings (None: the defaults of configs/priors.yaml).
        device: "cpu" or "cuda"; windows are processed ``settings.batch_windows`` at a time, all their
            events in one kernel launch per ascent step.
        motion: the scene's camera and poses (None for an events-only scene; see ``priors.epipolar``).
        progress: a progress line (windows done / total, rate) on stderr.
    Returns:
        the prior of every window. With ``anchor_frames`` > 0 the fit runs on anchor windows and each
        window's motion comes from theirs (``fastev.priors.anchors``).

    >>> import numpy as np
    >>> from fastev.priors.windows import make_windows
    >>> ev = EventStream.from_arrays([1, 2], [0, 1], [0.1, 0.5], [1, -1], width=4, height=3)
    >>> prior = compute_motion_prior(ev, make_windows(np.array([0.0, 1.0]), 1), progress=False)
    >>> prior.valid.tolist(), prior.summary()["invalid"]
    ([False], 1)
    """
    s = CMaxSettings.defaults() if settings is None else settings
    motion = _motion_used(s, motion, windows)
    dev = torch.device(device)
    poses = None if motion is None else _PoseLines(motion, events, dev)
    n_win = len(windows)
    height, width = events.height, events.width
    k = param_count(s.model, s.grid)
    ranges = event_ranges(events, windows.t0, windows.t1)
    valid = (ranges[:, 1] - ranges[:, 0]) >= s.min_events
    ev = WindowEvents(events, dev)
    split = s.polarity == "split"

    flow = torch.zeros((n_win, height, width, 2), dtype=torch.float16, device=dev)  # stays there for the trainer
    density = np.zeros((n_win, height, width), dtype=np.uint16)
    iwe = np.zeros((n_win, height, width), dtype=np.float16)
    params = np.zeros((n_win, k), dtype=np.float32)
    gain = np.full(n_win, np.nan, dtype=np.float32)
    diverged = np.zeros(n_win, dtype=bool)
    refitted = np.zeros(n_win, dtype=bool)

    per_chunk = _windows_per_chunk(s.batch_windows, height, width, dev)
    few = np.flatnonzero(~valid)
    for start in range(0, len(few), per_chunk):
        ids = few[start : start + per_chunk]
        density[ids] = _host_density(ev.gather(windows.t0[ids], windows.t1[ids], ranges[ids])[1])

    from_anchors, anchors = None, (0, 0.0)
    if s.anchor_frames > 0 and valid.any():
        *from_anchors, anchors = _fit_anchors(ev, events, windows, s, dev, progress, poses)
        valid &= from_anchors[1]
        anchor_params = torch.from_numpy(from_anchors[0]).to(dev)
    todo = np.flatnonzero(valid)
    bar = progress_bar(len(todo), "motion prior", "window", progress and len(todo) > 0)
    # many windows per chunk: one fit (in groups of batch_windows), final pass, refit and flow for all
    for start in range(0, len(todo), per_chunk):
        ids = todo[start : start + per_chunk]
        ids_dev = torch.from_numpy(ids).to(dev)
        batch, counts, offsets = ev.gather(windows.t0[ids], windows.t1[ids], ranges[ids], split)
        if from_anchors is None:
            fit = _grouped_fit(batch, offsets, np.arange(len(ids)), s, poses, windows, ids)
            p = fit.params.detach().float()
            diverged[ids] = fit.diverged.cpu().numpy()
        else:
            p = anchor_params[ids_dev]
            diverged[ids] = from_anchors[2][ids]
        iwe_fit, g = _final_pass(batch, s, p, offsets)
        g = g.cpu().numpy()
        if from_anchors is not None:
            p, iwe_fit, g = _refit_blurred(ev, windows, ranges, ids, s, dev, p, iwe_fit, g, diverged, refitted, poses)
        f, wild = _flow_unless_undefined_tensor(s, p, counts)
        gone = wild[:, None, None]
        params[ids] = torch.where(wild[:, None], 0.0, p).cpu().numpy()
        iwe[ids] = _host_float16(torch.where(gone, 0.0, iwe_fit))
        density[ids] = _host_density(counts)
        flow[ids_dev] = _float16(torch.where(gone[..., None], 0.0, f))
        wild = wild.cpu().numpy()
        valid[ids[wild]] = False
        gain[ids] = np.where(wild, np.nan, g)
        bar.update(len(ids))
    bar.close()
    return MotionPrior(
        device_flow=flow,
        density=density,
        iwe=iwe,
        params=params,
        valid=valid,
        gain=gain,
        diverged=diverged,
        model=s.model,
        patch_grid=s.grid,
        settings=s.result_settings(),
        refitted=refitted,
        epipolar=motion is not None,
        fits_on_lines=(0, 0) if poses is None else (poses.on_lines, poses.fits),
        anchors=anchors,
    )


def _motion_used(s: CMaxSettings, motion: CameraMotion | None, windows: Windows) -> CameraMotion | None:
    """The camera motion the fit uses (``s.epipolar``): None for "none", for a model other than grid_flow
    (only its nodes move along lines) and, under "auto", for a scene without poses; an InputError for
    "poses" without them, or for poses that do not span the windows."""
    if s.epipolar == "poses" and motion is None:
        raise InputError(
            "motion prior",
            "priors.epipolar",
            "a scene with poses (trajectory.npz) for 'poses'; 'auto' or 'none' for an events-only scene",
            "no poses",
        )
    if s.epipolar == "none" or s.model != "grid_flow" or motion is None:
        return None
    motion.check_covers(windows.t0, windows.t1)
    return motion


_CHUNK_PIXELS = {"cpu": 1 << 23, "cuda": 1 << 27}  # image pixels of windows the final pass and flow hold at a time


def _windows_per_chunk(batch_windows: int, height: int, width: int, dev: torch.device) -> int:
    """Windows per chunk (one fit, final pass and flow for all): as many as ``_CHUNK_PIXELS`` of images allow, a
    multiple of ``batch_windows`` (so that a chunk holds whole groups of the fit), at least one group."""
    room = _CHUNK_PIXELS.get(dev.type, _CHUNK_PIXELS["cuda"]) // (height * width)
    return batch_windows * max(1, room // batch_windows)


def _float16(a: torch.Tensor) -> torch.Tensor:
    """``a`` as float16 on its device, values beyond float16's range clamped to it."""
    big = float(np.finfo(np.float16).max)
    return a.to(torch.float32).clamp(-big, big).to(torch.float16)


def _host_float16(a: torch.Tensor) -> np.ndarray:
    """``a`` as float16 on the host, values beyond float16's range clamped to it (converted on the device)."""
    return _float16(a).cpu().numpy()


def _host_density(counts: torch.Tensor) -> np.ndarray:
    """Per-pixel event counts [B, H, Wd] as uint16 on the host, saturating at 65535 (converted on the device)."""
    return counts.clamp_max(65535).to(torch.uint16).cpu().numpy()


def _flow_unless_undefined_tensor(
    s: CMaxSettings,
    params: torch.Tensor,  # [B, K] fitted motion
    counts: torch.Tensor,  # [B, H, Wd] events per pixel
) -> tuple[torch.Tensor, torch.Tensor]:
    """(flow [B, H, Wd, 2] float32 px, wild [B] bool) on the device: a fit whose motion is undefined on the
    window's own event pixels gives no prior (wild)."""
    f, defined = window_flow(s.model, params, s.grid, counts.shape[1], counts.shape[2])
    return f, ((~defined) & (counts > 0)).flatten(1).any(dim=1)


def _one_fit_call(device: torch.device) -> bool:
    """Whether the groups of a chunk share one ``fit_windows`` call: on a GPU, where a launch costs its call
    (one launch per ascent step for all), not on the CPU, where it costs its events' work and a group's
    events would still be warped after it has stopped."""
    return device.type != "cpu"


def _grouped_fit(
    batch: EventBatch,
    offsets: np.ndarray,  # [B + 1] int64 host copy of batch.offsets
    positions: np.ndarray,  # [B] int64 each window's place in the run of windows being fitted
    s: CMaxSettings,
    poses: "_PoseLines | None",
    windows: Windows,
    ids: np.ndarray,  # [B] the batch's windows in ``windows``
) -> FitResult:
    """The fits of ``batch``'s windows, those of each ``s.batch_windows`` consecutive ``positions`` a group that
    stops as a batch of its own (``EventBatch.groups``): one ``fit_windows`` for all or one per group
    (``_one_fit_call``), the same result."""
    groups = np.asarray(positions, dtype=np.int64) // s.batch_windows
    if _one_fit_call(batch.xs.device):
        batch.groups = torch.from_numpy(groups).to(batch.xs.device)
        return _fit(batch, s, poses, windows, ids)
    cuts = np.flatnonzero(np.diff(groups)) + 1
    fits = [
        _fit(batch.windows(a, b, offsets), s, poses, windows, ids[a:b])
        for a, b in zip([0, *cuts.tolist()], [*cuts.tolist(), len(groups)])
    ]
    lines = [f.on_lines for f in fits]
    return FitResult(
        torch.cat([f.params for f in fits]),
        torch.cat([f.diverged for f in fits]),
        None if any(v is None for v in lines) else torch.cat(lines),
    )


def _refit_blurred(
    events: WindowEvents,
    windows: Windows,
    ranges: np.ndarray,
    ids: np.ndarray,
    s: CMaxSettings,
    dev: torch.device,
    p: torch.Tensor,
    iwe_fit: torch.Tensor,
    g: np.ndarray,
    diverged: np.ndarray,
    refitted: np.ndarray,
    poses: "_PoseLines | None" = None,
) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """Windows ``ids`` whose anchor motion ``p`` [B, K] left them blurrier than at rest (gain ``g`` [B] below
    ``s.refit_below``): fit them on their own events (``s.batch_windows`` per fit), and keep that fit where it
    scores higher. ``ranges``: [W, 2] every window's events; ``iwe_fit`` [B, H, Wd] on the device. Updates
    ``diverged`` and ``refitted`` ([W] bool) in place; returns (p, iwe_fit, g) with the refits put in."""
    worse = np.flatnonzero(g < s.refit_below)
    if worse.size == 0:
        return p, iwe_fit, g
    p, iwe_fit, g = p.clone(), iwe_fit.clone(), g.copy()
    w = ids[worse]
    sub, _, offsets = events.gather(windows.t0[w], windows.t1[w], ranges[w], s.polarity == "split")
    # grouped by the batch_windows run of ``ids`` each came from, as when every run was refitted alone
    fit = _grouped_fit(sub, offsets, worse, s, poses, windows, w)
    q = fit.params.detach().float()
    iwe_q, g_q = _final_pass(sub, s, q, offsets)
    g_q = g_q.cpu().numpy()
    better = g_q > g[worse]
    take = worse[better]
    put, got = (torch.from_numpy(i).to(dev) for i in (take, np.flatnonzero(better)))
    p[put], iwe_fit[put] = q[got], iwe_q[got]
    g[take] = g_q[better]
    diverged[ids[take]] = fit.diverged.cpu().numpy()[better]
    refitted[ids[take]] = True
    return p, iwe_fit, g


def _fit_anchors(
    ev: WindowEvents,
    events: EventStream,
    windows: Windows,
    s: CMaxSettings,
    dev: torch.device,
    progress: bool,
    poses: "_PoseLines | None" = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[int, float]]:
    """Fit the anchors of ``windows`` and carry their motion to the windows (``anchors.params_from_anchors``):
    (params [W, K] float32, has_prior [W] bool, diverged [W] bool, (anchor windows, seconds an anchor
    spans)). An anchor with fewer than ``min_events`` events, or whose motion is undefined on its event
    pixels, is not used. ``ev``: ``events`` on the device."""
    anchors = anchor_windows(windows, s.anchor_frames, s.anchor_stride)
    aw = anchors.windows
    ranges = event_ranges(events, aw.t0, aw.t1)
    ok = (ranges[:, 1] - ranges[:, 0]) >= s.min_events
    params = np.zeros((len(aw), param_count(s.model, s.grid)), dtype=np.float32)
    diverged = np.zeros(len(aw), dtype=bool)
    todo = np.flatnonzero(ok)
    bar = progress_bar(len(todo), "motion prior: anchors", "window", progress and len(todo) > 0)
    per_chunk = _windows_per_chunk(s.batch_windows, events.height, events.width, dev)
    for start in range(0, len(todo), per_chunk):
        ids = todo[start : start + per_chunk]
        batch, counts, offsets = ev.gather(aw.t0[ids], aw.t1[ids], ranges[ids], s.polarity == "split")
        fit = _grouped_fit(batch, offsets, np.arange(len(ids)), s, poses, aw, ids)
        p = fit.params.detach().float()
        wild = _flow_unless_undefined_tensor(s, p, counts)[1]
        params[ids] = p.cpu().numpy()
        diverged[ids] = fit.diverged.cpu().numpy()
        ok[ids[wild.cpu().numpy()]] = False
        bar.update(len(ids))
    bar.close()
    span = float(np.median(aw.t1 - aw.t0)) if len(aw) else 0.0
    return (*params_from_anchors(windows, anchors, params, ok, diverged), (len(aw), span))


class _PoseLines:
    """The scene's camera motion for the fits of one prior, and a tally: fits (windows or anchors) given
    lines, and fitted on them (``cmax._fit_grid``: a window with a node without a line is fitted
    without)."""

    def __init__(self, motion: CameraMotion, events: EventStream, dev: torch.device):
        self.motion, self.events, self.dev = motion, events, dev
        self.fits = self.on_lines = 0

    def fit(self, batch: EventBatch, s: CMaxSettings, windows: Windows, ids: np.ndarray) -> FitResult:
        lines = self.motion.batch_lines(
            windows.t0[ids], windows.t1[ids], self.events.height, self.events.width, self.dev
        )
        out = fit_windows(batch, s, lines)
        if out.on_lines is not None:
            self.fits += len(ids)
            self.on_lines += int(out.on_lines.sum())
        return out


def _fit(batch: EventBatch, s: CMaxSettings, poses: _PoseLines | None, windows: Windows, ids: np.ndarray) -> FitResult:
    """``fit_windows`` of windows ``ids`` of ``windows`` (their events: ``batch``), on the poses' lines if given."""
    return fit_windows(batch, s) if poses is None else poses.fit(batch, s, windows, ids)


def contrast_gain(
    events: EventStream, windows: Windows, params: np.ndarray, settings: CMaxSettings, device: str = "cpu"
) -> np.ndarray:
    """[W] float32 contrast gain (IWE variance after / at rest, sigma-smoothed, every event) of any
    motion ``params`` [W, K] (``settings.model``'s layout, as ``MotionPrior.params``) on ``windows``:
    the prior's objective, to score a fit against another motion (e.g. one fitted to ground truth)."""
    dev = torch.device(device)
    batch, _, offsets = WindowEvents(events, dev).gather(windows.t0, windows.t1, _event_ranges(events, windows))
    p = torch.as_tensor(np.asarray(params, dtype=np.float32), device=dev)
    return _final_pass(batch, settings, p, offsets)[1].cpu().numpy()


def _event_ranges(events: EventStream, windows: Windows) -> np.ndarray:
    """[W, 2] int64 (first, end) indices of each window's events in the time-sorted stream."""
    return event_ranges(events, windows.t0, windows.t1)


def _gather(
    events: EventStream,
    windows: Windows,
    ranges: np.ndarray,
    ids: np.ndarray,
    device: torch.device,
    by_polarity: bool = False,
) -> tuple[EventBatch, torch.Tensor]:
    """The events of windows ``ids``, grouped by window, as an EventBatch on ``device``, and their
    per-pixel counts ([len(ids), H, Wd] int64 on ``device``); ``WindowEvents.gather`` of a stream uploaded
    for this call."""
    ids = np.asarray(ids)
    batch, counts, _ = WindowEvents(events, device).gather(windows.t0[ids], windows.t1[ids], ranges[ids], by_polarity)
    return batch, counts


def _launch_parts(offsets: np.ndarray, limit: int) -> list[tuple[int, int]]:
    """Window ranges [a, b) of at most ``limit`` events each (or one window), in order, from a batch's
    ``offsets`` [B + 1] (host)."""
    n, parts, start = len(offsets) - 1, [], 0
    while start < n:
        stop = int(np.searchsorted(offsets, offsets[start] + limit, side="right")) - 1
        stop = min(n, max(start + 1, stop))
        parts.append((start, stop))
        start = stop
    return parts


def _final_pass(
    batch: EventBatch, s: CMaxSettings, params: torch.Tensor, offsets: np.ndarray | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """IWE after the fit ([B, H, Wd] float32) and contrast gain ([B], after / at rest), every event, on the
    device. ``offsets``: a host copy of ``batch.offsets`` (else read from the device)."""
    offsets = batch.offsets.cpu().numpy() if offsets is None else offsets
    fit, rest = [], []
    with torch.no_grad():
        for start, stop in _launch_parts(offsets, _FINAL_EVENTS):  # launches of at most _FINAL_EVENTS events
            part = batch.windows(start, stop, offsets)
            fit.append(window_iwe(part, s, params[start:stop]))
            rest.append(window_iwe(part, s, None))
        iwe_fit = fit[0] if len(fit) == 1 else torch.cat(fit)
        iwe_rest = rest[0] if len(rest) == 1 else torch.cat(rest)
        gain = iwe_contrast(iwe_fit, s.sigma) / iwe_contrast(iwe_rest, s.sigma).clamp_min(1e-30)
    return iwe_fit, gain.float()


# ----------------------------------------------------------------------------------- cache
def _events_fingerprint(events: EventStream) -> dict:
    n = len(events)
    step = max(1, n // _CHECKSUM_SAMPLES)
    h = hashlib.sha1()
    for a in (events.x, events.y, events.t, events.p):
        h.update(np.ascontiguousarray(a[::step]).tobytes())
    return {
        "n": n,
        "t_first": events.t_start,
        "t_last": events.t_end,
        "width": events.width,
        "height": events.height,
        "sample_sha1": h.hexdigest(),
    }


def _motion_fingerprint(motion: CameraMotion | None) -> dict | None:
    """The camera and poses a fit moves grid_flow's nodes along (None: no poses used)."""
    if motion is None:
        return None
    h = hashlib.sha1()
    for a in (motion.trajectory.timestamps, motion.trajectory.poses):
        h.update(np.ascontiguousarray(a, dtype=np.float64).tobytes())
    return {"camera": motion.camera.to_dict(), "poses": len(motion.trajectory), "poses_sha1": h.hexdigest()}


def _cache_meta(events: EventStream, windows: Windows, s: CMaxSettings, motion: CameraMotion | None = None) -> dict:
    return {
        "format": _FORMAT,
        "windows": windows.key(),
        "n_windows": len(windows),
        "events": _events_fingerprint(events),
        "settings": s.result_settings(),
        "motion": _motion_fingerprint(_motion_used(s, motion, windows)),
    }


def prior_cache_key(
    events: EventStream, windows: Windows, settings: CMaxSettings, motion: CameraMotion | None = None
) -> str:
    """16 hex digits identifying (windows, events, result settings, the camera motion used, cache format)."""
    blob = json.dumps(_cache_meta(events, windows, settings, motion), sort_keys=True).encode()
    return hashlib.sha1(blob).hexdigest()[:16]


def load_or_compute_prior(
    scene_dir: Path,
    events: EventStream,
    windows: Windows,
    config: CMaxSettings | dict | None,
    device: str = "cpu",
    progress: bool = True,
    motion: CameraMotion | None = None,
) -> MotionPrior:
    """The motion prior of ``windows``, from ``scene_dir/priors/motion_<key>.npz`` when it matches.

    Args:
        scene_dir: the scene's folder (the cache lives in its ``priors`` folder).
        events: the scene's events.
        windows: the windows of the prior.
        config: the priors settings (or a mapping of ``CMaxSettings`` field names; missing ones take the
            defaults).
        device: where the prior is computed, or its flow derived from a cache's parameters; the prior's
            ``device_flow`` is left there.
        progress: a progress line while the prior is computed.
        motion: the scene's camera and poses (None for an events-only scene; see ``priors.epipolar``).
    Returns:
        the prior. A missing, unreadable or mismatched cache file is recomputed and rewritten atomically.
    """
    s = settings_from_config(config)
    meta = _cache_meta(events, windows, s, motion)
    key = prior_cache_key(events, windows, s, motion)
    path = Path(scene_dir) / "priors" / f"motion_{key}.npz"
    if path.exists():
        prior = _load(path, meta, s, device)
        if prior is not None:
            log.info("motion prior: loaded %s", path)
            return prior
    prior = compute_motion_prior(events, windows, s, device=device, progress=progress, motion=motion)
    _save(path, prior, meta)
    log.info("motion prior: computed and cached %s", path)
    return prior


def _save(path: Path, prior: MotionPrior, meta: dict) -> None:
    # stored, not compressed: a compressed file is a tenth the size but several times slower to write and read
    write_npz(
        path,
        compressed=False,
        meta=np.array(json.dumps(meta, sort_keys=True)),
        density=prior.density,
        iwe=prior.iwe,
        params=prior.params,
        valid=prior.valid,
        gain=np.where(prior.valid, prior.gain, 0.0).astype(np.float32),
        diverged=prior.diverged,
        refitted=prior.refitted,
        fits_on_lines=np.asarray(prior.fits_on_lines, dtype=np.int64),
        anchors=np.asarray(prior.anchors, dtype=np.float64),
    )


_CACHED = ("density", "iwe", "params", "valid", "gain", "diverged", "refitted", "fits_on_lines", "anchors")


def _read_cache(path: Path) -> tuple[dict, dict[str, np.ndarray]]:
    """(stored meta, arrays) of a cache file; raises what a missing, truncated or damaged file raises (the
    zip's checksums are checked as it is read)."""
    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["meta"])), {name: z[name] for name in _CACHED}


def _cache_problem(stored: dict, arrays: dict[str, np.ndarray], meta: dict, s: CMaxSettings) -> str | None:
    """What is wrong with a cache's content (None: nothing): meta other than ``meta``, an array of the wrong
    shape or type, or values compute_motion_prior never writes (non-finite parameters, images or gains, a
    gain <= 0 in a valid window, a bad anchors pair). The flow's own check is ``_cached_flow``'s."""
    if stored != json.loads(json.dumps(meta, sort_keys=True)):
        return "content of other events, windows or settings"
    n, h, w = meta["n_windows"], meta["events"]["height"], meta["events"]["width"]
    k = param_count(s.model, s.grid)
    want = {
        "density": ((n, h, w), np.uint16),
        "iwe": ((n, h, w), np.float16),
        "params": ((n, k), np.float32),
        "valid": ((n,), np.bool_),
        "gain": ((n,), np.float32),
        "diverged": ((n,), np.bool_),
        "refitted": ((n,), np.bool_),
        "fits_on_lines": ((2,), np.int64),
        "anchors": ((2,), np.float64),
    }
    for name, (shape, dtype) in want.items():
        if arrays[name].shape != shape or arrays[name].dtype != dtype:
            return f"a bad {name} array"
    count, span = arrays["anchors"]
    if not (np.isfinite(arrays["anchors"]).all() and count >= 0 and count == int(count) and span >= 0):
        return "a bad anchors array"
    for name in ("params", "iwe", "gain"):
        if not np.isfinite(arrays[name]).all():
            return f"non-finite {name}"
    if (arrays["gain"][arrays["valid"]] <= 0).any():
        return "a gain <= 0 in a valid window"
    return None


def _cached_flow(
    arrays: dict[str, np.ndarray], s: CMaxSettings, dev: torch.device
) -> tuple[torch.Tensor | None, str | None]:
    """(flow [W, H, Wd, 2] float16 on ``dev``, zero where not valid; None) from a cached prior's parameters, as
    compute_motion_prior derives it, or (None, what is wrong) where a valid window's motion is undefined on its
    own event pixels (compute_motion_prior writes such a window as invalid). One host sync, at the end."""
    density, valid = arrays["density"], arrays["valid"]
    n, height, width = density.shape
    flow = torch.empty((n, height, width, 2), dtype=torch.float16, device=dev)
    params = torch.from_numpy(arrays["params"]).to(dev)
    step = _windows_per_chunk(1, height, width, dev)
    wild = torch.zeros(n, dtype=torch.bool, device=dev)
    for start in range(0, n, step):
        part = slice(start, start + step)
        has_events = torch.from_numpy(density[part] != 0).to(dev)
        f, wild[part] = _flow_unless_undefined_tensor(s, params[part], has_events)
        flow[part] = f  # float16 as compute_motion_prior rounds it (window_flow keeps it within the sensor's size)
    invalid = np.flatnonzero(~valid)
    if invalid.size:
        flow[torch.from_numpy(invalid).to(dev)] = 0
    wild &= torch.from_numpy(valid).to(dev)
    if bool(wild.any()):
        return None, f"motion undefined on the event pixels of valid window {int(wild.to(torch.uint8).argmax())}"
    return flow, None


def _load(path: Path, meta: dict, s: CMaxSettings, device: str = "cpu") -> MotionPrior | None:
    """The cached prior, its flow derived on ``device``, or None (logged) if the file is unreadable or does
    not match ``meta``."""
    try:
        stored, arrays = _read_cache(path)
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as err:
        log.warning("motion prior: cache %s unreadable (%s); recomputing", path, err)
        return None
    bad = _cache_problem(stored, arrays, meta, s)
    flow = None
    if bad is None:
        flow, bad = _cached_flow(arrays, s, torch.device(device))
    if bad:
        log.warning("motion prior: cache %s holds %s; recomputing", path, bad)
        return None
    valid = arrays["valid"]
    return MotionPrior(
        device_flow=flow,
        density=arrays["density"],
        iwe=arrays["iwe"],
        params=arrays["params"],
        valid=valid,
        gain=np.where(valid, arrays["gain"], np.nan).astype(np.float32),
        diverged=arrays["diverged"],
        model=s.model,
        patch_grid=s.grid,
        settings=s.result_settings(),
        refitted=arrays["refitted"],
        epipolar=meta["motion"] is not None,
        fits_on_lines=tuple(int(v) for v in arrays["fits_on_lines"]),
        anchors=(int(arrays["anchors"][0]), float(arrays["anchors"][1])),
    )
