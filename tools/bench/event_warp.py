"""Benchmark cases for event warping with bilinear voting (``fastev_kernels.event_warp``).

``bench_cases(device, quick)`` returns zero-argument callables over pre-built inputs; a runner
times them (CUDA-synchronised medians). Realistic size: 2**22 events over 64 windows of a
346 x 260 sensor (DAVIS346), homography and patch_flow (4 x 4 patches); forward + backward is
the gradient with respect to the motion parameters, as one contrast-maximisation step needs.
"""
import torch

from fastev_kernels.event_warp import _warp_events_reference, param_count, warp_events

GRID = (4, 4)


def bench_cases(device: str, quick: bool) -> list[dict]:
    """Two cases (homography, patch_flow): forward IWE, and forward + backward to the parameters."""
    n, windows, height, width = (2 ** 12, 4, 48, 64) if quick else (2 ** 22, 64, 260, 346)
    g = torch.Generator(device=device).manual_seed(0)
    xs = torch.rand(n, device=device, generator=g) * width
    ys = torch.rand(n, device=device, generator=g) * height
    dts = torch.rand(n, device=device, generator=g) - 0.5
    weights = torch.ones(n, device=device)
    # events grouped by window, as the motion prior hands them over
    window_ids = torch.sort(torch.randint(0, windows, (n,), device=device, generator=g, dtype=torch.int32)).values
    cases = []
    for model, scale in (("homography", 0.05), ("patch_flow", 10.0)):
        params = (torch.randn(windows, param_count(model, GRID), device=device, generator=g) * scale)
        params.requires_grad_(True)
        grad_iwe = torch.randn(windows, height, width, device=device, generator=g)

        def forward(fn, params=params, model=model):
            def run():
                with torch.no_grad():
                    return fn(xs, ys, dts, weights, window_ids, params, model=model, height=height, width=width,
                              patch_grid=GRID)
            return run

        def forward_backward(fn, params=params, model=model, grad_iwe=grad_iwe):
            def run():
                iwe = fn(xs, ys, dts, weights, window_ids, params, model=model, height=height, width=width,
                         patch_grid=GRID)
                return torch.autograd.grad(iwe, params, grad_iwe)
            return run

        cases.append({
            "op": f"warp_events[{model}]",
            "size": f"N={n} W={windows} {width}x{height}" + (" grid=4x4" if model == "patch_flow" else ""),
            "items": n,
            "unit": "events",
            "kernel_fwd": forward(warp_events),
            "kernel_fwdbwd": forward_backward(warp_events),
            "ref_fwd": forward(_warp_events_reference),
            "ref_fwdbwd": forward_backward(_warp_events_reference),
        })
    return cases
