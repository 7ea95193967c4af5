"""Benchmark cases for the multi-resolution hash encoding (``fastev_kernels.hash_encoding``).

``bench_cases(device, quick)`` returns zero-argument callables over pre-built inputs; a runner
times them (CUDA-synchronised medians). Realistic size: 2**20 points, 16 levels x 2 features,
2**19 rows per level, resolutions 16 to 2048.
"""
import torch

from fastev_kernels.hash_encoding import HashGridEncoding, _hash_encode_reference, hash_encode


def _cases_for(op: str, device: str, n_points: int, encoding: HashGridEncoding, position_grad: bool) -> dict:
    generator = torch.Generator(device=device).manual_seed(0)
    positions = torch.rand(n_points, 3, device=device, generator=generator)
    positions.requires_grad_(position_grad)
    table, resolutions = encoding.table, encoding.resolutions
    grad_out = torch.randn(n_points, encoding.out_dim, device=device, generator=generator)
    wrt = [table, positions] if position_grad else [table]

    def forward(fn):
        def run():
            with torch.no_grad():
                return fn(positions, table, resolutions)
        return run

    def forward_backward(fn):
        def run():
            return torch.autograd.grad(fn(positions, table, resolutions), wrt, grad_out)
        return run

    levels, rows, features = table.shape
    return {
        "op": op,
        "size": f"N={n_points} L={levels} F={features} T=2^{rows.bit_length() - 1}",
        "items": n_points,
        "unit": "points",
        "kernel_fwd": forward(hash_encode),
        "kernel_fwdbwd": forward_backward(hash_encode),
        "ref_fwd": forward(_hash_encode_reference),
        "ref_fwdbwd": forward_backward(_hash_encode_reference),
    }


def bench_cases(device: str, quick: bool) -> list[dict]:
    """Hash encoding, backward into the table only and into table and positions."""
    if quick:
        n_points = 2 ** 12
        encoding = HashGridEncoding(n_levels=4, log2_table_size=12, finest_resolution=128)
    else:
        n_points = 2 ** 20
        encoding = HashGridEncoding(n_levels=16, n_features=2, log2_table_size=19,
                                    base_resolution=16, finest_resolution=2048)
    encoding = encoding.to(device)
    return [
        _cases_for("hash_encode", device, n_points, encoding, position_grad=False),
        _cases_for("hash_encode+position_grad", device, n_points, encoding, position_grad=True),
    ]
