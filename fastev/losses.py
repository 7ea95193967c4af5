"""The losses of PAEv3d on top of EventNeRF's event loss.

Notation: I is a rendered display value in [0, 1]; L = log(I^gamma + eps) its log intensity as the
event camera sees it; E(u) = C * sum(p) the accumulated polarity of a window at pixel u.
"""

from __future__ import annotations

import torch

from fastev_kernels.patch_grad import patch_gradient

__all__ = [
    "log_intensity",
    "pixel_offsets",
    "event_target",
    "threshold_offset_penalty",
    "event_loss",
    "masked_mean",
    "gradient_loss",
    "geometry_loss",
    "flow_inverse_distance",
    "inverse_distance_table",
    "opacity_threshold",
    "distortion_loss",
    "EVENTNERF_CHANNELS",
    "ldist_balance",
]

#: colour channels EventNeRF's event loss averages over, for mono events too (each with the same target)
EVENTNERF_CHANNELS = 3


def log_intensity(intensity: torch.Tensor, gamma: float, eps: float) -> torch.Tensor:
    """log(I^gamma + eps), I clamped to >= 0 (any shape)."""
    return torch.log(intensity.clamp(min=0) ** gamma + eps)


def pixel_offsets(
    counts: torch.Tensor,  # [R] accumulated polarity sum(p) of each pixel's window
    pixel_log_c: torch.Tensor,  # [2, H, W] per-pixel log threshold offsets: [0] C+, [1] C-
    y: torch.Tensor,
    x: torch.Tensor,  # [R] int64 rows and columns of the pixels
) -> torch.Tensor:
    """[R] each pixel's log offset for its window: C+'s where the net polarity is positive, C-'s
    where it is negative (a pixel's events over a window mostly share one sign; with no net polarity
    the offset multiplies nothing)."""
    return pixel_log_c[(counts < 0).long(), y, x]


def event_target(
    counts: torch.Tensor,  # [R] accumulated polarity sum(p) of each pixel's window
    log_c: torch.Tensor,  # [] log of the sensor's contrast threshold C
    offsets: torch.Tensor | None = None,  # [R] per-pixel log offsets (pixel_offsets), or None
) -> torch.Tensor:
    """[R] E(u) = C(u) * sum(p), in log-intensity units, C(u) = C * exp(offset) (C without offsets)."""
    return torch.exp(log_c if offsets is None else log_c + offsets) * counts


def threshold_offset_penalty(
    counts: torch.Tensor,  # [R] accumulated polarity of each pixel's window
    offsets: torch.Tensor,  # [R] the log offsets the event target used
) -> torch.Tensor:
    """[] mean square of the offsets on pixels with non-zero net polarity (0 when there are none),
    which pulls each pixel's threshold back to the sensor's C where the events say nothing about it."""
    ev = (counts != 0).to(offsets.dtype)
    return (offsets.square() * ev).sum() / ev.sum().clamp(min=1.0)


def event_loss(
    log_start: torch.Tensor,  # [R] L at the window's start pose
    log_end: torch.Tensor,  # [R] L at the window's end pose
    target: torch.Tensor,  # [R] C * accumulated polarity of the window
    lower_bound: torch.Tensor | None = None,  # [R] bool: windows whose target only bounds the change
) -> torch.Tensor:
    """EventNeRF's event loss: MSE between the rendered log difference and the events. Where
    ``lower_bound`` is set and the target is non-zero (a pixel whose refractory period may have hidden
    crossings), only a change smaller than the target in its direction is penalised: the lost
    crossings can only have added to it."""
    r = log_end - log_start - target
    if lower_bound is not None:
        r = torch.where(lower_bound & (r * target > 0), 0.0, r)
    return torch.mean(r**2)


def distortion_loss(
    weights: torch.Tensor,  # [R, S] compositing weights of the samples
    edges: torch.Tensor,  # [R, S+1] interval ends: sample i covers [edges[i], edges[i+1]], sorted
) -> torch.Tensor:  # [R] in the unit of ``edges``
    """mip-NeRF 360's distortion loss of each ray (EventNeRF's ``ldist``):
    sum_ij w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 d_i, with m_i the middle and d_i the length of
    sample i's interval. The double sum is taken in O(S) over the sorted middles (each pair once,
    twice over): sum_i w_i (m_i W_<i - (w m)_<i), W_<i and (w m)_<i exclusive prefix sums; the
    O(S^2) form would hold 192 x 192 products per ray."""
    mids = 0.5 * (edges[:, 1:] + edges[:, :-1])
    lengths = edges[:, 1:] - edges[:, :-1]
    w_before = torch.cumsum(weights, dim=-1) - weights
    wm = weights * mids
    wm_before = torch.cumsum(wm, dim=-1) - wm
    pairs = 2.0 * (weights * (mids * w_before - wm_before)).sum(-1)
    return pairs + (weights * weights * lengths).sum(-1) / 3.0


