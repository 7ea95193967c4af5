"""Image-space finite-difference gradients inside pixel patches, in Taichi.

The renderer lays pixels out as square patches ``values[P, n, n, C]`` (patch, row y, column x,
channel). Inside each patch, independently, the gradient follows ``numpy.gradient`` with unit
pixel spacing: central differences ``(v[i+1] - v[i-1]) / 2`` in the interior and one-sided first
differences ``v[1] - v[0]``, ``v[n-1] - v[n-2]`` on the patch border. No data crosses patches.

The backward pass is the transpose of that stencil, hand-written as a gather (each pixel sums the
taps that read it); either incoming gradient (of gx or of gy) may be absent.
"""

import functools
import math

import torch
from torch import Tensor

from . import testing
from .backend import KernelInputError, check_tensor, detached, ensure_taichi, first_order_backward, force_reference
from .taichi_launch import planned

__all__ = ["patch_gradient"]


def _check_values(values: Tensor) -> None:
    check_tensor("values", values, dtype=(torch.float32, torch.float64), shape=(None, None, None, None))
    _, rows, cols, _ = values.shape
    if rows != cols or rows < 2:
        raise KernelInputError(f"values: expected square patches [P, n, n, C] with n >= 2, got {list(values.shape)}")
    if values.device.type not in ("cpu", "cuda"):
        raise KernelInputError(f"values: expected a cpu or cuda tensor, got {values.device}")


@functools.cache
def _stencil():
    """Taichi function: the two taps (lo, hi) and the scale of the numpy.gradient stencil at i of n."""
    import taichi as ti

    @ti.func
    def stencil(i, n):
        lo, hi, scale = i - 1, i + 1, 0.5
        if i == 0:
            lo, hi, scale = 0, 1, 1.0
        if i == n - 1:
            lo, hi, scale = n - 2, n - 1, 1.0
        return lo, hi, scale

    return stencil


@functools.cache
def _forward_kernel():
    """Taichi kernel writing gx and gy of every patch pixel (dtype-generic: f32 and f64 compile apart)."""
    import taichi as ti

    stencil = _stencil()

    @ti.kernel
    def forward(values: ti.types.ndarray(ndim=4), gx: ti.types.ndarray(ndim=4), gy: ti.types.ndarray(ndim=4)):
        n = values.shape[1]
        for p, y, x, c in ti.ndrange(values.shape[0], n, n, values.shape[3]):
            lo, hi, scale = stencil(x, n)
            gx[p, y, x, c] = scale * (values[p, y, hi, c] - values[p, y, lo, c])
            lo, hi, scale = stencil(y, n)
            gy[p, y, x, c] = scale * (values[p, hi, x, c] - values[p, lo, x, c])

    return planned(forward)


@functools.cache
def _backward_kernel(grad_x: bool, grad_y: bool, double: bool):
    """Taichi kernel applying the transposed stencil to the incoming gradients present.

    ``grad_x`` / ``grad_y``: whether a gradient of gx / gy arrives (the other argument is unread);
    ``double``: float64 arrays (the accumulator's type). Each value pixel gathers from the (at most
    three) pixels of its row / column whose stencil reads it, so every output is written once: no
    atomics, no zeroed buffer (a scatter with ``+=`` made four atomic adds per pixel, and its backward
    took several times the forward).
    """
    import taichi as ti

    stencil = _stencil()
    real = ti.f64 if double else ti.f32

    @ti.func
    def gather_taps(grad: ti.template(), p, y, x, c, n, along_x: ti.template()):
        """Sum of the taps of ``grad`` (of gx if ``along_x``, else of gy) that read pixel (y, x):
        only the pixels at most one away along that axis have a stencil touching it."""
        i = y
        if ti.static(along_x):
            i = x
        g = ti.cast(0.0, real)
        for k in range(ti.max(0, i - 1), ti.min(n, i + 2)):
            lo, hi, scale = stencil(k, n)
            v = ti.cast(0.0, real)
            if ti.static(along_x):
                v = grad[p, y, k, c]
            else:
                v = grad[p, k, x, c]
            if hi == i:
                g += scale * v
            if lo == i:
                g -= scale * v
        return g

    @ti.kernel
    def backward(
        grad_gx: ti.types.ndarray(ndim=4), grad_gy: ti.types.ndarray(ndim=4), grad_values: ti.types.ndarray(ndim=4)
    ):
        n = grad_values.shape[1]
        for p, y, x, c in ti.ndrange(grad_values.shape[0], n, n, grad_values.shape[3]):
            g = ti.cast(0.0, real)
            if ti.static(grad_x):
                g += gather_taps(grad_gx, p, y, x, c, n, True)
            if ti.static(grad_y):
                g += gather_taps(grad_gy, p, y, x, c, n, False)
            grad_values[p, y, x, c] = g

    return planned(backward)


