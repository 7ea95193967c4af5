"""Contrast maximisation (CMax): fit one motion model per window by gradient ascent on IWE contrast.

For each window [t0, t1) the events are warped to t_ref = t0 with a time normalised by the window
duration, ``tau = (t - t0) / (t1 - t0)`` in [0, 1), so the parameters are "motion per window":

- ``translation`` / ``patch_flow``: pixels of displacement over the whole window;
- ``homography``: the velocity matrix A of ``fastev_kernels.event_warp`` per window (normalised
  image coordinates, ``H(tau) = I - tau A``).

The objective is the variance of the Gaussian-smoothed image of warped events (IWE), maximised
with Adam, all windows of a batch in one ``warp_events`` launch per step, coarse to fine:

1. multi-start: a grid of translation candidates (``multi_start`` per axis, spanning
   +-``search_radius`` x the image size) scored at the coarsest pyramid level; the best per window
   starts the ascent, so fast motion is not trapped in the local maximum at rest;
2. translation ascent over the pyramid (``levels`` levels, 1/2^(levels-1) ... 1 resolution);
3. the final model (homography or patch_flow), initialised from the translation, over the pyramid.
   A patch holding fewer than ``min_events`` events keeps the window's translation.

At each level the best iterate is kept. A window whose objective turns non-finite is frozen at its
best iterate; a window whose last objective fell below ``COLLAPSE`` x its best is "diverged" (its
best iterate is still used). ``flow_from_params`` turns parameters into per-pixel displacement.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np
import torch
from torch import Tensor

from fastev_kernels.event_warp import MODELS, iwe_contrast, param_count, warp_events

from ..errors import InputError

__all__ = ["CMaxSettings", "EventBatch", "FitResult", "fit_windows", "ascend", "flow_from_params", "COLLAPSE"]

T_REF = 0.5              # reference time of the warp, as a fraction of the window (middle)
MODEL_LEVELS = 2         # the final model is fitted on the finest MODEL_LEVELS pyramid levels
COLLAPSE = 0.5            # last / best contrast below this -> the window diverged
_CANDIDATE_EVENTS = 4096  # events per window scored for each multi-start candidate
_ADAM_BETAS = (0.9, 0.999)
_ADAM_EPS = 1e-12
_MIN_LEVEL_PX = 32       # coarsest pyramid level keeps at least this many pixels on its short side
_LR_FLOOR = 0.05          # cosine decay of the step from lr to lr * _LR_FLOOR over each level


@dataclass(frozen=True)
class CMaxSettings:
    """Every setting of the motion prior (the single place where their defaults live).

    model: "patch_flow" (default, chosen by measurement on a parallax stream), "homography" or
        "translation".
    patch_grid: (rows, cols) of flow patches for patch_flow.
    iterations: Adam steps per pyramid level and stage.
    lr: Adam step in pixels of the current pyramid level (homography: the equivalent in
        normalised units, lr / level focal length).
    sigma: Gaussian smoothing of the IWE in pixels of the current level.
    min_events: fewer events in a window -> no prior (valid False); fewer in a patch -> the patch
        keeps the window's translation.
    multi_start: translation candidates per axis at the coarsest level (1: start at rest).
    search_radius: candidates span +- this fraction of max(width, height) pixels per window.
    levels: pyramid levels (3: 1/4, 1/2, 1 resolution).
    max_events: events per window the optimiser uses (a fixed-stride subsample above that); the
        density and the final IWE always use every event.
    batch_windows: windows per launch (does not change the result).
    """

    model: str = "patch_flow"
    patch_grid: tuple[int, int] = (4, 4)
    iterations: int = 100
    lr: float = 0.5
    sigma: float = 1.0
    min_events: int = 100
    multi_start: int = 7
    search_radius: float = 0.25
    levels: int = 3
    max_events: int = 200_000
    batch_windows: int = 64

    def __post_init__(self) -> None:
        object.__setattr__(self, "patch_grid", tuple(int(v) for v in self.patch_grid))
        where = "priors config"
        if self.model not in MODELS:
            raise InputError(where, "model", f"one of {MODELS}", repr(self.model))
        if len(self.patch_grid) != 2 or min(self.patch_grid) < 1:
            raise InputError(where, "patch_grid", "two positive integers (rows, cols)", str(self.patch_grid))
        for name in ("iterations", "min_events", "multi_start", "levels", "max_events", "batch_windows"):
            if int(getattr(self, name)) < 1:
                raise InputError(where, name, "a positive integer", str(getattr(self, name)))
        for name in ("lr", "search_radius"):
            if not float(getattr(self, name)) > 0:
                raise InputError(where, name, "a positive number", str(getattr(self, name)))
        if not float(self.sigma) >= 0:
            raise InputError(where, "sigma", "a number >= 0", str(self.sigma))

    def result_settings(self) -> dict:
        """The settings that change the result (for cache keys): all but batch_windows."""
        d = asdict(self)
        d.pop("batch_windows")
        d["patch_grid"] = list(self.patch_grid)
        return d


@dataclass
class EventBatch:
    """The events of B windows on one device.

    xs, ys: [N] float32 pixels; tau: [N] float32 time relative to the window's reference time, in
    window durations ((t - t0) / (t1 - t0) - T_REF); window_ids: [N] int32 in [0, n_windows);
    offsets: [n_windows + 1] int64 start of each window's run when the events are grouped by
    window (window b owns events offsets[b]:offsets[b + 1]), else None.
    """

    xs: Tensor
    ys: Tensor
    tau: Tensor
    window_ids: Tensor
    n_windows: int
    height: int
    width: int
    offsets: Tensor | None = None

    def subsample(self, per_window: int) -> "EventBatch":
        """At most ``per_window`` events of each window, by a fixed stride (deterministic)."""
        if self.offsets is None:
            raise ValueError("subsample needs events grouped by window (offsets)")
        counts = self.offsets[1:] - self.offsets[:-1]
        if int(counts.max()) <= per_window:
            return self
        stride = torch.clamp(torch.ceil(counts.double() / per_window), min=1).long()
        wid = self.window_ids.long()
        rank = torch.arange(self.xs.numel(), device=self.xs.device) - self.offsets[wid]
        keep = rank % stride[wid] == 0
        offsets = torch.zeros_like(self.offsets)
        offsets[1:] = torch.cumsum(torch.bincount(wid[keep], minlength=self.n_windows), 0)
        return EventBatch(self.xs[keep], self.ys[keep], self.tau[keep], self.window_ids[keep],
                          self.n_windows, self.height, self.width, offsets)

    def by_patch(self, patch_grid: tuple[int, int]) -> "EventBatch":
        """The same events with one "window" per (window, patch): id = window * P + patch.

        The patch of an event is that of its original position, as in the patch_flow kernel.
        """
        rows, cols = patch_grid
        r = torch.clamp(torch.floor(self.ys * rows / self.height), 0, rows - 1).long()
        c = torch.clamp(torch.floor(self.xs * cols / self.width), 0, cols - 1).long()
        wid = self.window_ids.long() * (rows * cols) + r * cols + c
        return EventBatch(self.xs, self.ys, self.tau, wid.to(torch.int32), self.n_windows * rows * cols,
                          self.height, self.width)

    def counts(self) -> Tensor:
        """[n_windows] int64 events per window."""
        return torch.bincount(self.window_ids.long(), minlength=self.n_windows)

    def at_scale(self, scale: float) -> tuple[Tensor, Tensor, int, int]:
        """Event coordinates and image size at a pyramid level (pixel centres kept aligned)."""
        if scale == 1.0:
            return self.xs, self.ys, self.height, self.width
        h = max(1, int(round(self.height * scale)))
        w = max(1, int(round(self.width * scale)))
        return (self.xs + 0.5) * scale - 0.5, (self.ys + 0.5) * scale - 0.5, h, w


@dataclass
class FitResult:
    params: Tensor    # [B, K] float32 motion per window (see module docstring)
    diverged: Tensor  # [B] bool


def ascend(objective: Callable[[Tensor], Tensor], theta: Tensor, *, steps: int, lr: Tensor,
           active: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Maximise ``objective(theta)`` ([B] values, one per row of ``theta`` [B, K]) by Adam ascent.

    lr: [K] step per parameter (cosine-decayed to 5 % over the steps); active: [B, K] bool, the
    entries allowed to move. Rows are independent. Returns (best theta [B, K], best value [B],
    diverged [B] bool): a row whose value or gradient turns non-finite is frozen at its best iterate
    and marked diverged, as is a row whose last value fell below ``COLLAPSE`` x its best.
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
    for i in range(steps):
        th = theta.clone().requires_grad_(True)
        val = objective(th)
        (grad,) = torch.autograd.grad(val.sum(), th)
        val = val.detach()
        ok = torch.isfinite(val) & torch.isfinite(grad).all(dim=1) & torch.isfinite(theta).all(dim=1)
        frozen |= ~ok
        better = ok & ~frozen & (val > best_val)
        best = torch.where(better[:, None], theta, best)
        best_val = torch.where(better, val, best_val)
        last_val = torch.where(frozen, torch.full_like(val, math.nan), val)
        if i == steps - 1:
            break
        grad = torch.where(move & ~frozen[:, None], grad, torch.zeros_like(grad))
        m = b1 * m + (1 - b1) * grad
        v = b2 * v + (1 - b2) * grad * grad
        mh = m / (1 - b1 ** (i + 1))
        vh = v / (1 - b2 ** (i + 1))
        decay = _LR_FLOOR + (1 - _LR_FLOOR) * 0.5 * (1 + math.cos(math.pi * i / max(1, steps - 1)))
        theta = theta + (lr * decay) * mh / (torch.sqrt(vh) + _ADAM_EPS)
        theta = torch.where(frozen[:, None], best, theta)
    collapsed = torch.isfinite(last_val) & (last_val < COLLAPSE * best_val)
    return best, best_val, frozen | collapsed


# ----------------------------------------------------------------------------------- the fit
def _levels(n: int, height: int, width: int) -> list[float]:
    """Pyramid scales, coarse to fine: up to ``n`` halvings that keep the short side >= _MIN_LEVEL_PX."""
    out = [1.0]
    while len(out) < n and min(height, width) * out[0] * 0.5 >= _MIN_LEVEL_PX:
        out.insert(0, out[0] * 0.5)
    return out


def _kernel_scale(model: str, k: int, scale: float, device: torch.device) -> Tensor:
    """Multiplier from optimiser parameters (full-resolution units) to kernel parameters at a level."""
    return torch.full((k,), 1.0 if model == "homography" else scale, dtype=torch.float32, device=device)


def _lr(model: str, k: int, s: CMaxSettings, height: int, width: int, scale: float, device) -> Tensor:
    """Adam step per parameter: ``s.lr`` pixels of the level, in each parameter's own unit."""
    if model == "homography":
        return torch.full((k,), s.lr / max(height, width), dtype=torch.float32, device=device)
    return torch.full((k,), s.lr / scale, dtype=torch.float32, device=device)


