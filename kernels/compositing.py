"""Volume compositing of packed ray samples (emission-absorption), forward and backward in Taichi.

For the samples ``i`` of one ray, in order: ``tau_i = sigma_i * (t_end_i - t_start_i)``,
``alpha_i = 1 - exp(-tau_i)``, ``T_i = exp(-sum_{j<i} tau_j)``, ``w_i = T_i * alpha_i``. The ray's
``color = sum w_i v_i``, ``depth = sum w_i (t_start_i + t_end_i) / 2`` (not normalised) and
``opacity = sum w_i`` (the accumulated opacity AO). Samples whose ``T_i`` is below the
transmittance threshold get weight 0 (early termination). The background is the caller's:
``color + (1 - opacity) * background``.

Each ray is split into ``L`` lanes of consecutive samples (``L`` from the mean samples per ray, about
8 samples a lane, at most 32 lanes), one Taichi thread per (ray, lane): a first pass sums each lane's
``tau``, the second composites each lane from its transmittance at entry (the exclusive sum of the
lanes before it) and writes the lane's partial colour, depth and opacity, summed over lanes in torch
(no atomics: the result does not depend on thread order). One thread per ray left a GPU with a few
thousand threads each walking 64 or more samples in a dependent chain. The backward pass is one
launch (two when the weights themselves receive a gradient: their per-lane sums first): each lane
rebuilds ``sum_k w_k dL/dw_k`` of the whole ray and of the lanes before it from the saved lane
partials, then walks its samples again (instant-ngp style, no stored transmittance).
"""

import functools
import math

import torch
from torch import Tensor

from . import testing
from .backend import (
    KernelInputError,
    check_tensor,
    check_values,
    detached,
    ensure_taichi,
    first_order_backward,
    force_reference,
    value_checks_enabled,
)
from .taichi_launch import planned

__all__ = ["composite"]

SAMPLES_PER_LANE = 8  # target samples per (ray, lane) thread
MAX_LANES = 32


def lanes_for(n_samples: int, n_rays: int) -> int:
    """Lanes per ray for ``n_samples`` packed samples over ``n_rays`` rays (host-side shapes only, no sync)."""
    mean = n_samples / max(n_rays, 1)
    return int(min(MAX_LANES, max(1, math.ceil(mean / SAMPLES_PER_LANE))))


