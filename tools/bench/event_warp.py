"""Benchmark cases for event warping with bilinear voting (``fastev_kernels.event_warp``).

``bench_cases(device, quick)`` returns zero-argument callables over pre-built inputs; a runner
times them (CUDA-synchronised medians). Realistic size: 2**22 events over 64 windows of a
346 x 260 sensor (DAVIS346), homography, patch_flow (4 x 4 patches) and grid_flow (17 x 17 nodes); forward + backward is
the gradient with respect to the motion parameters, as one contrast-maximisation step needs.
"""

import torch

from fastev_kernels.event_warp import _warp_events_reference, param_count, warp_events

GRIDS = {"homography": (1, 1), "patch_flow": (4, 4), "grid_flow": (17, 17)}


def bench_cases(device: str, quick: bool) -> list[dict]:
    """One case per model of ``GRIDS``: forward IWE, and forward + backward to the parameters."""
    n, windows, height, width = (2**12, 4, 48, 64) if quick else (2**22, 64, 260, 346)
    g = torch.Generator(device=device).manual_seed(0)
    xs = torch.rand(n, device=device, generator=g) * width
    ys = torch.rand(n, device=device, generator=g) * height
    dts = torch.rand(n, device=device, generator=g) - 0.5
    weights = torch.ones(n, device=device)
    # events grouped by window, as the motion prior hands them over
    window_ids = torch.sort(torch.randint(0, windows, (n,), device=device, generator=g, dtype=torch.int32)).values
    cases = []
    for model, scale in (("homography", 0.05), ("patch_flow", 10.0), ("grid_flow", 10.0)):
        grid = GRIDS[model]
        params = torch.randn(windows, param_count(model, grid), device=device, generator=g) * scale
        params.requires_grad_(True)
        grad_iwe = torch.randn(windows, height, width, device=device, generator=g)

        def forward(fn, params=params, model=model, grid=grid):
            def run():
                with torch.no_grad():
                    return fn(
                        xs,
                        ys,
                        dts,
                        weights,
                        window_ids,
                        params,
                        model=model,
                        height=height,
                        width=width,
                        patch_grid=grid,
                    )

            return run

        def forward_backward(fn, params=params, model=model, grad_iwe=grad_iwe, grid=grid):
            def run():
                iwe = fn(
                    xs, ys, dts, weights, window_ids, params, model=model, height=height, width=width, patch_grid=grid
                )
                return torch.autograd.grad(iwe, params, grad_iwe)

            return run

        cases.append(
            {
                "op": f"warp_events[{model}]",
                "size": f"N={n} W={windows} {width}x{height}"
                + (f" grid={grid[0]}x{grid[1]}" if grid != (1, 1) else ""),
                "items": n,
                "unit": "events",
                "kernel_fwd": forward(warp_events),
                "kernel_fwdbwd": forward_backward(warp_events),
                "ref_fwd": forward(_warp_events_reference),
                "ref_fwdbwd": forward_backward(_warp_events_reference),
            }
        )
    return cases
