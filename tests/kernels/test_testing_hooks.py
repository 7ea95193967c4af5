"""fastev_kernels.testing: launch counts that nest, and the hash encoding's CPU backward forced and restored."""

from __future__ import annotations

import pytest
import torch

from fastev_kernels import testing
from fastev_kernels.patch_grad import patch_gradient
from kernel_support import DEVICE


def _one_launch():
    patch_gradient(torch.zeros(1, 2, 2, 1, device=DEVICE))


def test_nested_counts_each_see_their_own_launches():
    assert testing._counters == ()
    _one_launch()  # outside any block: counted nowhere
    with testing.count_launches() as outer:
        _one_launch()
        with testing.count_launches() as inner:  # equal contents at the start: each is its own
            _one_launch()
        _one_launch()
    _one_launch()
    assert outer == {"patch_gradient.forward": 3} and inner == {"patch_gradient.forward": 1}
    assert testing._counters == ()
    with pytest.raises(RuntimeError, match="boom"), testing.count_launches():
        raise RuntimeError("boom")
    assert testing._counters == ()


def test_forced_hash_backward_comes_back_and_unknown_kinds_are_refused():
    assert testing.hash_cpu_backward_by_level()
    with pytest.raises(RuntimeError, match="boom"), testing.hash_cpu_backward("atomic"):
        assert not testing.hash_cpu_backward_by_level()
        with testing.hash_cpu_backward("by_level"):
            assert testing.hash_cpu_backward_by_level()
        assert not testing.hash_cpu_backward_by_level()
        raise RuntimeError("boom")
    assert testing.hash_cpu_backward_by_level()
    with pytest.raises(ValueError, match="kind: expected one of"):
        with testing.hash_cpu_backward("serial"):
            pass


def test_host_sync_counts_name_each_kind_and_nest():
    x = torch.arange(6.0)
    with testing.count_host_syncs() as outer:
        _ = x * 2 + 1, x.sum(), x.reshape(2, 3)  # device work only: nothing counted
        assert sum(outer.values()) == 0
        with testing.count_host_syncs() as inner:
            _ = float(x.sum()), x.sum().item(), x.tolist()
        _ = x[x > 2], x.nonzero(), torch.repeat_interleave(x, torch.ones(6, dtype=torch.long))
        _ = torch.repeat_interleave(x, torch.ones(6, dtype=torch.long), output_size=6)  # size given: no wait
        _ = x.cpu(), x.numpy(), x.to("cpu"), torch.as_tensor([1.0], device="cpu")
    assert inner == {"read": 3}
    assert outer == {"read": 3, "value shape": 3, "to host": 2, "to device": 2}
    assert set(outer) <= set(testing.SYNC_KINDS)