def ldist_balance(channels: int) -> float:
    """The factor on the distortion loss's weight that keeps EventNeRF's balance against the event loss.
    EventNeRF's event loss averages each pixel's squared error over 3 colour channels; on a colour
    (RGGB mosaic) scene two of them are masked to 0, so its event loss is 1/3 of fastev's per-pixel one
    and its ``ldist_reg`` weighs 3x as much against it. On mono events all 3 channels carry the pixel's
    error: the same scale as fastev's one channel."""
    return float(EVENTNERF_CHANNELS) if channels == EVENTNERF_CHANNELS else 1.0


def gradient_loss(
    log_patches: torch.Tensor,  # [P, n, n] L at the window's start, laid out as patches;
    # [P, n, n, C] every channel's L, with ``channel``
    flow: torch.Tensor,  # [P, n, n, 2] prior displacement over the window, pixels (dx, dy)
    target: torch.Tensor,  # [P, n, n] C * accumulated polarity
    valid: torch.Tensor | None = None,  # [P] bool: patches whose window has a motion prior
    max_flow_px: float | None = None,
    min_flow_px: float = 0.0,
    lower_bound: torch.Tensor | None = None,  # [P, n, n] bool: targets that only bound the change
    channel: torch.Tensor | None = None,  # [P, n, n] int64 channel each pixel sees (colour)
) -> torch.Tensor:
    """The linearised event generation model: E(u) ~ -grad L(u) . v(u) dt (L1).

    grad L is the finite difference inside each rendered patch (Taichi kernel). With ``channel`` (a
    colour sensor) the gradient is taken in every channel and each pixel's own channel compared with
    its events: neighbours in a Bayer mosaic see other channels, so a difference of the pixels' own
    values would be a colour difference, not an image gradient. Only pixels whose displacement over the window is at
    least ``min_flow_px`` and at most ``max_flow_px`` pixels count (None: no upper bound); ``lower_bound`` as in
    :func:`event_loss`. The model is a first-order expansion; on the simulator's ground truth it predicts the events
    worse than "no events" beyond a few pixels, and below about one pixel, where a displacement makes at most one
    quantised event (``tools/check_event_model.py``).
    """
    # squeeze, not [..., 0]: the same values, and its backward is a view, not a new tensor of zeros
    if channel is None:
        gx, gy = (g.squeeze(-1) for g in patch_gradient(log_patches.unsqueeze(-1).contiguous()))
    else:
        gx, gy = (g.gather(-1, channel[..., None]).squeeze(-1) for g in patch_gradient(log_patches.contiguous()))
    # the prediction is -(grad L . v): its residual pred - target is -(grad L . v + target), negated exactly
    miss = gx * flow[..., 0] + gy * flow[..., 1] + target  # [P, n, n] target - pred
    err = miss.abs()
    if lower_bound is not None:  # as event_loss: an overshoot in the target's direction is not penalised
        err = torch.where(lower_bound & (miss * target < 0), 0.0, err)
    keep = None if valid is None else valid[:, None, None].expand_as(err)
    if max_flow_px is not None or min_flow_px > 0:
        speed = flow.norm(dim=-1)  # [P, n, n] displacement over the window, pixels
        if max_flow_px is not None:
            keep = _and(keep, speed <= max_flow_px)
        if min_flow_px > 0:
            keep = _and(keep, speed >= min_flow_px)
    if keep is None:  # every pixel counts: masked_mean's sum over the count, without a mask of ones
        return err.sum() / max(err.numel(), 1)
    return masked_mean(err, keep)


def _and(a: torch.Tensor | None, b: torch.Tensor) -> torch.Tensor:  # [...] bool masks (a None: all true)
    """a & b, b itself where there is no a (no mask of ones to start from)."""
    return b if a is None else a & b


def masked_mean(
    values: torch.Tensor,  # [...] float
    keep: torch.Tensor,  # [...] bool, the entries that count
) -> torch.Tensor:  # [] the mean over kept entries; 0 (in the graph, zero gradient) when none is kept
    """``values[keep].mean()`` without reading ``keep`` on the host (a mask's indexing waits for the device).

    The entries left out pass no value and no gradient, as indexing leaves them out."""
    kept = torch.where(keep, values, 0.0)  # a scalar: no tensor of zeros the size of values
    return kept.sum() / keep.sum().clamp(min=1)


