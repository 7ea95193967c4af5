"""Volume compositing of packed ray samples (emission-absorption), forward and backward in Taichi.

For the samples ``i`` of one ray, in order: ``tau_i = sigma_i * (t_end_i - t_start_i)``,
``alpha_i = 1 - exp(-tau_i)``, ``T_i = exp(-sum_{j<i} tau_j)``, ``w_i = T_i * alpha_i``. The ray's
``color = sum w_i v_i``, ``depth = sum w_i (t_start_i + t_end_i) / 2`` (not normalised) and
``opacity = sum w_i`` (the accumulated opacity AO). Samples whose ``T_i`` is below the
transmittance threshold get weight 0 (early termination). The background is the caller's:
``color + (1 - opacity) * background``.

One Taichi thread per ray. The backward pass does not store transmittance: it walks the ray
again, instant-ngp style, using the ray's saved outputs for the suffix sums
``sum_{k>i} w_k dL/dw_k``.
"""

import functools

import torch
from torch import Tensor

from .backend import KernelInputError, check_tensor, ensure_taichi, force_reference

__all__ = ["composite"]

# Taichi launches per direction, read by the tests to prove the kernel ran
_launch_counts = {"forward": 0, "backward": 0}


@functools.lru_cache(maxsize=None)
def _kernels(n_channels: int):
    """Forward and backward kernels for ``n_channels`` values per sample (unrolled)."""
    import taichi as ti

    C = n_channels
    f32, i32 = ti.f32, ti.i32
    arr = ti.types.ndarray

    @ti.kernel
    def forward(sigmas: arr(dtype=f32, ndim=1), values: arr(dtype=f32, ndim=2), t_starts: arr(dtype=f32, ndim=1),
                t_ends: arr(dtype=f32, ndim=1), packed_info: arr(dtype=i32, ndim=2), threshold: f32,
                color: arr(dtype=f32, ndim=2), depth: arr(dtype=f32, ndim=1), opacity: arr(dtype=f32, ndim=1),
                weights: arr(dtype=f32, ndim=1)):
        for r in range(packed_info.shape[0]):
            start = packed_info[r, 0]
            tau_sum = 0.0
            acc = ti.Vector([0.0] * C)
            dep = 0.0
            opa = 0.0
            for i in range(start, start + packed_info[r, 1]):
                trans = ti.exp(-tau_sum)
                if trans < threshold:
                    break
                tau = sigmas[i] * (t_ends[i] - t_starts[i])
                w = trans * (1.0 - ti.exp(-tau))
                weights[i] = w
                for ch in ti.static(range(C)):
                    acc[ch] += w * values[i, ch]
                dep += w * (t_starts[i] + t_ends[i]) * 0.5
                opa += w
                tau_sum += tau
            for ch in ti.static(range(C)):
                color[r, ch] = acc[ch]
            depth[r] = dep
            opacity[r] = opa

    @ti.kernel
    def backward(sigmas: arr(dtype=f32, ndim=1), values: arr(dtype=f32, ndim=2), t_starts: arr(dtype=f32, ndim=1),
                 t_ends: arr(dtype=f32, ndim=1), packed_info: arr(dtype=i32, ndim=2), threshold: f32,
                 color: arr(dtype=f32, ndim=2), depth: arr(dtype=f32, ndim=1), opacity: arr(dtype=f32, ndim=1),
                 grad_color: arr(dtype=f32, ndim=2), grad_depth: arr(dtype=f32, ndim=1),
                 grad_opacity: arr(dtype=f32, ndim=1), grad_weights: arr(dtype=f32, ndim=1),
                 has_grad_weights: ti.template(),
                 grad_sigmas: arr(dtype=f32, ndim=1), grad_values: arr(dtype=f32, ndim=2)):
        for r in range(packed_info.shape[0]):
            start = packed_info[r, 0]
            end = start + packed_info[r, 1]
            gc = ti.Vector([grad_color[r, ch] for ch in ti.static(range(C))])
            gd = grad_depth[r]
            go = grad_opacity[r]
            # total = sum_k w_k dL/dw_k, from the saved outputs (plus the direct weight gradients)
            total = gd * depth[r] + go * opacity[r]
            for ch in ti.static(range(C)):
                total += gc[ch] * color[r, ch]
            if ti.static(has_grad_weights):
                tau_sum = 0.0
                for i in range(start, end):
                    trans = ti.exp(-tau_sum)
                    if trans < threshold:
                        break
                    tau = sigmas[i] * (t_ends[i] - t_starts[i])
                    total += trans * (1.0 - ti.exp(-tau)) * grad_weights[i]
                    tau_sum += tau
            tau_sum = 0.0
            prefix = 0.0
            for i in range(start, end):
                trans = ti.exp(-tau_sum)
                if trans < threshold:
                    break
                dt = t_ends[i] - t_starts[i]
                tau = sigmas[i] * dt
                keep = ti.exp(-tau)
                w = trans * (1.0 - keep)
                g_w = gd * (t_starts[i] + t_ends[i]) * 0.5 + go
                for ch in ti.static(range(C)):
                    g_w += gc[ch] * values[i, ch]
                    grad_values[i, ch] = w * gc[ch]
                if ti.static(has_grad_weights):
                    g_w += grad_weights[i]
                prefix += w * g_w
                # dL/dtau_i = T_{i+1} dL/dw_i - sum_{k>i} w_k dL/dw_k
                grad_sigmas[i] = dt * (trans * keep * g_w - (total - prefix))
                tau_sum += tau

    return forward, backward