@functools.cache
def _kernels(n_channels: int):
    """Lane-sum, forward and backward kernels for ``n_channels`` values per sample (unrolled).

    Arguments are packed into few arrays because every array argument adds to a Taichi launch's cost
    from torch (docs/BENCHMARKS.md, "Kernels"):
    ``samples[S, 3]`` = (sigma, t_start, t_end); ``lanes[C + 3, R, L]`` = the lanes' partial colour
    channels, depth, opacity, then their optical depth; ``grads[R, C + 2]`` = the incoming gradients
    of colour, depth and opacity.
    """
    import taichi as ti

    C = n_channels
    f32, i32 = ti.f32, ti.i32
    arr = ti.types.ndarray
    DEPTH, OPACITY, TAU = C, C + 1, C + 2  # rows of `lanes`

    @ti.func
    def lane_range(start: i32, count: i32, lane: i32, n_lanes: i32, n_samples: i32):
        # the ray's range clamped into [0, n_samples) first: with the value checks off packed_info is
        # unchecked, and no thread may read or write outside the samples
        s = ti.min(ti.max(start, 0), n_samples)
        c = ti.min(ti.max(count, 0), n_samples - s)
        seg = (c + n_lanes - 1) // n_lanes
        a = s + lane * seg
        return a, ti.min(s + c, a + seg)

    @ti.kernel
    def lane_optical_depth(
        samples: arr(dtype=f32, ndim=2), packed_info: arr(dtype=i32, ndim=2), lanes: arr(dtype=f32, ndim=3)
    ):
        L = lanes.shape[2]
        for r, lane in ti.ndrange(packed_info.shape[0], L):
            a, b = lane_range(packed_info[r, 0], packed_info[r, 1], lane, L, samples.shape[0])
            s = 0.0
            for i in range(a, b):
                s += samples[i, 0] * (samples[i, 2] - samples[i, 1])
            lanes[TAU, r, lane] = s

    @ti.kernel
    def forward(
        samples: arr(dtype=f32, ndim=2),
        values: arr(dtype=f32, ndim=2),
        packed_info: arr(dtype=i32, ndim=2),
        threshold: f32,
        lanes: arr(dtype=f32, ndim=3),
        weights: arr(dtype=f32, ndim=1),
    ):
        L = lanes.shape[2]
        for r, lane in ti.ndrange(packed_info.shape[0], L):
            a, b = lane_range(packed_info[r, 0], packed_info[r, 1], lane, L, samples.shape[0])
            tau_sum = 0.0
            for k in range(lane):
                tau_sum += lanes[TAU, r, k]
            acc = ti.Vector([0.0] * C)
            dep = 0.0
            opa = 0.0
            for i in range(a, b):
                trans = ti.exp(-tau_sum)
                if trans < threshold:
                    break
                tau = samples[i, 0] * (samples[i, 2] - samples[i, 1])
                w = trans * (1.0 - ti.exp(-tau))
                weights[i] = w
                for ch in ti.static(range(C)):
                    acc[ch] += w * values[i, ch]
                dep += w * (samples[i, 1] + samples[i, 2]) * 0.5
                opa += w
                tau_sum += tau
            for ch in ti.static(range(C)):
                lanes[ch, r, lane] = acc[ch]
            lanes[DEPTH, r, lane] = dep
            lanes[OPACITY, r, lane] = opa

    @ti.kernel
    def lane_weight_grads(
        weights: arr(dtype=f32, ndim=1),
        grad_weights: arr(dtype=f32, ndim=1),
        packed_info: arr(dtype=i32, ndim=2),
        lane_wg: arr(dtype=f32, ndim=2),
    ):
        L = lane_wg.shape[1]
        for r, lane in ti.ndrange(packed_info.shape[0], L):
            a, b = lane_range(packed_info[r, 0], packed_info[r, 1], lane, L, weights.shape[0])
            s = 0.0
            for i in range(a, b):
                s += weights[i] * grad_weights[i]
            lane_wg[r, lane] = s

    @ti.kernel
    def backward(
        samples: arr(dtype=f32, ndim=2),
        values: arr(dtype=f32, ndim=2),
        packed_info: arr(dtype=i32, ndim=2),
        threshold: f32,
        lanes: arr(dtype=f32, ndim=3),
        grads: arr(dtype=f32, ndim=2),
        grad_weights: arr(dtype=f32, ndim=1),
        lane_wg: arr(dtype=f32, ndim=2),
        has_grad_weights: ti.template(),
        grad_sigmas: arr(dtype=f32, ndim=1),
        grad_values: arr(dtype=f32, ndim=2),
    ):
        L = lanes.shape[2]
        for r, lane in ti.ndrange(packed_info.shape[0], L):
            a, b = lane_range(packed_info[r, 0], packed_info[r, 1], lane, L, samples.shape[0])
            gc = ti.Vector([grads[r, ch] for ch in ti.static(range(C))])
            gd = grads[r, DEPTH]
            go = grads[r, OPACITY]
            # sum_k w_k dL/dw_k over the whole ray (total) and over the lanes before this one (prefix)
            total = 0.0
            prefix = 0.0
            tau_sum = 0.0
            for k in range(L):
                part = gd * lanes[DEPTH, r, k] + go * lanes[OPACITY, r, k]
                for ch in ti.static(range(C)):
                    part += gc[ch] * lanes[ch, r, k]
                if ti.static(has_grad_weights):
                    part += lane_wg[r, k]
                total += part
                if k < lane:
                    prefix += part
                    tau_sum += lanes[TAU, r, k]
            for i in range(a, b):
                trans = ti.exp(-tau_sum)
                if trans < threshold:
                    break
                dt = samples[i, 2] - samples[i, 1]
                tau = samples[i, 0] * dt
                keep = ti.exp(-tau)
                w = trans * (1.0 - keep)
                g_w = gd * (samples[i, 1] + samples[i, 2]) * 0.5 + go
                for ch in ti.static(range(C)):
                    g_w += gc[ch] * values[i, ch]
                    grad_values[i, ch] = w * gc[ch]
                if ti.static(has_grad_weights):
                    g_w += grad_weights[i]
                prefix += w * g_w
                # dL/dtau_i = T_{i+1} dL/dw_i - sum_{k>i} w_k dL/dw_k
                grad_sigmas[i] = dt * (trans * keep * g_w - (total - prefix))
                tau_sum += tau

    return planned(lane_optical_depth, forward, lane_weight_grads, backward)


