"""Tests of fastev_kernels.patch_grad: Taichi kernel vs torch reference vs numpy.gradient."""

import doctest

import numpy as np
import pytest
import torch

from fastev_kernels import patch_grad, testing
from fastev_kernels.patch_grad import _patch_gradient_reference, patch_gradient
from kernel_support import DEVICE, refused

SIZES = [(n, c) for n in (2, 3, 4) for c in (1, 3)] + [(3, 2)]  # (3, 2): an even channel count too


def _values(n, c, n_patches=37, dtype=torch.float32, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(n_patches, n, n, c, generator=gen).to(dtype).to(DEVICE)


def _grads(fn, values, grad_gx, grad_gy):
    """d(sum gx*grad_gx + sum gy*grad_gy)/d values; a None grad leaves that output unused."""
    values = values.clone().requires_grad_(True)
    gx, gy = fn(values)
    outputs = [o for o, g in ((gx, grad_gx), (gy, grad_gy)) if g is not None]
    grads = [g for g in (grad_gx, grad_gy) if g is not None]
    return torch.autograd.grad(outputs, values, grads)[0]


@pytest.mark.parametrize("n, c", SIZES)
def test_forward_matches_reference_and_numpy(n, c):
    values = _values(n, c)
    gx, gy = patch_gradient(values)
    rx, ry = _patch_gradient_reference(values)
    torch.testing.assert_close(gx, rx)
    torch.testing.assert_close(gy, ry)
    np.testing.assert_array_equal(gx.cpu().numpy(), np.gradient(values.cpu().numpy(), axis=2))
    np.testing.assert_array_equal(gy.cpu().numpy(), np.gradient(values.cpu().numpy(), axis=1))


@pytest.mark.parametrize("n, c", SIZES)
@pytest.mark.parametrize("which", ["both", "gx", "gy"])
def test_backward_matches_reference(n, c, which):
    values = _values(n, c)
    gen = torch.Generator().manual_seed(1)
    grad_gx = torch.randn(values.shape, generator=gen).to(DEVICE) if which in ("both", "gx") else None
    grad_gy = torch.randn(values.shape, generator=gen).to(DEVICE) if which in ("both", "gy") else None
    torch.testing.assert_close(
        _grads(patch_gradient, values, grad_gx, grad_gy), _grads(_patch_gradient_reference, values, grad_gx, grad_gy)
    )


@pytest.mark.parametrize("n, c", SIZES)
def test_gradcheck_float64_reference_and_kernel(n, c):
    values = _values(n, c, n_patches=2, dtype=torch.float64).requires_grad_(True)
    assert torch.autograd.gradcheck(_patch_gradient_reference, (values,))
    assert torch.autograd.gradcheck(patch_gradient, (values,))


def test_patches_are_independent():
    values = _values(3, 2, n_patches=4)
    gx, gy = patch_gradient(values)
    changed = values.clone()
    changed[1] += torch.randn(changed[1].shape, device=DEVICE) * 10
    cx, cy = patch_gradient(changed)
    keep = torch.tensor([0, 2, 3], device=DEVICE)
    assert torch.equal(cx[keep], gx[keep]) and torch.equal(cy[keep], gy[keep])
    assert not torch.equal(cx[1], gx[1])


def test_linear_ramp_has_constant_gradient():
    n = 4
    y, x = torch.meshgrid(
        torch.arange(n, dtype=torch.float32, device=DEVICE),
        torch.arange(n, dtype=torch.float32, device=DEVICE),
        indexing="ij",
    )
    values = (3.0 * x - 2.0 * y)[None, ..., None].repeat(5, 1, 1, 2).contiguous()
    gx, gy = patch_gradient(values)
    assert torch.all(gx == 3.0) and torch.all(gy == -2.0)


def test_kernel_is_what_runs_unless_reference_is_forced(monkeypatch):
    values = _values(2, 3).requires_grad_(True)
    with testing.count_launches() as launches:
        gx, gy = patch_gradient(values)
        (gx.sum() + gy.square().sum()).backward()
    assert launches == {"patch_gradient.forward": 1, "patch_gradient.backward": 1}
    kernel_grad = values.grad.clone()
    values.grad = None
    monkeypatch.setenv("FASTEV_KERNELS_REFERENCE", "1")
    with testing.count_launches() as launches:
        forced = patch_gradient(values)
        (forced[0].sum() + forced[1].square().sum()).backward()
    assert launches == {}
    torch.testing.assert_close(forced, (gx, gy))  # the switch gives what the kernel gave
    torch.testing.assert_close(values.grad, kernel_grad)


def test_empty_batch():
    values = torch.zeros(0, 2, 2, 3, device=DEVICE, requires_grad=True)
    gx, gy = patch_gradient(values)
    assert gx.shape == gy.shape == (0, 2, 2, 3)
    (gx.sum() + gy.sum()).backward()
    assert values.grad.shape == (0, 2, 2, 3)


@pytest.mark.parametrize(
    "values",
    [
        torch.zeros(4, 2, 3, 1),  # not square
        torch.zeros(4, 1, 1, 1),  # n < 2
        torch.zeros(4, 2, 2),  # 3-D
        torch.zeros(4, 2, 2, 3, dtype=torch.float16),  # dtype
        torch.zeros(4, 2, 2, 3, dtype=torch.int32),  # dtype
        torch.zeros(4, 3, 2, 2).permute(0, 2, 3, 1),  # non-contiguous
        torch.zeros(4, 2, 2, 3, device="meta"),  # device
    ],
)
def test_bad_inputs_raise(values):
    if values.device.type != "meta":
        values = values.to(DEVICE)  # (keeps the strides: the permuted one stays non-contiguous)
    with refused("values"):
        patch_gradient(values)


@pytest.mark.cpu_only("the examples' tensors are CPU tensors")
def test_docstring_examples_run():
    result = doctest.testmod(patch_grad, raise_on_error=False)
    assert result.attempted > 0 and result.failed == 0
