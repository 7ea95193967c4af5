"""Benchmark case for the contrast-maximisation objective (``fastev_kernels.event_warp.iwe_contrast``).

``bench_cases(device, quick)`` returns zero-argument callables over pre-built inputs; a runner
times them (CUDA-synchronised medians). Realistic size: the images of warped events of one batch
of the motion prior, 64 windows of a 346 x 260 sensor (DAVIS346), smoothed at sigma 1 px: the
smoothed variance with its hand-written backward (chunked over windows on the CPU) against the
same math by plain autograd.
"""

import torch

from fastev_kernels.event_warp import _iwe_contrast_reference, iwe_contrast


def bench_cases(device: str, quick: bool) -> list[dict]:
    """One case: forward contrast [W], and forward + backward to the images."""
    windows, height, width = (4, 48, 64) if quick else (64, 260, 346)
    g = torch.Generator(device=device).manual_seed(0)
    iwe = torch.rand(windows, height, width, device=device, generator=g).requires_grad_(True)

    def forward(fn):
        def run():
            with torch.no_grad():
                return fn(iwe, 1.0)

        return run

    def forward_backward(fn):
        def run():
            return torch.autograd.grad(fn(iwe, 1.0).sum(), iwe)

        return run

    case = {
        "op": "iwe_contrast",
        "size": f"W={windows} {width}x{height} sigma=1",
        "items": windows * height * width,
        "unit": "pixels",
    }
    for name, fn in (("kernel", iwe_contrast), ("ref", _iwe_contrast_reference)):
        case[f"{name}_fwd"], case[f"{name}_fwdbwd"] = forward(fn), forward_backward(fn)
    return [case]
