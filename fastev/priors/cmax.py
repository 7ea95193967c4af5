"""Contrast maximisation (CMax): fit one motion model per window by gradient ascent on IWE contrast.

Time. The events of window [t0, t1) are warped to the middle of the window, t_ref = t0 + T_REF
(t1 - t0), with their time in window durations, ``tau = (t - t0) / (t1 - t0) - T_REF`` in
[-0.5, 0.5): the parameters are "motion per window". (A reference in the middle rather than at t0
halves the largest warp, and, measured on zooming scenes, keeps the homography from contracting
all events towards a point, the "event collapse" of CMax.)

Parameters per window (``param_count``):

- ``translation`` (2): (dx, dy), pixels of displacement over the window;
- ``homography`` (8): the velocity matrix A of ``fastev_kernels.event_warp`` per window
  (normalised image coordinates, ``H(tau) = I - tau A``);
- ``patch_flow`` (2 + 2 P, P = rows x cols): the window's translation (gx, gy), then (dx, dy) of
  each patch, row-major, pixels over the window. The patch of a piece of content is the one that
  holds it at t_ref *under the window's translation*, i.e. the patch of ``x - tau gx,
  y - tau gy``. (Measured: assigning an event to the patch of its raw position lets a patch whose
  content crosses it during the window prefer a wrong flow, because the contrast of events confined
  to the patch grows as they are pulled together; with the reference-time assignment the patches
  only refine a residual flow.) In ``fastev_kernels.event_warp`` terms this is the ``patch_flow``
  model applied to the events pre-warped by the translation, with the residual (patch - g) flows.
- ``grid_flow`` (2 + 2 R C, (R, C) = ``grid_nodes``): the window's translation (gx, gy), then the
  velocity (dx, dy) of each node of a smooth field, bilinear between R x C nodes spanning the image
  border to border, row-major, pixels over the window; read, like the patches, at the content's
  position at t_ref under the window's translation (the kernel's ``grid_flow`` on pre-warped events).
  This follows the parallax of an object seen from an orbit, where the flow changes with depth
  across the object (a homography, one plane, cannot).

Objective: the variance of the Gaussian-smoothed image of warped events (IWE), maximised with Adam,
every window of a batch in one ``warp_events`` launch per step, coarse to fine:

1. multi-start: a grid of translation candidates (``multi_start`` per axis, spanning
   +-``search_radius`` x the image size) scored at the coarsest pyramid level; the best per window
   starts the ascent, so fast motion is not trapped in the local maximum at rest;
2. translation ascent over the pyramid (``levels`` levels, halving down to >= 32 px; all but the
   finest when a homography follows);
3. the final model (homography or patch_flow), from the translation, on the ``MODEL_LEVELS``
   finest levels. A patch holding fewer than ``min_events`` events, or whose own contrast its
   residual flow raises by less than ``MIN_PATCH_GAIN``, keeps the translation (measured: this
   removes most of the noise of sparse patches on a pure translation and costs nothing with
   parallax);
4. grid_flow: the homography of step 3, sampled at 5 x 5 nodes, refined coarse to fine in its
   nodes (5 x 5, 9 x 9, ... up to ``grid_nodes``, each stage's field carried exactly to the next;
   the first stage on the second finest level, the others at full resolution), with a smoothness
   penalty ``grid_smooth`` x the mean squared velocity difference of neighbouring nodes (pixels
   per window) subtracted from the contrast gain. A node with fewer than ``grid_events_per_node``
   events around it does not move (measured: free nodes overfit sparse windows), so a sparse region
   keeps the coarser field, in the end the homography's.
   With the scene's camera motion (``lines``, ``priors.epipolar``, ``fastev.priors.epipolar``) each node
   moves only along the line its flow must lie on: the rotation's displacement a plus d times the
   translation's direction e, one parameter d (pixels) per node, started at the coarser field's
   projection onto the line; the smoothness penalty (``epipolar_smooth``) then acts on neighbouring
   nodes' d, and a node moves with ``epipolar_events_per_node`` events (a sparse one stays at that
   projection). A window with a node without a line is fitted as without poses.

At each level the best iterate is kept. A window whose objective or gradient turns non-finite is
frozen at its best iterate; one whose last objective fell below ``COLLAPSE`` x its best is also
"diverged" (its best iterate is kept). ``flow_from_params`` turns parameters into per-pixel flow.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from fastev_kernels import value_checks
from fastev_kernels.event_warp import MODELS, grid_axis_stencil, grid_node_weights, iwe_contrast, warp_events

from ..errors import InputError
from ..settings.priors import CMaxSettings

__all__ = [
    "CMaxSettings",
    "EventBatch",
    "FitResult",
    "fit_windows",
    "window_iwe",
    "ascend",
    "node_positions",
    "flow_from_params",
    "flow_and_defined",
    "window_flow",
    "param_count",
    "T_REF",
    "COLLAPSE",
    "MAX_FLOW_FRACTION",
]

T_REF = 0.5  # reference time of the warp, as a fraction of the window (middle)
MODEL_LEVELS = 2  # the final model is fitted on the finest MODEL_LEVELS pyramid levels
MIN_PATCH_GAIN = 0.02  # a patch leaves the window's translation only if that raises its contrast 2 %
COLLAPSE = 0.5  # last / best contrast below this -> the window diverged
MAX_FLOW_FRACTION = 1.0  # a displacement over one window beyond this x the longer side is undefined
_CANDIDATE_EVENTS = 4096  # events per window scored for each multi-start candidate
_MIN_LEVEL_PX = 32  # the coarsest pyramid level keeps at least this many pixels on its short side
_ADAM_BETAS = (0.9, 0.999)
_ADAM_EPS = 1e-12
_COARSE_FLOOR = 2000  # coarse_thinning never leaves a window fewer events than this
_STOP_WINDOW = 10  # stop_tol looks this many ascent steps back
_STOP_EVERY = 5  # ... every this many steps (each look is a device sync)
POLARITY_MODES = ("together", "split")
EPIPOLAR_MODES = ("auto", "poses", "none")
_LR_FLOOR = 0.05  # cosine decay of the step from lr to lr * _LR_FLOOR over each level


def param_count(model: str, patch_grid: tuple[int, int] = (1, 1)) -> int:
    """Parameters per window of a fitted ``model`` (see the module docstring).

    ``patch_grid``: the model's grid (``CMaxSettings.grid``: patches or nodes).

    >>> param_count("translation"), param_count("homography"), param_count("patch_flow", (4, 4))
    (2, 8, 34)
    """
    if model == "translation":
        return 2
    if model == "homography":
        return 8
    if model in ("patch_flow", "grid_flow"):
        return 2 + 2 * int(patch_grid[0]) * int(patch_grid[1])
    raise InputError("motion prior", "model", f"one of {MODELS}", repr(model))


@dataclass
class EventBatch:
    """The events of B windows on one device.

    xs, ys: [N] float32 pixels; tau: [N] float32 time relative to the window's reference time, in
    window durations ((t - t0) / (t1 - t0) - T_REF); window_ids: [N] int32 in [0, n_windows);
    offsets: [n_windows + 1] int64 start of each window's run (window b owns the events
    offsets[b]:offsets[b + 1]); positive: [N] bool polarity > 0 of each event, or None (inside a
    window the negative events come first, so that (window, polarity) ids stay sorted); groups:
    [n_windows] int64 non-decreasing, or None (one group): the windows of a group end each ascent stage
    early together, as a batch of their own would (``ascend``), so that fitting several batches in one
    launch gives each the result it gets alone.
    """

    xs: Tensor
    ys: Tensor
    tau: Tensor
    window_ids: Tensor
    offsets: Tensor
    height: int
    width: int
    positive: Tensor | None = None
    groups: Tensor | None = None

    def _take(self, sel) -> Tensor | None:
        return None if self.positive is None else self.positive[sel]

    def _groups(self, sel) -> Tensor | None:
        return None if self.groups is None else self.groups[sel]

    @property
    def n_windows(self) -> int:
        return self.offsets.numel() - 1

    def subsample(self, per_window: int) -> "EventBatch":
        """At most ``per_window`` events of each window, by a fixed stride (deterministic)."""
        counts = self.offsets[1:] - self.offsets[:-1]
        if counts.numel() == 0 or int(counts.max()) <= per_window:
            return self
        return self._strided(torch.clamp(torch.ceil(counts.double() / per_window), min=1).long())

    def thinned(self, share: float, floor: int) -> "EventBatch":
        """About ``share`` of each window's events (every k-th, k = round(1 / share)), but no window
        thinned below ``floor`` events (deterministic)."""
        k = max(1, int(round(1.0 / share)))
        counts = self.offsets[1:] - self.offsets[:-1]
        if k == 1 or counts.numel() == 0:
            return self
        stride = torch.clamp(torch.minimum(torch.full_like(counts, k), counts // max(1, floor)), min=1)
        return self if int(stride.max()) == 1 else self._strided(stride)

    def _strided(self, stride: Tensor) -> "EventBatch":
        """Every ``stride[w]``-th event of window w ([B] int64 >= 1), from its first."""
        wid = self.window_ids.long()
        rank = torch.arange(self.xs.numel(), device=self.xs.device) - self.offsets[wid]
        keep = rank % stride[wid] == 0
        offsets = torch.zeros_like(self.offsets)
        offsets[1:] = torch.cumsum(torch.bincount(wid[keep], minlength=self.n_windows), 0)
        return EventBatch(
            self.xs[keep],
            self.ys[keep],
            self.tau[keep],
            self.window_ids[keep],
            offsets,
            self.height,
            self.width,
            self._take(keep),
            self.groups,
        )

    def windows(self, start: int, stop: int, host_offsets: np.ndarray | None = None) -> "EventBatch":
        """Windows [start, stop) of the batch (views; ids renumbered from 0). ``host_offsets``: a host copy of
        ``offsets`` ([n_windows + 1] int64), read instead of the device's (no synchronisation)."""
        at = self.offsets if host_offsets is None else host_offsets
        a, b = int(at[start]), int(at[stop])
        return EventBatch(
            self.xs[a:b],
            self.ys[a:b],
            self.tau[a:b],
            (self.window_ids[a:b] - start).contiguous(),
            (self.offsets[start : stop + 1] - a).contiguous(),
            self.height,
            self.width,
            self._take(slice(a, b)),
            self._groups(slice(start, stop)),
        )

    def select(self, keep: Tensor) -> "EventBatch":
        """The windows where ``keep`` ([n_windows] bool) is True, in order (ids renumbered from 0)."""
        counts = (self.offsets[1:] - self.offsets[:-1])[keep]
        sel = keep[self.window_ids.long()]
        new_id = torch.cumsum(keep.long(), 0) - 1
        offsets = torch.zeros(counts.numel() + 1, dtype=torch.int64, device=self.xs.device)
        offsets[1:] = torch.cumsum(counts, 0)
        return EventBatch(
            self.xs[sel],
            self.ys[sel],
            self.tau[sel],
            new_id[self.window_ids[sel].long()].to(torch.int32),
            offsets,
            self.height,
            self.width,
            self._take(sel),
            self._groups(keep),
        )

    def translated(self, trans: Tensor) -> "EventBatch":
        """The events warped to the reference time by a translation per window ([B, 2] px/window)."""
        t = trans[self.window_ids.long()]
        return EventBatch(
            (self.xs - self.tau * t[:, 0]).contiguous(),
            (self.ys - self.tau * t[:, 1]).contiguous(),
            self.tau,
            self.window_ids,
            self.offsets,
            self.height,
            self.width,
            self.positive,
            self.groups,
        )

    def patch_crops(self, patch_grid: tuple[int, int]) -> "EventBatch":
        """One window per (window, patch), id ``window * P + patch``, each on its own crop image.

        The patch of an event is that of its position (as the patch_flow kernel). A crop is the
        patch enlarged by half a patch on every side, so a patch's events are scored only against
        each other (no gain from piling them onto another patch's edges), and drift far from
        the patch costs contrast as the events leave the crop.
        """
        rows, cols = patch_grid
        ph, pw = self.height / rows, self.width / cols
        r = torch.clamp(torch.floor(self.ys / ph), 0, rows - 1)
        c = torch.clamp(torch.floor(self.xs / pw), 0, cols - 1)
        vid = self.window_ids.long() * (rows * cols) + (r * cols + c).long()
        order = torch.argsort(vid, stable=True)
        xs = self.xs - (c * pw - 0.5 * pw)
        ys = self.ys - (r * ph - 0.5 * ph)
        offsets = torch.zeros(self.n_windows * rows * cols + 1, dtype=torch.int64, device=self.xs.device)
        offsets[1:] = torch.cumsum(torch.bincount(vid, minlength=self.n_windows * rows * cols), 0)
        return EventBatch(
            xs[order].contiguous(),
            ys[order].contiguous(),
            self.tau[order].contiguous(),
            vid[order].to(torch.int32),
            offsets,
            int(math.ceil(2 * ph)),
            int(math.ceil(2 * pw)),
            self._take(order),
            None if self.groups is None else self.groups.repeat_interleave(rows * cols),
        )

    def at_scale(self, scale: float) -> tuple[Tensor, Tensor, int, int]:
        """Event coordinates and image size at a pyramid level (pixel centres kept aligned)."""
        if scale == 1.0:
            return self.xs, self.ys, self.height, self.width
        h = max(1, int(round(self.height * scale)))
        w = max(1, int(round(self.width * scale)))
        return (self.xs + 0.5) * scale - 0.5, (self.ys + 0.5) * scale - 0.5, h, w