def _contrast_fn(xs: Tensor, ys: Tensor, batch: EventBatch, height: int, width: int, model: str,
                 kscale: Tensor, sigma: float, ones: Tensor, ref: Tensor | None) -> Callable[[Tensor], Tensor]:
    """theta [B, K] -> [B] IWE contrast at one level (relative to ``ref`` when given)."""
    def objective(theta: Tensor) -> Tensor:
        iwe = warp_events(xs, ys, batch.tau, ones, batch.window_ids, theta * kscale, model=model,
                          height=height, width=width)
        c = iwe_contrast(iwe, sigma)
        return c if ref is None else c / ref
    return objective


def _stage(batch: EventBatch, model: str, theta: Tensor, s: CMaxSettings, active: Tensor | None,
           scales: list[float]) -> tuple[Tensor, Tensor]:
    """Ascent of a translation or homography per window over pyramid ``scales``, coarse to fine.

    Returns (theta [B, K], diverged [B]).
    """
    k = theta.shape[1]
    ones = torch.ones_like(batch.xs)
    diverged = torch.zeros(theta.shape[0], dtype=torch.bool, device=theta.device)
    for scale in scales:
        xs, ys, h, w = batch.at_scale(scale)
        kscale = _kernel_scale(model, k, scale, theta.device)
        with torch.no_grad():
            ref = _contrast_fn(xs, ys, batch, h, w, model, kscale, s.sigma, ones, None)(
                torch.zeros_like(theta)).clamp_min(1e-20)
        objective = _contrast_fn(xs, ys, batch, h, w, model, kscale, s.sigma, ones, ref)
        theta, _, bad = ascend(objective, theta, steps=s.iterations,
                               lr=_lr(model, k, s, h, w, scale, theta.device), active=active)
        diverged |= bad
    return theta, diverged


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
    cand = torch.stack(torch.meshgrid(axis, axis, indexing="xy"), dim=-1).reshape(-1, 2)   # [C, 2]
    c = cand.shape[0]
    n = xs.numel()
    rep = lambda t: t.repeat(c)  # noqa: E731  (candidate-major copies of the events)
    wid = (sub.window_ids.long()[None, :] * c + torch.arange(c, device=device)[:, None]).reshape(-1)
    params = (cand[None, :, :].expand(n_windows, c, 2).reshape(-1, 2) * scale).contiguous()
    with torch.no_grad():
        iwe = warp_events(rep(xs), rep(ys), rep(sub.tau), torch.ones(n * c, device=device),
                          wid.to(torch.int32), params, model="translation", height=h, width=w)
        score = iwe_contrast(iwe, s.sigma).view(n_windows, c)
    return cand[score.argmax(dim=1)]