def geometry_loss(
    flow_signal: torch.Tensor,  # [R] s at event rays: |prior flow| (px over the ray's window) or
    # flow_inverse_distance's value (any positive scale per window); NaN or <= 0: the ray is left out
    depth: torch.Tensor,  # [R] rendered depth, metres (> 0)
    opacity: torch.Tensor,  # [R] accumulated opacity AO of the rays
    threshold: float,
    windows: torch.Tensor | None = None,  # [R] int64 window of each ray (None: one window)
    n_windows: int | None = None,
    rays: torch.Tensor | None = None,  # [R] bool: the rays that take part (None: all)
) -> torch.Tensor:
    """L1 between s / max s and D_min / D over rays with AO >= threshold and s > 0.

    s is the flow side: PAEv3d's flow magnitude |F|, proportional to inverse depth under a locally
    translating camera, or the inverse distance the flow implies once the camera's rotation is
    removed (:func:`flow_inverse_distance`). Both sides are normalised, so the unknown scale drops
    out. The normalisation is per window: s scales with the window's duration and its camera motion,
    so rays of windows of different lengths share no scale (pooling them would ask a short window's
    rays to be far away). A window with fewer than two kept rays adds nothing.

    ``n_windows`` (more than the largest window index) lets the per-window maxima and minima go into
    buffers of that size; None finds the windows present with ``torch.unique``, which waits for the
    device. ``rays`` leaves rays out as indexing all inputs with it would, without that wait either.
    """
    keep = (opacity >= threshold) & (flow_signal > 0) & (depth > 1e-6)
    if rays is not None:
        keep &= rays
    wid = torch.zeros_like(flow_signal, dtype=torch.int64) if windows is None else windows.long()
    if n_windows is None:
        wid = torch.unique(wid, return_inverse=True)[1]
        n_windows = int(wid.max()) + 1 if wid.numel() else 1
    count = torch.zeros(n_windows, dtype=torch.int64, device=wid.device).scatter_add_(0, wid, keep.long())
    use = keep & (count.index_select(0, wid) >= 2)
    # left-out rays take values that reach no maximum or minimum, and pass no gradient (their inputs may be NaN)
    f = torch.where(use, flow_signal, 0.0)
    d = torch.where(use, depth, float("inf"))
    # in place on the new buffers: no copy of them first
    f_max = torch.zeros(n_windows, dtype=f.dtype, device=f.device).scatter_reduce_(0, wid, f, "amax")
    d_min = torch.full((n_windows,), float("inf"), dtype=d.dtype, device=d.device)
    d_min.scatter_reduce_(0, wid, d.detach(), "amin")
    # a left-out ray's term may be 0 / 0 or inf / inf: masked_mean leaves it out, the wheres above its gradient
    return masked_mean((f / f_max.index_select(0, wid) - d_min.index_select(0, wid) / d).abs(), use)


def flow_inverse_distance(
    flow: torch.Tensor,  # [..., R, 2] displacement over the window at the ray's pixel, pixels
    dirs_cam: torch.Tensor,  # [..., R, 3] unit ray direction of the pixel, camera frame (OpenCV)
    pose0: torch.Tensor,  # [..., R, 4, 4] camera-to-world at the window's start (OpenCV axes)
    pose1: torch.Tensor,  # [..., R, 4, 4] camera-to-world at its end
    fx: float,
    fy: float,  # focal lengths, pixels
) -> torch.Tensor:  # [..., R] inverse distance up to one scale per window, >= 0; NaN: none
    """The inverse distance along the ray that a flow implies, once the known camera rotation is removed.

    A point at distance rho along the unit direction d at the start moves to X1 = rho R d + t in the
    end camera (R = R1^T R0, t = R1^T (c0 - c1)). Its image splits into the rotation's part,
    the projection of R d (independent of depth), and the translation's, to first order
    (1 / rho) g with g = (fx (t_x - a t_z), fy (t_y - b t_z)) / r_z, r = R d, (a, b) = (r_x, r_y) / r_z.
    The returned value is the least-squares 1 / rho of the flow minus the rotation's part along g,
    clamped at 0; NaN where |g| is below 1e-3 of the largest |g| along the last dimension (a ray through
    the epipole, whose flow says nothing about its depth) or the rotated ray points backwards.

    The inputs broadcast against each other: [R] rays of a batch, each with its own poses, compare |g| with
    the batch's largest; a window's pixels as a row ([W, P] rays: flow [W, P, 2], dirs_cam [P, 3], poses
    [W, 1, 4, 4]) with that window's largest (:func:`inverse_distance_table`), without a pose per pixel.

    This is what PAEv3d's geometry loss assumes |F| to be ("flow magnitude proportional to inverse
    depth", true for a camera that only translates sideways). For a camera that turns to keep the
    object in view (an orbit), |F| ~ |1/D - 1/D_fixated| instead, and the raw magnitude asks for
    depths far from the true ones (``tools/check_geometry_prior.py``). Lens distortion is ignored here.
    """
    R0, R1t = pose0[..., :3, :3], pose1[..., :3, :3].transpose(-1, -2)
    rel = _times(R1t[..., None, :, :], R0.transpose(-1, -2)).transpose(-1, -2)  # [..., 3, 3] R1^T R0, by column
    t = _times(R1t, pose0[..., :3, 3] - pose1[..., :3, 3])  # [..., 3] R1^T (c0 - c1)
    r = _times(rel, dirs_cam)  # [..., R, 3]
    ok = r[..., 2] > 1e-6
    rz = torch.where(ok, r[..., 2], 1.0)
    a, b = r[..., 0] / rz, r[..., 1] / rz
    # the start pixel's normalised position: flow is measured from there, the rotation moves it to (a, b)
    z0 = dirs_cam[..., 2].clamp(min=1e-6)
    rot_flow = torch.stack([fx * (a - dirs_cam[..., 0] / z0), fy * (b - dirs_cam[..., 1] / z0)], dim=-1)
    g = torch.stack([fx * (t[..., 0] - a * t[..., 2]), fy * (t[..., 1] - b * t[..., 2])], dim=-1) / rz[..., None]
    g2 = (g * g).sum(dim=-1)
    if g2.shape[-1]:
        ok &= g2 > (1e-3**2) * g2.amax(dim=-1, keepdim=True).clamp(min=1e-30)
    inv = ((flow - rot_flow) * g).sum(dim=-1) / g2.clamp(min=1e-30)
    return torch.where(ok, inv.clamp(min=0.0), float("nan"))