@dataclass
class FitResult:
    params: Tensor  # [B, param_count] float32 motion per window (see the module docstring)
    diverged: Tensor  # [B] bool
    on_lines: Tensor | None = None  # [B] bool grid_flow windows fitted on their lines (None: no lines given)


def ascend(
    objective: Callable[[Tensor], Tensor],
    theta: Tensor,
    *,
    steps: int,
    lr: Tensor,
    active: Tensor | None = None,
    isotropic: bool = False,
    stop_tol: float = 0.0,
    groups: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Maximise ``objective(theta)`` ([B] positive values, one per row of ``theta`` [B, K]) by Adam.

    lr: [K] step per parameter (cosine-decayed to 5 % over the steps); active: [B, K] bool, the
    entries allowed to move. Rows are independent. ``isotropic``: one second-moment estimate per
    row (for parameters of one unit, e.g. a displacement in pixels) instead of one per parameter,
    so that a flat direction (an edge sliding along itself: the aperture problem) gets a step in
    proportion to its gradient instead of a full Adam step. Returns (best theta [B, K], best value [B],
    diverged [B] bool): a row whose value or gradient turns non-finite is frozen at its best iterate
    and marked diverged, as is a row whose last value fell below ``COLLAPSE`` x its best.
    ``stop_tol`` > 0 ends the ascent early once no row's best value has risen by more than that
    fraction over the last ``_STOP_WINDOW`` steps (rows share the objective's launches, so all
    must have settled). ``groups`` ([B] int64, non-decreasing; None: one group): each group stops on its
    own rows' settling, its rows then frozen as if its ascent had ended there (each group gets the result
    of an ascent of its rows alone), the loop ending once all have; the stop is decided on the device,
    and one look every ``_STOP_EVERY`` steps is the only host synchronisation.
    """
    theta = theta.detach().clone()
    best = theta.clone()
    best_val = torch.full((theta.shape[0],), -math.inf, dtype=theta.dtype, device=theta.device)
    m = torch.zeros_like(theta)
    v = torch.zeros_like(theta)
    frozen = torch.zeros(theta.shape[0], dtype=torch.bool, device=theta.device)
    move = torch.ones_like(theta, dtype=torch.bool) if active is None else active
    b1, b2 = _ADAM_BETAS
    last_val = best_val
    window_best = []  # best_val every _STOP_EVERY steps, for the early stop
    # dense group ids 0.. from the sorted ones (no host look at their values)
    dense = None if groups is None else torch.cat([groups.new_zeros(1), torch.cumsum(groups.diff() != 0, 0)])
    stopped = torch.zeros_like(frozen)  # rows whose group's ascent has ended
    for i in range(steps):
        if stop_tol > 0 and i % _STOP_EVERY == 0:
            window_best.append(best_val)
            back = _STOP_WINDOW // _STOP_EVERY
            then = window_best[-1 - back] if len(window_best) > back else None
            if then is not None:
                settled = torch.isfinite(then) & (best_val - then <= stop_tol * then.abs())
                if dense is None:
                    stopped = settled.all().expand_as(settled)
                else:
                    unsettled = torch.zeros(dense.shape[0], device=dense.device).index_add_(
                        0, dense, (~settled).float()
                    )
                    stopped = stopped | (unsettled[dense] == 0)
                if bool(stopped.all()):
                    break
        th = theta.clone().requires_grad_(True)
        val = objective(th)
        (grad,) = torch.autograd.grad(val.sum(), th)
        val = val.detach()
        ok = torch.isfinite(val) & torch.isfinite(grad).all(dim=1) & torch.isfinite(theta).all(dim=1)
        frozen |= ~ok & ~stopped
        better = ~frozen & ~stopped & (val > best_val)
        best = torch.where(better[:, None], theta, best)
        best_val = torch.where(better, val, best_val)
        last_val = torch.where(stopped, last_val, torch.where(frozen, torch.full_like(val, math.nan), val))
        if i == steps - 1:
            break
        grad = torch.where(move & ~frozen[:, None], grad, torch.zeros_like(grad))
        m = b1 * m + (1 - b1) * grad
        g2 = grad * grad
        v = b2 * v + (1 - b2) * (g2.mean(dim=1, keepdim=True).expand_as(g2) if isotropic else g2)
        mh = m / (1 - b1 ** (i + 1))
        vh = v / (1 - b2 ** (i + 1))
        decay = _LR_FLOOR + (1 - _LR_FLOOR) * 0.5 * (1 + math.cos(math.pi * i / max(1, steps - 2)))
        theta = theta + (lr * decay) * mh / (torch.sqrt(vh) + _ADAM_EPS)
        theta = torch.where(frozen[:, None], best, torch.where(stopped[:, None], th.detach(), theta))
    collapsed = torch.isfinite(last_val) & (last_val < COLLAPSE * best_val)
    return best, best_val, frozen | collapsed


# ----------------------------------------------------------------------------------- the fit
def _levels(n: int, height: int, width: int) -> list[float]:
    """Pyramid scales, coarse to fine: up to ``n`` levels, halving while the short side stays >= 32 px."""
    out = [1.0]
    while len(out) < n and min(height, width) * out[0] * 0.5 >= _MIN_LEVEL_PX:
        out.insert(0, out[0] * 0.5)
    return out


def _objective(
    batch: EventBatch, model: str, patch_grid: tuple[int, int], scale: float, sigma: float, polarity: str = "together"
) -> Callable[[Tensor], Tensor]:
    """theta [B, K] (full-resolution units) -> [B] IWE contrast at one pyramid level.

    polarity "split" (needs ``batch.positive``): the sum of the contrasts of the two polarities' images,
    from one launch over (window, polarity) images that share the window's parameters."""
    xs, ys, h, w = batch.at_scale(scale)
    ones = torch.ones_like(xs)
    # translation-like parameters are pixels: scale them to the level; homography is scale free
    kscale = 1.0 if model == "homography" else scale
    split = polarity == "split"
    if split and batch.positive is None:
        raise ValueError("polarity 'split' needs the events' polarities (EventBatch.positive)")
    ids = (batch.window_ids * 2 + batch.positive.to(torch.int32)).contiguous() if split else batch.window_ids

    def contrast(theta: Tensor) -> Tensor:
        params = (theta * kscale).repeat_interleave(2, dim=0) if split else theta * kscale
        with value_checks(False):  # ids and weights built here, valid by construction: no host sync per step
            iwe = warp_events(
                xs, ys, batch.tau, ones, ids, params.contiguous(), model=model, height=h, width=w, patch_grid=patch_grid
            )
        c = iwe_contrast(iwe, sigma)
        return c.view(-1, 2).sum(dim=1) if split else c

    return contrast