class _PatchGradient(torch.autograd.Function):
    @staticmethod
    def forward(ctx, values: Tensor):
        values = detached(values)
        ensure_taichi(values.device)
        gx, gy = torch.empty_like(values), torch.empty_like(values)
        if values.numel() > 0:
            _forward_kernel()(values, gx, gy)
            testing.note_launch("patch_gradient.forward")
        ctx.set_materialize_grads(False)  # an unused gx or gy arrives as None, not zeros
        ctx.shape = values.shape
        ctx.dtype = values.dtype
        ctx.device = values.device
        return gx, gy

    @staticmethod
    @first_order_backward("patch_gradient")
    def backward(ctx, grad_gx: Tensor | None, grad_gy: Tensor | None):
        has_x, has_y = grad_gx is not None, grad_gy is not None
        if not (has_x or has_y) or not math.prod(ctx.shape):
            return torch.zeros(ctx.shape, dtype=ctx.dtype, device=ctx.device)
        grad_values = torch.empty(ctx.shape, dtype=ctx.dtype, device=ctx.device)  # every entry written
        # the kernel compiled without a gradient never reads its argument: pass a stand-in
        grad_gx = detached(grad_gx).contiguous() if has_x else grad_values
        grad_gy = detached(grad_gy).contiguous() if has_y else grad_values
        _backward_kernel(has_x, has_y, ctx.dtype == torch.float64)(grad_gx, grad_gy, grad_values)
        testing.note_launch("patch_gradient.backward")
        return grad_values


def patch_gradient(
    values: Tensor,  # [P, n, n, C] float32 (or float64), n >= 2
) -> tuple[Tensor, Tensor]:  # (gx, gy), each [P, n, n, C]
    """Finite-difference image gradient inside each patch (numpy.gradient, unit pixel spacing).

    ``gx`` is d/dx (along columns, dim 2), ``gy`` is d/dy (along rows, dim 1), both in value
    units per pixel. Differentiable (once) with respect to ``values``; cpu or cuda, contiguous.

    Args:
        values: [P, n, n, C] float32 (or float64) square patches (patch, row y, column x, channel), n >= 2.

    Returns:
        ``(gx, gy)``, each [P, n, n, C] of the dtype of ``values``.

    Raises:
        KernelInputError: for a wrong dtype, shape, device or layout.

    Example::

        >>> import torch
        >>> ramp = torch.arange(3.0).repeat(1, 3, 1)[..., None]  # one 3x3 patch, value = x
        >>> gx, gy = patch_gradient(ramp)
        >>> gx.flatten().tolist(), gy.abs().sum().item()
        ([1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0], 0.0)
    """
    _check_values(values)
    if force_reference():
        return _patch_gradient_reference(values)
    return _PatchGradient.apply(values)


def _patch_gradient_reference(values: Tensor) -> tuple[Tensor, Tensor]:
    """Pure-torch :func:`patch_gradient` (``torch.gradient``, numpy semantics), autograd-differentiable."""
    gy, gx = torch.gradient(values, spacing=1.0, dim=(1, 2), edge_order=1)
    return gx, gy