class _Composite(torch.autograd.Function):
    @staticmethod
    def forward(
        ctx, sigmas: Tensor, values: Tensor, t_starts: Tensor, t_ends: Tensor, packed_info: Tensor, threshold: float
    ):
        n_rays, n_channels = packed_info.shape[0], values.shape[1]
        device = sigmas.device
        n_lanes = lanes_for(sigmas.shape[0], n_rays)
        run = n_rays and sigmas.numel()
        # the two kernels write every entry of `lanes`: zeros only where they do not run
        lanes = (torch.empty if run else torch.zeros)(
            n_channels + 3, n_rays, n_lanes, dtype=torch.float32, device=device
        )
        weights = torch.zeros_like(sigmas)
        samples = torch.stack((sigmas, t_starts, t_ends), dim=1)  # [S, 3]; forward runs without grad: no detach needed
        values = detached(values)
        if run:
            ensure_taichi(device)
            lane_optical_depth, forward, _, _ = _kernels(n_channels)
            lane_optical_depth(samples, packed_info, lanes)
            forward(samples, values, packed_info, threshold, lanes, weights)
            testing.note_launch("composite.forward")
        totals = lanes[: n_channels + 2].sum(dim=2)  # [C + 2, R]
        color = totals[:n_channels].t().contiguous()
        depth, opacity = totals[n_channels], totals[n_channels + 1]
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(samples, values, packed_info, lanes, weights)
        ctx.threshold = threshold
        return color, depth, opacity, weights

    @staticmethod
    @first_order_backward("composite")
    def backward(ctx, grad_color, grad_depth, grad_opacity, grad_weights):
        samples, values, packed_info, lanes, weights = ctx.saved_tensors
        grad_sigmas = torch.zeros_like(weights)
        grad_values = torch.zeros_like(values)
        n_rays, n_channels = packed_info.shape[0], values.shape[1]
        no_grads = all(g is None for g in (grad_color, grad_depth, grad_opacity, grad_weights))
        if n_rays and samples.shape[0] and not no_grads:

            def ready(g, shape):
                if g is None:
                    return torch.zeros(shape, dtype=torch.float32, device=samples.device)
                return detached(g).to(torch.float32)

            _, _, lane_weight_grads, backward = _kernels(n_channels)
            # one cat: the 1-D gradients become its columns
            grads = torch.column_stack(
                (ready(grad_color, (n_rays, n_channels)), ready(grad_depth, (n_rays,)), ready(grad_opacity, (n_rays,)))
            )  # [R, C + 2]
            if grad_weights is not None:
                g_weights = ready(grad_weights, (1,)).contiguous()
                lane_wg = torch.zeros(n_rays, lanes.shape[2], dtype=torch.float32, device=samples.device)
                lane_weight_grads(detached(weights), g_weights, packed_info, lane_wg)
            else:
                g_weights, lane_wg = (
                    grad_sigmas,
                    grads,
                )  # stand-ins: the kernel without weight gradients never reads them
            backward(
                samples,
                values,
                packed_info,
                ctx.threshold,
                lanes,
                grads,
                g_weights,
                lane_wg,
                grad_weights is not None,
                grad_sigmas,
                grad_values,
            )
            testing.note_launch("composite.backward")
        needs = ctx.needs_input_grad
        return (grad_sigmas if needs[0] else None, grad_values if needs[1] else None, None, None, None, None)