def _homography_from_translation(trans: Tensor, height: int, width: int) -> Tensor:
    """[B, 8] homography velocities equal to the translations [B, 2] (px per window)."""
    h = torch.zeros((trans.shape[0], 8), dtype=trans.dtype, device=trans.device)
    f = float(max(height, width))
    h[:, 2] = trans[:, 0] / f
    h[:, 5] = trans[:, 1] / f
    return h


def fit_windows(batch: EventBatch, s: CMaxSettings) -> FitResult:
    """Fit ``s.model`` to every window of ``batch`` (events grouped by window, on the compute device)."""
    sub = batch.subsample(s.max_events)
    scales = _levels(s.levels, batch.height, batch.width)
    trans, diverged = _stage(sub, "translation", _search_translation(sub, s), s, None, scales)
    if s.model == "translation":
        return FitResult(trans, diverged)
    if s.model == "homography":
        theta = _homography_from_translation(trans, batch.height, batch.width)
        theta, bad = _stage(sub, "homography", theta, s, None, scales[-MODEL_LEVELS:])
        return FitResult(theta, diverged | bad)
    # patch_flow: each patch's events on their own image, so that a patch cannot gain contrast by
    # piling its events onto another patch's edges; patches with few events keep the translation
    patches = sub.by_patch(s.patch_grid)
    n_patch = s.patch_grid[0] * s.patch_grid[1]
    theta = trans.repeat_interleave(n_patch, dim=0)                                  # [B * P, 2]
    active = (patches.counts() >= s.min_events)[:, None].expand(-1, 2)
    theta, bad = _stage(patches, "translation", theta, s, active, scales[-MODEL_LEVELS:])
    return FitResult(theta.reshape(batch.n_windows, 2 * n_patch), diverged | bad.view(-1, n_patch).any(dim=1))