def _times(
    m: torch.Tensor,  # [..., 3, 3] matrices
    v: torch.Tensor,  # [..., 3] vectors (broadcast against m's leading dimensions)
) -> torch.Tensor:  # [..., 3]
    """m @ v as products and sums in a fixed order: the same bits for any batch shape (a matmul's
    blocking follows the shape, so a table's chunks would round differently)."""
    return m[..., :, 0] * v[..., 0:1] + m[..., :, 1] * v[..., 1:2] + m[..., :, 2] * v[..., 2:3]


def inverse_distance_table(
    flow: torch.Tensor,  # [W, H, Wd, 2] displacement over each window at each pixel, pixels (float16 or 32)
    dirs_cam: torch.Tensor,  # [H, Wd, 3] unit ray direction of each pixel, camera frame (OpenCV)
    start_poses: torch.Tensor,  # [W, 4, 4] camera-to-world at each window's start (OpenCV axes)
    end_poses: torch.Tensor,  # [W, 4, 4] camera-to-world at its end
    fx: float,
    fy: float,
    chunk_rays: int = 1 << 22,
) -> torch.Tensor:  # [W, H, Wd] float16 in [0, 1]; NaN: none
    """:func:`flow_inverse_distance` at every pixel of every window, for the geometry loss to gather from.

    A window's rays share one camera motion, so the epipole's rule compares |g| with the largest of the
    window's own pixels (not of a step's batch, which has no meaning for a table). Each window's values
    are divided by their largest finite one (none: by 1) and stored as float16: the geometry loss divides
    every window's values by their largest (s / max s), so a positive scale per window changes nothing,
    and values in [0, 1] keep float16's relative precision of 2^-11 at half float32's memory.

    Args:
        flow: the motion prior's displacement over each window, pixels.
        dirs_cam: the pixels' unit camera-frame directions.
        start_poses, end_poses: each window's camera-to-world at its start and end.
        fx, fy: focal lengths, pixels.
        chunk_rays: rays computed at once (whole windows, at least one): bounds the temporaries' memory
            (about 100 bytes a ray) with a few dozen launches a chunk.

    Returns:
        [W, H, Wd] float16 on flow's device: each window's inverse distances over their largest; NaN where
        :func:`flow_inverse_distance` gives none.
    """
    W, H, Wd = flow.shape[:3]
    P = H * Wd
    dirs = dirs_cam.reshape(P, 3).float()
    table = torch.empty((W, P), dtype=torch.float16, device=flow.device)
    step = max(1, chunk_rays // max(P, 1))
    for w0 in range(0, W, step):
        w1 = min(W, w0 + step)
        s = flow_inverse_distance(  # [w, P] one pose pair per window, broadcast over its pixels
            flow[w0:w1].reshape(w1 - w0, P, 2).float(),
            dirs,
            start_poses[w0:w1, None].float(),
            end_poses[w0:w1, None].float(),
            fx,
            fy,
        )
        top = torch.where(s.isfinite(), s, 0.0).amax(dim=1, keepdim=True)  # [w, 1]
        table[w0:w1] = s / torch.where(top > 0, top, 1.0)
    return table.reshape(W, H, Wd)


def opacity_threshold(step: int, maximum: float, warmup_steps: int) -> float:
    """The opacity gate: ramps linearly from 0 to ``maximum`` over ``warmup_steps`` steps."""
    if warmup_steps <= 0:
        return float(maximum)
    return float(maximum) * min(1.0, step / warmup_steps)