def _check_inputs(
    sigmas: Tensor,
    values: Tensor,
    t_starts: Tensor,
    t_ends: Tensor,
    packed_info: Tensor,
    dtype: torch.dtype | tuple[torch.dtype, ...],
) -> None:
    check_tensor("sigmas", sigmas, dtype=dtype, shape=(None,))
    n, device = sigmas.shape[0], sigmas.device
    check_tensor("values", values, dtype=sigmas.dtype, shape=(n, None), device=device)
    check_tensor("t_starts", t_starts, dtype=sigmas.dtype, shape=(n,), device=device)
    check_tensor("t_ends", t_ends, dtype=sigmas.dtype, shape=(n,), device=device)
    check_tensor("packed_info", packed_info, dtype=torch.int32, shape=(None, 2), device=device)
    if values.shape[1] < 1:
        raise KernelInputError("values: expected at least one channel")
    for name, t in (("t_starts", t_starts), ("t_ends", t_ends)):
        if t.requires_grad and torch.is_grad_enabled():
            raise KernelInputError(
                f"{name}: expected a tensor that does not require grad (the kernel gives no gradient for "
                "the intervals; e.g. .detach())"
            )
    if value_checks_enabled():
        _check_values(sigmas, t_starts, t_ends, packed_info)


def _check_values(sigmas: Tensor, t_starts: Tensor, t_ends: Tensor, packed_info: Tensor) -> None:
    """The value checks of :func:`composite` (device reductions, one host sync; two for rays out of order)."""
    n = sigmas.shape[0]
    overlap = "packed_info: expected rays whose sample ranges do not overlap (a sample belongs to one ray)"
    checks = []
    if n:
        # NaN densities pass (training's divergence check sees them in the loss); negative ones have no meaning
        checks.append(((sigmas < 0).any(), "sigmas: expected densities >= 0 (1/m)"))
        checks.append(((t_ends < t_starts).any(), "t_starts, t_ends: expected t_ends >= t_starts for every sample"))
    if packed_info.shape[0]:
        start, count = packed_info[:, 0].long(), packed_info[:, 1].long()  # int64: no wrap-around in the sum
        end = start + count
        checks.append(
            (
                ((start < 0) | (count < 0) | (end > n)).any(),
                f"packed_info: expected every (start, count) with start, count >= 0 and start + count <= {n} samples",
            )
        )
        # rays in sample order (as march_rays packs them) cannot overlap; any other order is sorted first
        checks.append(((start[1:] < end[:-1]).any(), None))
    flags = check_values(*checks)
    if packed_info.shape[0] and flags[-1]:
        used = count > 0
        s0, order = torch.sort(start[used])
        check_values(((s0[1:] < end[used][order][:-1]).any(), overlap))


