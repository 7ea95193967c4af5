"""Benchmark cases for the patch finite-difference gradient (``fastev_kernels.patch_grad``).

``bench_cases(device, quick)`` returns zero-argument callables over pre-built inputs; a runner
times them (CUDA-synchronised medians). Realistic size: 2**16 patches of 2x2 pixels, 3 channels.
"""

import torch

from fastev_kernels.patch_grad import _patch_gradient_reference, patch_gradient


def bench_cases(device: str, quick: bool) -> list[dict]:
    """One case: forward (gx, gy) and forward + backward with both gradients arriving."""
    n_patches, side, channels = (2**8, 2, 3) if quick else (2**16, 2, 3)
    generator = torch.Generator(device=device).manual_seed(0)
    values = torch.rand(n_patches, side, side, channels, device=device, generator=generator, requires_grad=True)
    grad_gx = torch.randn(values.shape, device=device, generator=generator)
    grad_gy = torch.randn(values.shape, device=device, generator=generator)

    def forward(fn):
        def run():
            with torch.no_grad():
                return fn(values)

        return run

    def forward_backward(fn):
        def run():
            return torch.autograd.grad(fn(values), values, (grad_gx, grad_gy))

        return run

    return [
        {
            "op": "patch_gradient",
            "size": f"P={n_patches} n={side} C={channels}",
            "items": n_patches * side * side,
            "unit": "pixels",
            "kernel_fwd": forward(patch_gradient),
            "kernel_fwdbwd": forward_backward(patch_gradient),
            "ref_fwd": forward(_patch_gradient_reference),
            "ref_fwdbwd": forward_backward(_patch_gradient_reference),
        }
    ]
