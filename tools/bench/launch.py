"""Benchmark cases for the fixed cost of one Taichi launch from torch (no kernel of fastev's).

A Taichi kernel called with torch tensors pays, per call, Python-side argument handling for every
ndarray argument plus the launch itself, whatever the work. These cases time a kernel that adds 1
to one element of each of 1 or 8 one-element tensors, called through Taichi and through a launch
plan (``fastev_kernels.taichi_launch``, as the ops call theirs), against the same number of torch
``add_`` calls, so that the small ops' rows of the table can be read against the floor of a launch.
"""

import torch

from fastev_kernels.backend import ensure_taichi
from fastev_kernels.taichi_launch import planned

_ARITIES = (1, 8)


def _kernel(arity: int):
    import taichi as ti

    arr = ti.types.ndarray(dtype=ti.f32, ndim=1)
    if arity == 1:

        @ti.kernel
        def touch(a: arr):
            for i in range(1):
                a[i] += 1.0

        return touch

    @ti.kernel
    def touch8(a: arr, b: arr, c: arr, d: arr, e: arr, f: arr, g: arr, h: arr):
        for i in range(1):
            a[i] += 1.0
            b[i] += 1.0
            c[i] += 1.0
            d[i] += 1.0
            e[i] += 1.0
            f[i] += 1.0
            g[i] += 1.0
            h[i] += 1.0

    return touch8


def bench_cases(device: str, quick: bool) -> list[dict]:
    """One case per arity: the Taichi launch against as many torch in-place adds."""
    ensure_taichi(torch.device(device))
    cases = []
    for arity in _ARITIES:
        tensors = [torch.zeros(1, device=device) for _ in range(arity)]
        kernel = _kernel(arity)

        def torch_adds(tensors=tensors):
            for t in tensors:
                t.add_(1.0)

        for how, launch in (("", kernel), (" from a plan", planned(kernel))):

            def taichi_launch(launch=launch, tensors=tensors):
                launch(*tensors)

            cases.append(
                {
                    "op": f"taichi launch{how}, {arity} ndarray arg{'s' if arity > 1 else ''}",
                    "size": "1 element each",
                    "items": 1,
                    "unit": "launches",
                    "kernel_fwd": taichi_launch,
                    "ref_fwd": torch_adds,
                }
            )
    return cases