def _stage(
    batch: EventBatch,
    model: str,
    patch_grid: tuple[int, int],
    theta: Tensor,
    s: CMaxSettings,
    active: Tensor | None,
    scales: list[float],
    penalty: Callable[[Tensor], Tensor] | None = None,
    reparam: Callable[[Tensor], Tensor] | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Ascent of one kernel model over pyramid ``scales``, coarse to fine.

    theta: [B, J] the ascended parameters: the model's own ([B, K]), or those that ``reparam`` maps
    to them ([B, J] -> [B, K], differentiable; e.g. one displacement along a known line per node).
    penalty: the ascended parameters [B, J] -> [B], subtracted from the contrast gain (e.g. a smoothness term).
    Returns (theta [B, J], diverged [B], objective [B] over the contrast at rest, finest level).
    """
    to_model = (lambda th: th) if reparam is None else reparam
    diverged = torch.zeros(theta.shape[0], dtype=torch.bool, device=theta.device)
    gain = torch.ones(theta.shape[0], dtype=theta.dtype, device=theta.device)
    for scale in scales:
        # thinned only where no event-count rule decides which parameters move (active None: the
        # window's translation and homography), so that a patch or node keeps the events it was counted on
        thin = scale < 1.0 and s.coarse_thinning > 0 and active is None
        level_batch = batch.thinned(scale**s.coarse_thinning, _COARSE_FLOOR) if thin else batch
        contrast = _objective(level_batch, model, patch_grid, scale, s.sigma, s.polarity)
        with torch.no_grad():
            ref = contrast(torch.zeros_like(to_model(theta))).clamp_min(1e-30)
        if model == "homography":  # s.lr level pixels in normalised units
            lr = s.lr / max(batch.at_scale(scale)[2:])
        else:  # s.lr level pixels in full-resolution pixels
            lr = s.lr / scale

        def objective(th: Tensor, contrast=contrast, ref=ref) -> Tensor:
            value = contrast(to_model(th)) / ref
            return value if penalty is None else value - penalty(th)

        theta, gain, bad = ascend(
            objective,
            theta,
            steps=s.iterations,
            lr=torch.full_like(theta[0], lr),
            active=active,
            isotropic=model != "homography",
            stop_tol=s.stop_tol,
            groups=batch.groups,
        )
        diverged |= bad
    return theta, diverged, gain


def _search_translation(batch: EventBatch, s: CMaxSettings) -> Tensor:
    """[B, 2] best translation (px per window) among a grid of candidates, at the coarsest level."""
    n_windows = batch.n_windows
    device = batch.xs.device
    if s.multi_start == 1:
        return torch.zeros((n_windows, 2), dtype=torch.float32, device=device)
    sub = batch.subsample(_CANDIDATE_EVENTS)
    scale = _levels(s.levels, batch.height, batch.width)[0]
    xs, ys, h, w = sub.at_scale(scale)
    radius = s.search_radius * max(batch.height, batch.width)
    axis = torch.linspace(-radius, radius, s.multi_start, device=device)
    cand = torch.stack(torch.meshgrid(axis, axis, indexing="xy"), dim=-1).reshape(-1, 2)  # [C, 2]
    c = cand.shape[0]
    # one virtual window b * C + k per (window b, candidate k), each a copy of b's events, in that order
    # (ids sorted: the CPU launch splits over the torch threads at window boundaries)
    lengths = (sub.offsets[1:] - sub.offsets[:-1]).repeat_interleave(c)  # [B C]
    starts = sub.offsets[:-1].repeat_interleave(c)
    ends = torch.cumsum(lengths, 0)
    total = int(ends[-1]) if ends.numel() else 0
    idx = torch.repeat_interleave(starts - (ends - lengths), lengths) + torch.arange(total, device=device)
    wid = torch.repeat_interleave(torch.arange(n_windows * c, device=device, dtype=torch.int32), lengths)
    params = (cand.repeat(n_windows, 1) * scale).contiguous()
    with torch.no_grad():
        iwe = warp_events(
            xs[idx],
            ys[idx],
            sub.tau[idx],
            torch.ones(idx.numel(), device=device),
            wid,
            params,
            model="translation",
            height=h,
            width=w,
        )
        score = iwe_contrast(iwe, s.sigma).view(n_windows, c)
    return cand[score.argmax(dim=1)]


def _homography_from_translation(trans: Tensor, height: int, width: int) -> Tensor:
    """[B, 8] homography velocities equal to the translations [B, 2] (px per window)."""
    h = torch.zeros((trans.shape[0], 8), dtype=trans.dtype, device=trans.device)
    f = float(max(height, width))
    h[:, 2] = trans[:, 0] / f
    h[:, 5] = trans[:, 1] / f
    return h


def _node_stages(nodes: tuple[int, int]) -> list[tuple[int, int]]:
    """Node grids coarse to fine, each axis (n - 1) halving down to 3 (or its own size), ending at ``nodes``."""
    out = [tuple(nodes)]
    while max(out[0]) > 3:
        out.insert(0, tuple(max(2, min(n, (n - 1) // 2 + 1)) if n > 3 else n for n in out[0]))
    return out


def _refine_nodes(theta: Tensor, old: tuple[int, int], new: tuple[int, int]) -> Tensor:
    """[B, 2 R C] node velocities on grid ``old`` resampled onto grid ``new`` (bilinear, so a field
    on a grid whose nodes nest in the new one is carried exactly)."""
    b = theta.shape[0]
    img = theta.view(b, old[0], old[1], 2).permute(0, 3, 1, 2)
    out = torch.nn.functional.interpolate(img, size=new, mode="bilinear", align_corners=True)
    return out.permute(0, 2, 3, 1).reshape(b, 2 * new[0] * new[1]).contiguous()


def _node_support(batch: EventBatch, nodes: tuple[int, int]) -> Tensor:
    """[B, R C] events around each node of each window: the sum of the events' bilinear weights to it
    (the kernel's grid_flow weights at the events' positions)."""
    n = nodes[0] * nodes[1]
    idx, wts = grid_node_weights(batch.xs, batch.ys, batch.height, batch.width, nodes)  # [N, 4]
    out = torch.zeros(batch.n_windows * n, dtype=batch.xs.dtype, device=batch.xs.device)
    out.index_add_(0, (batch.window_ids.long()[:, None] * n + idx).reshape(-1), wts.reshape(-1))
    return out.view(batch.n_windows, n)


def _smoothness(nodes: tuple[int, int], weight: float) -> Callable[[Tensor], Tensor]:
    """theta [B, k R C] (k values per node, row-major) -> [B] weight x mean squared difference of
    neighbouring nodes' values (velocities, k = 2; displacements along their lines, k = 1)."""

    def penalty(theta: Tensor) -> Tensor:
        v = theta.view(theta.shape[0], nodes[0], nodes[1], -1)
        dx = (v[:, :, 1:] - v[:, :, :-1]).pow(2).sum(dim=(1, 2, 3))
        dy = (v[:, 1:] - v[:, :-1]).pow(2).sum(dim=(1, 2, 3))
        edges = nodes[0] * (nodes[1] - 1) + (nodes[0] - 1) * nodes[1]
        return weight * (dx + dy) / edges

    return penalty


def node_positions(nodes: tuple[int, int], height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """([R C] x, [R C] y) float64 pixel positions of a grid's nodes, row-major, border to border
    (x from -0.5 to width - 0.5), where the kernel's grid_flow places them."""
    rows, cols = nodes
    gx, gy = np.meshgrid(
        -0.5 + np.arange(cols) * width / max(cols - 1, 1), -0.5 + np.arange(rows) * height / max(rows - 1, 1)
    )
    return gx.ravel(), gy.ravel()


def _homography_at_nodes(homography: Tensor, trans: Tensor, nodes: tuple[int, int], height: int, width: int) -> Tensor:
    """[B, 2 R C] a fitted homography's displacement over the window at the nodes of a grid, minus
    the window's translation (grid_flow's residual start; the translation where it is undefined)."""
    rows, cols = nodes
    dev = homography.device
    # node_positions, built on the device (no host round trip)
    gx = -0.5 + torch.arange(cols, dtype=torch.float64, device=dev) * width / max(cols - 1, 1)
    gy = -0.5 + torch.arange(rows, dtype=torch.float64, device=dev) * height / max(rows - 1, 1)
    gx, gy = gx[None, :].expand(rows, -1).reshape(-1), gy[:, None].expand(-1, cols).reshape(-1)
    out = _homography_displacement(homography.detach().double(), gx, gy, height, width)  # [B, R C, 2]
    res = torch.where(torch.isfinite(out), out - trans.detach().double()[:, None, :], 0.0)
    return res.reshape(len(res), -1).to(trans)


NodeLines = Callable[[tuple[int, int]], tuple[Tensor, Tensor, Tensor]]
"""nodes (rows, cols) -> (a [B, R C, 2], e [B, R C, 2], ok [B, R C] bool) on the batch's device: each node's
flow over its window is a + d e, d in pixels (``fastev.priors.epipolar.CameraMotion.node_lines``); ok False
where a node has no line (then its whole window is fitted without lines)."""


def _fit_grid(
    sub: EventBatch,
    trans: Tensor,
    homography: Tensor,
    s: CMaxSettings,
    scales: list[float],
    lines: NodeLines | None = None,
) -> tuple[Tensor, Tensor, Tensor | None]:
    """grid_flow's node velocities [B, 2 R C] (px per window; the translation included), diverged [B] and
    the windows fitted on lines ([B] bool; None without ``lines``), refined from a fitted homography on
    node grids from the first of >= 5 nodes per axis up.

    lines: the known line of each node's flow (the camera's motion, ``fastev.priors.epipolar``). A window
    whose every node of every stage has one is fitted on them (``_refine_grid`` with lines); the others
    as without poses."""
    stages = _node_stages(s.grid_nodes)
    stages = [n for n in stages if max(n) >= 5] or stages[-1:]
    if lines is None:
        return (*_refine_grid(sub, trans, homography, s, scales, stages, None), None)
    per_stage = [lines(nodes) for nodes in stages]
    on = torch.stack([ok.all(dim=1) for _, _, ok in per_stage]).all(dim=0)  # [B]
    along = [(a, e) for a, e, _ in per_stage]
    if bool(on.all()) or not bool(on.any()):
        nodes, diverged = _refine_grid(sub, trans, homography, s, scales, stages, along if bool(on.all()) else None)
        return nodes, diverged, on
    out, diverged = (
        torch.zeros((sub.n_windows, 2 * stages[-1][0] * stages[-1][1]), dtype=trans.dtype, device=trans.device),
        torch.zeros_like(on),
    )
    for part, part_lines in ((on, [(a[on], e[on]) for a, e in along]), (~on, None)):
        out[part], diverged[part] = _refine_grid(
            sub.select(part), trans[part], homography[part], s, scales, stages, part_lines
        )
    return out, diverged, on


def _refine_grid(
    sub: EventBatch,
    trans: Tensor,
    homography: Tensor,
    s: CMaxSettings,
    scales: list[float],
    stages: list[tuple[int, int]],
    lines: list[tuple[Tensor, Tensor]] | None,
) -> tuple[Tensor, Tensor]:
    """The node stages of ``_fit_grid`` for windows all fitted one way: free (lines None) or every node
    along its line (``lines``: (a, e) of ``NodeLines`` per stage, every node having one)."""
    moved = sub.translated(trans)
    residual = _homography_at_nodes(homography, trans, stages[0], sub.height, sub.width)
    diverged = torch.zeros(sub.n_windows, dtype=torch.bool, device=trans.device)
    least, smooth = (
        (s.grid_events_per_node, s.grid_smooth) if lines is None else (s.epipolar_events_per_node, s.epipolar_smooth)
    )
    for i, nodes in enumerate(stages):
        if i:
            residual = _refine_nodes(residual, stages[i - 1], nodes)
        # a node with too few events around it keeps the coarser field there (carried exactly)
        active = _node_support(moved, nodes) >= least  # [B, R C]
        level = scales[min(len(scales) - 1, max(0, len(scales) - len(stages) + i + 1))]
        penalty = _smoothness(nodes, smooth) if smooth > 0 else None
        if lines is not None:
            along, reparam = _along_lines(residual, trans, *lines[i])
            if bool(active.any()):
                along, bad, _ = _stage(
                    moved, "grid_flow", nodes, along, s, active, [level], penalty=penalty, reparam=reparam
                )
                diverged |= bad & active.any(dim=1)
            residual = reparam(along).detach()
            continue
        if not bool(active.any()):
            continue
        residual, bad, _ = _stage(
            moved, "grid_flow", nodes, residual, s, active.repeat_interleave(2, dim=1), [level], penalty=penalty
        )
        diverged |= bad & active.any(dim=1)
    n = stages[-1][0] * stages[-1][1]
    return trans.repeat(1, n) + residual, diverged


def _along_lines(
    residual: Tensor,  # [B, 2 R C] node velocities minus the window's translation, px
    trans: Tensor,  # [B, 2] the window's translation, px
    a: Tensor,
    e: Tensor,  # [B, R C, 2] each: every node's line (NodeLines)
) -> tuple[Tensor, Callable[[Tensor], Tensor]]:
    """grid_flow's nodes as displacements d along their lines: (d [B, R C], starting at the coarser field's
    projection onto each line; reparam: d -> residual [B, 2 R C])."""
    b = residual.shape[0]
    start = ((residual.view(b, -1, 2) + trans[:, None, :] - a) * e).sum(dim=-1)

    def reparam(d: Tensor) -> Tensor:
        return (a + d[..., None] * e - trans[:, None, :]).reshape(b, -1)

    return start, reparam


def fit_windows(batch: EventBatch, s: CMaxSettings, lines: NodeLines | None = None) -> FitResult:
    """Fit ``s.model`` to every window of ``batch`` (events on the compute device). ``lines``: grid_flow's
    nodes move along these (the camera's known motion, see ``_fit_grid``); ignored by the other models."""
    sub = batch.subsample(s.max_events)
    scales = _levels(s.levels, batch.height, batch.width)
    # a homography refines the translation on the finest levels anyway: its translation stage stops one
    # level short (on the benchmark scenes: the same flow error in less time)
    tscales = scales[:-1] if s.model in ("homography", "grid_flow") and len(scales) > 1 else scales
    trans, diverged, _ = _stage(sub, "translation", (1, 1), _search_translation(sub, s), s, None, tscales)
    if s.model == "translation":
        return FitResult(trans, diverged)
    if s.model in ("homography", "grid_flow"):
        theta = _homography_from_translation(trans, batch.height, batch.width)
        theta, bad, _ = _stage(sub, "homography", (1, 1), theta, s, None, scales[-MODEL_LEVELS:])
        if s.model == "homography":
            return FitResult(theta, diverged | bad)
        nodes, bad_grid, on_lines = _fit_grid(sub, trans, theta, s, scales, lines)
        return FitResult(torch.cat([trans, nodes], dim=1), diverged | bad | bad_grid, on_lines)
    # patch_flow: per-patch residual translations of the events pre-warped by the window's translation
    crops = sub.translated(trans).patch_crops(s.patch_grid)
    n_patch = s.patch_grid[0] * s.patch_grid[1]
    active = ((crops.offsets[1:] - crops.offsets[:-1]) >= s.min_events)[:, None].expand(-1, 2)
    residual = torch.zeros((crops.n_windows, 2), dtype=trans.dtype, device=trans.device)
    residual, bad, gain = _stage(crops, "translation", (1, 1), residual, s, active, scales[-MODEL_LEVELS:])
    residual = torch.where((gain >= 1.0 + MIN_PATCH_GAIN)[:, None], residual, torch.zeros_like(residual))
    patches = trans.repeat(1, n_patch) + residual.reshape(batch.n_windows, 2 * n_patch)
    return FitResult(torch.cat([trans, patches], dim=1), diverged | bad.view(-1, n_patch).any(dim=1))


def window_iwe(batch: EventBatch, s: CMaxSettings, params: Tensor | None) -> Tensor:
    """[B, H, Wd] float32 IWE of every event of the batch under fitted ``params`` (None: at rest)."""
    model, grid = s.model, s.grid
    if params is None:  # at rest: a translation by zero
        model, params = "translation", torch.zeros((batch.n_windows, 2), device=batch.xs.device)
    elif model in ("patch_flow", "grid_flow"):
        batch = batch.translated(params[:, :2])
        params = params[:, 2:] - params[:, :2].repeat(1, (params.shape[1] - 2) // 2)
    return warp_events(
        batch.xs,
        batch.ys,
        batch.tau,
        torch.ones_like(batch.xs),
        batch.window_ids,
        params.contiguous(),
        model=model,
        height=batch.height,
        width=batch.width,
        patch_grid=grid,
    )


# ----------------------------------------------------------------------------------- flow
def flow_from_params(
    model: str, params: np.ndarray, patch_grid: tuple[int, int], height: int, width: int
) -> np.ndarray:
    """[W, H, Wd, 2] float32 displacement (dx, dy) in pixels over each window, from fitted params;
    zero where the motion is undefined (see :func:`flow_and_defined`)."""
    return flow_and_defined(model, params, patch_grid, height, width)[0]


def flow_and_defined(
    model: str, params: np.ndarray, patch_grid: tuple[int, int], height: int, width: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel flow [W, H, Wd, 2] float32 from fitted params, and where it is defined [W, H, Wd] bool.

    ``flow[w, y, x]`` is where the content at pixel (x, y) at t0 has moved to by t1, minus (x, y):
    the forward optical flow over the window. params: [W, param_count] as ``fit_windows`` gives.
    patch_flow: the flow of the patch holding ``(x, y) + T_REF * g`` (that content's position at
    t_ref); grid_flow: the nodes' bilinear field read there. Homography: the content at q at t0 is at H(1 -
    T_REF)^-1 H(-T_REF) q at t1 (projective). The flow is undefined, and zero, where that map is (singular,
    non-positive depth) and wherever a displacement exceeds ``MAX_FLOW_FRACTION`` x the sensor's longer side
    (content leaving the image by more than its size within one window: the model is outside the
    region it was fitted on, e.g. near a homography's horizon). :func:`window_flow` is the same on tensors
    (on any device).

    >>> flow_from_params("translation", np.array([[3.0, -1.0]]), (1, 1), 8, 8)[0, 1, 1].tolist()
    [3.0, -1.0]
    """
    params = np.asarray(params, dtype=np.float64)
    if params.ndim != 2 or params.shape[1] != param_count(model, patch_grid):
        raise InputError(
            "motion prior", "params", f"[W, {param_count(model, patch_grid)}] for {model}", str(params.shape)
        )
    flow, defined = window_flow(model, torch.from_numpy(params), patch_grid, height, width)
    return flow.numpy(), defined.numpy()


_FLOW_PIXELS = {"cpu": 1 << 21, "cuda": 1 << 25}  # float64 flow work over about this many pixels of windows at a time


def window_flow(
    model: str,
    params: Tensor,  # [W, param_count] fitted motion per window (any float dtype)
    patch_grid: tuple[int, int],
    height: int,
    width: int,
) -> tuple[Tensor, Tensor]:  # flow [W, H, Wd, 2] float32 px, defined [W, H, Wd] bool
    """:func:`flow_and_defined` on the device of ``params``, every window in a few launches (float64 work in
    chunks of windows); no host synchronisation."""
    n, dev = params.shape[0], params.device
    p = params.detach().to(torch.float64)
    bound = MAX_FLOW_FRACTION * max(height, width)
    flow = torch.zeros((n, height, width, 2), dtype=torch.float32, device=dev)
    defined = torch.zeros((n, height, width), dtype=torch.bool, device=dev)
    step = max(1, _FLOW_PIXELS.get(dev.type, _FLOW_PIXELS["cuda"]) // (height * width))
    for a in range(0, n, step):
        raw = _raw_flow_tensor(model, p[a : a + step], patch_grid, height, width)
        # NaN marks where the model's map is undefined; a NaN or infinite square fails the bound too
        ok = raw[..., 0] * raw[..., 0] + raw[..., 1] * raw[..., 1] <= bound * bound
        flow[a : a + step] = raw.masked_fill_(~ok[..., None], 0.0)
        defined[a : a + step] = ok
    return flow, defined


def _raw_flow(model: str, params: np.ndarray, patch_grid: tuple[int, int], height: int, width: int) -> np.ndarray:
    """:func:`_raw_flow_tensor` of numpy params [W, K] (float64 result)."""
    return _raw_flow_tensor(
        model, torch.from_numpy(np.asarray(params, dtype=np.float64)), patch_grid, height, width
    ).numpy()


def _raw_flow_tensor(model: str, params: Tensor, patch_grid: tuple[int, int], height: int, width: int) -> Tensor:
    """The model's displacement [W, H, Wd, 2] float64 at every pixel from float64 ``params`` [W, K], before the
    defined-region check; NaN where a homography's map is undefined (singular, or depth <= 0)."""
    n, dev = params.shape[0], params.device
    if model == "grid_flow":
        return _grid_flow_field(params, patch_grid, height, width)
    if model == "translation":
        return params[:, None, None, :].expand(n, height, width, 2).clone()
    ys = torch.arange(height, dtype=torch.float64, device=dev)
    xs = torch.arange(width, dtype=torch.float64, device=dev)
    if model == "patch_flow":
        rows, cols = patch_grid
        per_patch = params[:, 2:].reshape(n, rows * cols, 2)
        r = torch.clamp(torch.floor((ys[None, :] + T_REF * params[:, 1:2]) * rows / height), 0, rows - 1).long()
        c = torch.clamp(torch.floor((xs[None, :] + T_REF * params[:, 0:1]) * cols / width), 0, cols - 1).long()
        patch = (r[:, :, None] * cols + c[:, None, :]).reshape(n, -1, 1).expand(-1, -1, 2)  # [W, H Wd, 2]
        return per_patch.gather(1, patch).view(n, height, width, 2)
    return _homography_displacement(
        params, xs[None, :].expand(height, -1), ys[:, None].expand(-1, width), height, width
    )


def _grid_flow_field(
    params: Tensor,  # [W, 2 + 2 R C] float64 grid_flow params
    patch_grid: tuple[int, int],
    height: int,
    width: int,
) -> Tensor:  # [W, H, Wd, 2]
    """grid_flow's bilinear node field at every pixel, read at (x, y) + T_REF * g as the Warp kernel
    does. The stencil (``grid_axis_stencil`` per axis) is separable (columns depend on x only, rows on y only), so
    the field is interpolated along x on each node row first ([W, R, Wd, 2]) and then along y: two gathers of an
    image per window instead of grid_node_weights' four-node stencil at every pixel (which made
    loading a cached 999-window prior take most of a minute)."""
    rows, cols = (int(v) for v in patch_grid)
    n, dev = params.shape[0], params.device
    nodes = params[:, 2:].reshape(n, rows, cols, 2)
    x = torch.arange(width, dtype=torch.float64, device=dev)[None, :] + T_REF * params[:, :1]
    y = torch.arange(height, dtype=torch.float64, device=dev)[None, :] + T_REF * params[:, 1:2]
    c0, c1, fx = grid_axis_stencil(x, width, cols)  # [W, Wd]
    r0, r1, fy = grid_axis_stencil(y, height, rows)  # [W, H]
    # whole rows gathered by advanced indexing and weighted in place: the same products and sums as
    # gather() on per-element indices, several times faster on the CPU
    win, rr = torch.arange(n, device=dev)[:, None, None], torch.arange(rows, device=dev)[None, :, None]
    along_x = nodes[win, rr, c0[:, None, :]].mul_((1 - fx)[:, None, :, None])  # [W, R, Wd, 2]
    along_x.add_(nodes[win, rr, c1[:, None, :]].mul_(fx[:, None, :, None]))
    w1 = win[:, :, 0]
    out = along_x[w1, r0].mul_((1 - fy)[:, :, None, None])  # [W, H, Wd, 2]
    return out.add_(along_x[w1, r1].mul_(fy[:, :, None, None]))


def _homography_displacement(
    params: Tensor,  # [W, 8] float64 fitted homographies
    xs: Tensor,  # [...] float64 pixel columns
    ys: Tensor,  # [...] float64 pixel rows
    height: int,
    width: int,
) -> Tensor:
    """[W, *xs.shape, 2] float64 displacement over each window of the content at pixels (xs, ys) at t0
    under fitted homographies ``params``; NaN where the map is undefined (singular, depth <= 0). The map
    from t0 to t1 is H(1 - T_REF)^-1 H(-T_REF) in normalised coordinates, every window's at once."""
    n = params.shape[0]
    f = float(max(width, height))
    cx, cy = width * 0.5, height * 0.5
    a = torch.cat([params, torch.zeros_like(params[:, :1])], dim=1).view(n, 3, 3)
    eye = torch.eye(3, dtype=params.dtype, device=params.device)
    to_ref = eye + T_REF * a  # H(-T_REF): t0 -> t_ref
    from_ref = eye - (1.0 - T_REF) * a  # H(1 - T_REF): t1 -> t_ref
    singular = torch.linalg.det(from_ref).abs() < 1e-12
    safe = torch.where(singular[:, None, None], eye, from_ref)
    m = torch.linalg.inv(safe) @ to_ref  # [W, 3, 3]
    m = m.view(n, *([1] * xs.dim()), 3, 3)
    u, v = (xs - cx) / f, (ys - cy) / f
    p = [u * m[..., i, 0] + v * m[..., i, 1] + m[..., i, 2] for i in range(3)]  # [W, ...] each
    ok = (p[2] > 1e-8) & ~singular.view(n, *([1] * xs.dim()))
    z = torch.where(ok, p[2], 1.0)
    nan = torch.full_like(z, math.nan)
    return torch.stack(
        [torch.where(ok, cx + f * p[0] / z - xs, nan), torch.where(ok, cy + f * p[1] / z - ys, nan)], dim=-1
    )