class _Composite(torch.autograd.Function):
    @staticmethod
    def forward(ctx, sigmas: Tensor, values: Tensor, t_starts: Tensor, t_ends: Tensor, packed_info: Tensor,
                threshold: float):
        n_rays, n_channels = packed_info.shape[0], values.shape[1]
        device = sigmas.device
        color = torch.zeros(n_rays, n_channels, dtype=torch.float32, device=device)
        depth = torch.zeros(n_rays, dtype=torch.float32, device=device)
        opacity = torch.zeros(n_rays, dtype=torch.float32, device=device)
        weights = torch.zeros_like(sigmas)
        if n_rays and sigmas.numel():
            ensure_taichi(device)
            forward, _ = _kernels(n_channels)
            forward(sigmas.detach(), values.detach(), t_starts.detach(), t_ends.detach(), packed_info, threshold,
                    color, depth, opacity, weights)
            _launch_counts["forward"] += 1
        ctx.set_materialize_grads(False)
        ctx.save_for_backward(sigmas, values, t_starts, t_ends, packed_info, color, depth, opacity)
        ctx.threshold = threshold
        return color, depth, opacity, weights

    @staticmethod
    def backward(ctx, grad_color, grad_depth, grad_opacity, grad_weights):
        sigmas, values, t_starts, t_ends, packed_info, color, depth, opacity = ctx.saved_tensors
        grad_sigmas = torch.zeros_like(sigmas)
        grad_values = torch.zeros_like(values)
        n_rays = packed_info.shape[0]
        no_grads = all(g is None for g in (grad_color, grad_depth, grad_opacity, grad_weights))
        if n_rays and sigmas.numel() and not no_grads:
            def ready(g, like):
                return torch.zeros_like(like.detach()) if g is None else g.detach().to(torch.float32).contiguous()

            _, backward = _kernels(values.shape[1])
            backward(sigmas.detach(), values.detach(), t_starts.detach(), t_ends.detach(), packed_info,
                     ctx.threshold, color.detach(), depth.detach(), opacity.detach(),
                     ready(grad_color, color), ready(grad_depth, depth),
                     ready(grad_opacity, opacity), ready(grad_weights, sigmas[:1]), grad_weights is not None,
                     grad_sigmas, grad_values)
            _launch_counts["backward"] += 1
        needs = ctx.needs_input_grad
        return (grad_sigmas if needs[0] else None, grad_values if needs[1] else None, None, None, None, None)


def _check_inputs(sigmas: Tensor, values: Tensor, t_starts: Tensor, t_ends: Tensor, packed_info: Tensor,
                  dtype: torch.dtype | tuple[torch.dtype, ...]) -> None:
    check_tensor("sigmas", sigmas, dtype=dtype, shape=(None,))
    n, device = sigmas.shape[0], sigmas.device
    check_tensor("values", values, dtype=sigmas.dtype, shape=(n, None), device=device)
    check_tensor("t_starts", t_starts, dtype=sigmas.dtype, shape=(n,), device=device)
    check_tensor("t_ends", t_ends, dtype=sigmas.dtype, shape=(n,), device=device)
    check_tensor("packed_info", packed_info, dtype=torch.int32, shape=(None, 2), device=device)
    if values.shape[1] < 1:
        raise KernelInputError("values: expected at least one channel")
    if packed_info.shape[0]:
        start, count = packed_info[:, 0], packed_info[:, 1]
        if bool(((start < 0) | (count < 0) | (start + count > n)).any()):
            raise KernelInputError(f"packed_info: every (start, count) must satisfy start, count >= 0 and "
                                   f"start + count <= {n} samples")


def composite(sigmas: Tensor,       # [S] float32 density (1/m), >= 0
              values: Tensor,       # [S, C] float32 colour or log-intensity per sample
              t_starts: Tensor,     # [S] float32 interval starts, metres
              t_ends: Tensor,       # [S] float32 interval ends, metres
              packed_info: Tensor,  # [R, 2] int32 (first sample, count); a ray's samples contiguous, in order
              transmittance_threshold: float = 1e-4,
              ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Composite packed samples along their rays; differentiable w.r.t. ``sigmas`` and ``values``.

    Returns:
        ``(color [R, C], depth [R] metres, opacity [R], weights [S])``; see the module docstring.
        Rays without samples give zeros. Gradients flow from any of the four outputs.

    Example::

        sigmas = torch.tensor([0.0, 10.0, 1e4])
        values = torch.tensor([[1.0], [0.5], [0.2]])
        t0 = torch.tensor([0.0, 0.1, 0.2])
        info = torch.tensor([[0, 3]], dtype=torch.int32)
        color, depth, opacity, w = composite(sigmas, values, t0, t0 + 0.1, info)
        # w = [0, 1 - e^-1, e^-1]: the last sample absorbs everything left
    """
    _check_inputs(sigmas, values, t_starts, t_ends, packed_info, torch.float32)
    if force_reference():
        return _composite_reference(sigmas, values, t_starts, t_ends, packed_info, transmittance_threshold)
    return _Composite.apply(sigmas, values, t_starts, t_ends, packed_info, float(transmittance_threshold))


def _composite_reference(sigmas: Tensor, values: Tensor, t_starts: Tensor, t_ends: Tensor, packed_info: Tensor,
                         transmittance_threshold: float = 1e-4) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Torch version of :func:`composite` (any float dtype, torch autograd): the samples are laid
    out as a dense [R, longest ray] table for a per-ray exclusive cumsum of ``tau``."""
    device, dtype = sigmas.device, sigmas.dtype
    n_rays, n_samples = packed_info.shape[0], sigmas.shape[0]
    start, count = packed_info[:, 0].long(), packed_info[:, 1].long()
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
