"""Benchmark cases for the multi-resolution hash encoding (``fastev_kernels.hash_encoding``).

``bench_cases(device, quick)`` returns zero-argument callables over pre-built inputs; a runner
times them (CUDA-synchronised medians). Realistic size: 2**20 points, 16 levels x 2 features,
2**19 rows per level, resolutions 16 to 2048. Points uniform in the unit cube (the usual benchmark case,
no two consecutive points alike) and, as a renderer feeds them, samples along rays in order
(4096 chords of the cube, 256 evenly spaced samples each); and both reading a float16 copy of
the table.
"""

import inspect

import torch

from fastev_kernels.hash_encoding import HashGridEncoding, _hash_encode_reference, hash_encode


def _ray_samples(n_points: int, device: str, generator: torch.Generator) -> torch.Tensor:
    """[n_points, 3] samples along random chords of the unit cube, ray after ray, in order."""
    per_ray = min(256, n_points)
    n_rays = n_points // per_ray
    a, b = (torch.rand(n_rays, 1, 3, device=device, generator=generator) for _ in range(2))
    t = torch.linspace(0.0, 1.0, per_ray, device=device)[None, :, None]
    return (a + (b - a) * t).reshape(-1, 3)


def _cases_for(
    op: str,
    device: str,
    n_points: int,
    encoding: HashGridEncoding,
    position_grad: bool,
    rays: bool = False,
    half_reads: bool = False,
) -> dict:
    generator = torch.Generator(device=device).manual_seed(0)
    positions = (
        _ray_samples(n_points, device, generator)
        if rays
        else torch.rand(n_points, 3, device=device, generator=generator)
    )
    n_points = positions.shape[0]
    positions.requires_grad_(position_grad)
    table, resolutions = encoding.table, encoding.resolutions
    grad_out = torch.randn(n_points, encoding.out_dim, device=device, generator=generator)
    half = (True,) if half_reads else ()  # no fourth argument otherwise: an older kernel file benches too
    wrt = [table, positions] if position_grad else [table]

    def forward(fn):
        def run():
            with torch.no_grad():
                return fn(positions, table, resolutions, *half)

        return run

    def forward_backward(fn):
        def run():
            return torch.autograd.grad(fn(positions, table, resolutions, *half), wrt, grad_out)

        return run

    levels, rows, features = table.shape
    return {
        "op": op,
        "size": f"N={n_points} L={levels} F={features} T=2^{rows.bit_length() - 1}"
        + (" ray samples" if rays else "")
        + (" fp16 reads" if half_reads else ""),
        "items": n_points,
        "unit": "points",
        "kernel_fwd": forward(hash_encode),
        "kernel_fwdbwd": forward_backward(hash_encode),
        "ref_fwd": forward(_hash_encode_reference),
        "ref_fwdbwd": forward_backward(_hash_encode_reference),
    }


def bench_cases(device: str, quick: bool) -> list[dict]:
    """Hash encoding, backward into the table only and into table and positions; uniform points,
    then ray samples in order (table only); then both table-only cases reading a float16 copy of the
    table (``half_reads``). The uniform table-only case also runs with the value checks off."""
    if quick:
        n_points = 2**12
        encoding = HashGridEncoding(n_levels=4, log2_table_size=12, finest_resolution=128)
    else:
        n_points = 2**20
        encoding = HashGridEncoding(
            n_levels=16, n_features=2, log2_table_size=19, base_resolution=16, finest_resolution=2048
        )
    encoding = encoding.to(device)
    uniform = _cases_for("hash_encode", device, n_points, encoding, position_grad=False)
    return [
        {**uniform, "checks_off": True},  # also timed with the value checks off (bench_kernels)
        _cases_for("hash_encode+position_grad", device, n_points, encoding, position_grad=True),
        _cases_for("hash_encode", device, n_points, encoding, position_grad=False, rays=True),
    ] + (
        [
            _cases_for("hash_encode", device, n_points, encoding, position_grad=False, half_reads=True),
            _cases_for("hash_encode", device, n_points, encoding, position_grad=False, rays=True, half_reads=True),
        ]
        if "half_reads" in inspect.signature(hash_encode).parameters
        else []
    )