# ----------------------------------------------------------------------------------- flow
def flow_from_params(model: str, params: np.ndarray, patch_grid: tuple[int, int], height: int,
                     width: int) -> np.ndarray:
    """[W, H, Wd, 2] float32 displacement (dx, dy) in pixels over each window, from fitted params.

    ``flow[w, y, x]`` is where the content at pixel (x, y) at t0 has moved to by t1, minus (x, y):
    the forward optical flow over the window. params: [W, K] as returned by ``fit_windows``.
    Homography: the content at q at t0 is at H(1)^-1 q at t1 (projective); a pixel whose
    image under H(1)^-1 is undefined (singular H or non-positive depth) gets zero flow.
    """
    params = np.asarray(params, dtype=np.float64)
    n = params.shape[0]
    if params.shape[1] != param_count(model, patch_grid):
        raise InputError("motion prior", "params", f"[W, {param_count(model, patch_grid)}] for {model}",
                         str(params.shape))
    out = np.zeros((n, height, width, 2), dtype=np.float32)
    if model == "translation":
        out[:] = params[:, None, None, :]
        return out
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    if model == "patch_flow":
        rows, cols = patch_grid
        r = np.clip(np.floor(ys * rows / height), 0, rows - 1).astype(np.int64)
        c = np.clip(np.floor(xs * cols / width), 0, cols - 1).astype(np.int64)
        patch = r * cols + c
        per_patch = params.reshape(n, rows * cols, 2)
        out[:] = per_patch[:, patch, :]
        return out
    f = float(max(width, height))
    cx, cy = width * 0.5, height * 0.5
    q = np.stack([(xs - cx) / f, (ys - cy) / f, np.ones_like(xs)], axis=-1)      # [H, Wd, 3]
    for i in range(n):
        h = params[i]
        a = np.array([[h[0], h[1], h[2]], [h[3], h[4], h[5]], [h[6], h[7], 0.0]])
        m1 = np.eye(3) - (1.0 - T_REF) * a
        m0 = np.eye(3) + T_REF * a
        if abs(np.linalg.det(m1)) < 1e-12:
            continue
        p = q @ (np.linalg.inv(m1) @ m0).T
        ok = p[..., 2] > 1e-8
        z = np.where(ok, p[..., 2], 1.0)
        dx = np.where(ok, cx + f * p[..., 0] / z - xs, 0.0)
        dy = np.where(ok, cy + f * p[..., 1] / z - ys, 0.0)
        out[i, ..., 0] = dx
        out[i, ..., 1] = dy
    return out
