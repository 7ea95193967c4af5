"""tools/check_cuda.py (the GPU machine's first correctness check) on the CPU backends at its small size,
so that a broken check costs a test, not a device call."""
from __future__ import annotations

import pytest
import torch

from tool_loader import load_tool


def test_every_check_passes_on_the_cpu(capsys):
    assert load_tool("check_cuda").main(["--device", "cpu", "--size", "small"]) == 0
    out = capsys.readouterr().out
    for name in ("hash_encoding", "hash_half_reads", "patch_gradient", "marching", "compositing", "event_warp",
                 "occupancy_update", "occupancy_walk"):
        assert f"PASS {name}" in out
    assert "FAIL" not in out


def test_table_gradient_check_fails_a_wrong_gradient():
    from fastev_kernels.hash_encoding import HashGridEncoding, _hash_encode_reference

    tool = load_tool("check_cuda")
    torch.manual_seed(0)
    enc = HashGridEncoding(init_scale=1.0)
    x = torch.rand(512, 3)
    g = torch.randn(512, enc.table.shape[0] * enc.table.shape[2])
    (rt,) = torch.autograd.grad(_hash_encode_reference(x, enc.table, enc.resolutions), [enc.table], g)
    assert tool._table_grad_against_float64(x, enc.table, enc.resolutions, g, rt.clone(), rt, "t") >= 0.0
    wrong = rt.clone()
    wrong.view(-1)[123] += 1e-2 * rt.abs().max()
    with pytest.raises(AssertionError, match="float64"):   # one entry off by 1 % of the largest
        tool._table_grad_against_float64(x, enc.table, enc.resolutions, g, wrong, rt, "t")