def composite(
    sigmas: Tensor,  # [S] float32 density (1/m), >= 0
    values: Tensor,  # [S, C] float32 colour or log-intensity per sample
    t_starts: Tensor,  # [S] float32 interval starts, metres
    t_ends: Tensor,  # [S] float32 interval ends, metres
    packed_info: Tensor,  # [R, 2] int32 (first sample, count); a ray's samples contiguous, in order
    transmittance_threshold: float = 1e-4,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Composite packed samples along their rays; differentiable w.r.t. ``sigmas`` and ``values``.

    Value checks (``fastev_kernels.value_checks``): negative densities, ``t_ends < t_starts``, a
    ``(start, count)`` outside the samples and overlapping rays raise :class:`KernelInputError`
    (NaN densities pass). With the checks off, each ray's range is clamped into the samples
    (``start`` to [0, S], ``count`` to [0, S - start]: no sample outside is read or written), rays
    that overlap give whatever the kernel computes (a shared sample's weight and gradient are
    written by both rays' threads, the last write wins), and negative densities or reversed
    intervals are numeric only (negative optical depth, weights outside [0, 1]).

    Args:
        sigmas: [S] float32 density of each sample, 1/m, >= 0.
        values: [S, C] float32 colour or log intensity of each sample (C >= 1 channels).
        t_starts: [S] float32 start of each sample's interval, metres along its ray (no gradient).
        t_ends: [S] float32 end of each sample's interval, metres (no gradient).
        packed_info: [R, 2] int32 (index of the ray's first sample, number of samples) per ray; a ray's
            samples contiguous and in order along it (:class:`fastev_kernels.marching.PackedSamples`).
        transmittance_threshold: samples whose transmittance ``T_i`` is below this get weight 0 (early
            termination), in [0, 1).

    Returns:
        ``(color [R, C], depth [R] metres, opacity [R], weights [S])``; see the module docstring.
        Rays without samples give zeros. Gradients flow from any of the four outputs.

    Raises:
        KernelInputError: for a wrong dtype, shape, device or layout, intervals that require grad, a
            threshold outside [0, 1), and (value checks on) the values above.

    Example::

        >>> sigmas = torch.tensor([0.0, 10.0, 1e4])
        >>> values = torch.tensor([[1.0], [0.5], [0.2]])
        >>> t0 = torch.tensor([0.0, 0.1, 0.2])
        >>> info = torch.tensor([[0, 3]], dtype=torch.int32)
        >>> color, depth, opacity, w = composite(sigmas, values, t0, t0 + 0.1, info)
        >>> [round(x, 4) for x in w.tolist()]             # [0, 1 - e^-1, e^-1]: the last sample takes the rest
        [0.0, 0.6321, 0.3679]
    """
    _check_inputs(sigmas, values, t_starts, t_ends, packed_info, torch.float32)
    if not 0.0 <= transmittance_threshold < 1.0:
        raise KernelInputError(f"transmittance_threshold: expected a number in [0, 1), got {transmittance_threshold}")
    if force_reference():
        return _composite_reference(sigmas, values, t_starts, t_ends, packed_info, transmittance_threshold)
    return _Composite.apply(sigmas, values, t_starts, t_ends, packed_info, float(transmittance_threshold))


def _composite_reference(
    sigmas: Tensor,
    values: Tensor,
    t_starts: Tensor,
    t_ends: Tensor,
    packed_info: Tensor,
    transmittance_threshold: float = 1e-4,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Torch version of :func:`composite` (any float dtype, torch autograd): the samples are laid
    out as a dense [R, longest ray] table for a per-ray exclusive cumsum of ``tau``."""
    device, dtype = sigmas.device, sigmas.dtype
    n_rays, n_samples = packed_info.shape[0], sigmas.shape[0]
    start, count = packed_info[:, 0].long(), packed_info[:, 1].long()
    start = start.clamp(0, n_samples)  # the kernel's clamp of unchecked ranges
    count = torch.minimum(count.clamp(min=0), n_samples - start)
    rays = torch.repeat_interleave(torch.arange(n_rays, device=device), count)
    first = torch.cumsum(count, 0) - count
    pos = torch.arange(rays.numel(), device=device) - first[rays]
    idx = start[rays] + pos
    tau = sigmas[idx] * (t_ends[idx] - t_starts[idx])
    width = int(count.max()) + 1 if n_rays else 1
    table = torch.zeros(n_rays, width, dtype=dtype, device=device).index_put((rays, pos + 1), tau)
    trans = torch.exp(-torch.cumsum(table, dim=1)[rays, pos])
    w = trans * (1.0 - torch.exp(-tau)) * (trans >= transmittance_threshold).to(dtype)
    mid = (t_starts[idx] + t_ends[idx]) * 0.5
    color = values.new_zeros(n_rays, values.shape[1]).index_add(0, rays, w[:, None] * values[idx])
    depth = torch.zeros(n_rays, dtype=dtype, device=device).index_add(0, rays, w * mid)
    opacity = torch.zeros(n_rays, dtype=dtype, device=device).index_add(0, rays, w)
    weights = torch.zeros(n_samples, dtype=dtype, device=device).index_add(0, idx, w)
    return color, depth, opacity, weights
