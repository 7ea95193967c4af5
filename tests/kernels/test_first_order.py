"""Every kernel op has first derivatives only: a backward asked to build a graph (create_graph=True)
raises, naming the op, instead of handing back gradients whose own derivatives are silently zero;
with FASTEV_KERNELS_REFERENCE=1 the torch references give second derivatives."""

from __future__ import annotations

import pytest
import torch

from fastev_kernels.compositing import composite
from fastev_kernels.event_warp import iwe_contrast, warp_events
from fastev_kernels.hash_encoding import hash_encode
from fastev_kernels.patch_grad import patch_gradient
from kernel_support import DEVICE


def _hash():
    gen = torch.Generator().manual_seed(0)
    x = (torch.rand(16, 3, generator=gen) * 0.8 + 0.1).to(DEVICE).requires_grad_(True)
    table = (torch.randn(2, 2**8, 2, generator=gen) * 0.1).to(DEVICE).requires_grad_(True)
    res = torch.tensor([4, 9], dtype=torch.int32, device=DEVICE)
    return x, lambda v: hash_encode(v, table, res).square().sum()


def _composite():
    gen = torch.Generator().manual_seed(1)
    sigmas = (torch.rand(12, generator=gen) * 3).to(DEVICE).requires_grad_(True)
    values = torch.rand(12, 3, generator=gen).to(DEVICE)
    t0 = torch.arange(12, dtype=torch.float32, device=DEVICE) % 6 * 0.1
    info = torch.tensor([[0, 6], [6, 6]], dtype=torch.int32, device=DEVICE)
    return sigmas, lambda s: composite(s, values, t0, t0 + 0.1, info, 0.0)[0].square().sum()


def _patch():
    gen = torch.Generator().manual_seed(2)
    v = torch.rand(2, 3, 3, 1, generator=gen).to(DEVICE).requires_grad_(True)
    return v, lambda x: sum(g.square().sum() for g in patch_gradient(x))


def _warp():
    gen = torch.Generator().manual_seed(3)
    xs, ys = (torch.rand(200, generator=gen) * 10).to(DEVICE), (torch.rand(200, generator=gen) * 8).to(DEVICE)
    dts, w = (torch.rand(200, generator=gen) - 0.5).to(DEVICE), torch.ones(200, device=DEVICE)
    wid = torch.zeros(200, dtype=torch.int32, device=DEVICE)
    p = torch.tensor([[1.5, -0.5]], device=DEVICE, requires_grad=True)
    return p, lambda q: warp_events(xs, ys, dts, w, wid, q, model="translation", height=8, width=10).square().sum()


def _contrast():
    gen = torch.Generator().manual_seed(4)
    iwe = torch.rand(2, 8, 10, generator=gen).to(DEVICE).requires_grad_(True)
    return iwe, lambda x: iwe_contrast(x, sigma=1.0).sum()


CASES = {
    "hash_encode": _hash,
    "composite": _composite,
    "patch_gradient": _patch,
    "warp_events": _warp,
    "iwe_contrast": _contrast,
}


@pytest.mark.parametrize("op", sorted(CASES))
def test_second_derivative_is_refused_by_name(op):
    x, f = CASES[op]()
    (g,) = torch.autograd.grad(f(x), x)  # first derivatives: fine
    assert g.abs().sum() > 0
    with pytest.raises(RuntimeError, match=f"{op}: the kernel has first derivatives only.*FASTEV_KERNELS_REFERENCE"):
        torch.autograd.grad(f(x), x, create_graph=True)


@pytest.mark.parametrize("op", ["hash_encode", "composite", "patch_gradient"])
def test_the_reference_gives_second_derivatives(op, monkeypatch):
    x, f = CASES[op]()
    monkeypatch.setenv("FASTEV_KERNELS_REFERENCE", "1")
    (g,) = torch.autograd.grad(f(x), x, create_graph=True)
    (h,) = torch.autograd.grad(g.square().sum(), x)
    assert torch.isfinite(h).all() and h.abs().sum() > 0
