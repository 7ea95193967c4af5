"""The host-side fast paths of the ops: the cheaper checks still refuse a bad tensor after a good one of the same
kind, the ops' launches after the first take their plans (never Taichi's own path), and the stand-ins for
unread arguments change no result."""

import gc

import pytest
import torch

from fastev_kernels import backend, taichi_launch, value_checks
from fastev_kernels.backend import KernelInputError, check_tensor, ensure_taichi, fetch_checked
from fastev_kernels.compositing import _composite_reference, composite
from fastev_kernels.hash_encoding import hash_encode
from fastev_kernels.marching import march_rays
from fastev_kernels.occupancy import OccupancyGrid
from fastev_kernels.patch_grad import patch_gradient
from kernel_support import DEVICE

OTHER = "cuda" if DEVICE.type == "cpu" else "cpu"


@pytest.mark.parametrize(
    "bad, kw, message",
    [
        (
            torch.zeros(4, 3, dtype=torch.float64),
            dict(dtype=torch.float32),
            "x: expected dtype torch.float32, got torch.float64",
        ),
        (
            torch.zeros(4, 3, dtype=torch.int32),
            dict(dtype=(torch.float32, torch.float64)),
            "x: expected dtype torch.float32 or torch.float64, got torch.int32",
        ),
        (torch.zeros(4, 2), dict(shape=(None, 3)), "x: expected shape [*, 3], got [4, 2]"),
        (torch.zeros(4, 3, 1), dict(shape=(None, 3)), "x: expected shape [*, 3], got [4, 3, 1]"),
        (torch.zeros(5, 3), dict(shape=(4, None)), "x: expected shape [4, *], got [5, 3]"),
        (torch.zeros(3, 4).t(), dict(shape=(None, 3)), "x: expected a contiguous tensor (call .contiguous())"),
        ([1.0], dict(), "x: expected a torch.Tensor, got list"),
    ],
)
def test_check_tensor_refuses_after_a_good_tensor_of_the_same_kind(bad, kw, message):
    check_tensor("x", torch.zeros(4, 3), dtype=torch.float32 if "dtype" not in kw else kw["dtype"], shape=(None, 3))
    with pytest.raises(KernelInputError) as err:
        check_tensor("x", bad, **kw)
    assert str(err.value) == message and err.value.argument == "x"


@pytest.mark.parametrize("device", ["cpu", torch.device("cpu"), "meta", torch.device("meta")])
def test_check_tensor_compares_devices_given_as_names_or_devices(device):
    t = torch.zeros(2)
    if torch.device(device).type == "cpu":
        check_tensor("x", t, device=device)
    else:
        with pytest.raises(KernelInputError, match=f"x: expected a tensor on {device}, got cpu"):
            check_tensor("x", t, device=device)


def test_ensure_taichi_fast_path_still_refuses_the_other_device():
    ensure_taichi(DEVICE)
    ensure_taichi(DEVICE)  # initialised: the fast path
    ensure_taichi(DEVICE.type)  # a name takes the slow path, to the same answer
    with pytest.raises(KernelInputError, match="device: expected"):
        ensure_taichi(torch.device(OTHER))
    with pytest.raises(KernelInputError, match="device: expected cpu or cuda tensors"):
        ensure_taichi(torch.device("meta"))


def test_the_switches_follow_os_environ(monkeypatch):
    monkeypatch.setenv("FASTEV_KERNELS_REFERENCE", "1")
    assert backend.force_reference()
    monkeypatch.setenv("FASTEV_KERNELS_REFERENCE", "0")
    assert not backend.force_reference()
    monkeypatch.setenv("FASTEV_TAICHI_PLANS", "0")
    assert not taichi_launch.plans_enabled()
    monkeypatch.delenv("FASTEV_TAICHI_PLANS")
    assert taichi_launch.plans_enabled()


def test_fetch_checked_without_checks_reads_the_value():
    assert fetch_checked(torch.tensor(7, dtype=torch.int64, device=DEVICE)) == 7
    assert fetch_checked(torch.tensor([2**40], device=DEVICE)) == 2**40
    with pytest.raises(KernelInputError, match="x: expected"):
        fetch_checked(torch.tensor(1, device=DEVICE), (torch.tensor(True, device=DEVICE), "x: expected no flag"))


class _Counting:
    """A Taichi kernel that counts the calls that reach it (Taichi's own launch path)."""

    def __init__(self, kernel, calls):
        self._kernel, self._calls = kernel, calls

    def __getattr__(self, name):
        return getattr(self._kernel, name)

    def __call__(self, *args):
        self._calls.append(getattr(self._kernel, "__name__", "?"))
        return self._kernel(*args)


def _step(seed: int, grad_weights: bool, position_grad: bool):
    """One call of each op on fresh tensors (forward and backward); returns what they gave."""
    g = torch.Generator().manual_seed(seed)
    n_rays, per = 16, 5
    sigmas = (torch.rand(n_rays * per, generator=g) * 4).to(DEVICE).requires_grad_()
    values = torch.rand(n_rays * per, 3, generator=g).to(DEVICE).requires_grad_()
    t0 = torch.rand(n_rays * per, generator=g).to(DEVICE)
    info = torch.stack((torch.arange(n_rays) * per, torch.randint(0, per + 1, (n_rays,), generator=g)), 1)
    info = info.to(torch.int32).to(DEVICE)
    c, d, o, w = composite(sigmas, values, t0, t0 + 0.1, info)
    loss = c.sum() + o.sum() + (w.square().sum() if grad_weights else 0.0)
    loss.backward()
    patches = torch.rand(4, 3, 3, 2, generator=g).to(DEVICE).requires_grad_()
    gx, gy = patch_gradient(patches)
    (gx.square().sum() + gy.sum()).backward()
    table = torch.rand(4, 2**8, 2, generator=g).to(DEVICE).requires_grad_()
    res = torch.tensor([4, 8, 16, 32], dtype=torch.int32, device=DEVICE)
    pos = torch.rand(40, 3, generator=g).to(DEVICE).requires_grad_(position_grad)
    hash_encode(pos, table, res).square().sum().backward()
    grid = OccupancyGrid([-1, -1, -1, 1, 1, 1], resolution=8).to(DEVICE)
    rays_o = torch.tensor([[0.0, 0.0, -3.0]]).repeat(6, 1).to(DEVICE)
    rays_d = torch.nn.functional.normalize(torch.randn(6, 3, generator=g) * 0.1 + torch.tensor([0.0, 0.0, 1.0]), dim=1)
    s = march_rays(rays_o, rays_d.to(DEVICE), grid, near=0.1, far=6.0, step_size=0.1, jitter=torch.rand(6).to(DEVICE))
    return (c, d, o, w, sigmas.grad, values.grad, gx, gy, patches.grad, table.grad, pos.grad, s.packed_info, s.t_starts)


@pytest.mark.parametrize("grad_weights, position_grad", [(False, False), (True, True)])
@pytest.mark.parametrize("checks", [True, False])
def test_the_ops_launch_from_plans_after_their_first_call(monkeypatch, grad_weights, position_grad, checks):
    monkeypatch.setenv("FASTEV_TAICHI_PLANS", "1")
    with value_checks(checks):
        _step(0, grad_weights, position_grad)  # the first call of each kind goes through Taichi
        calls = []
        for kernel in [o for o in gc.get_objects() if type(o) is taichi_launch._Planned]:
            monkeypatch.setattr(kernel, "kernel", _Counting(kernel.kernel, calls))
        _step(1, grad_weights, position_grad)
    assert calls == []


def test_composite_stand_ins_give_the_reference_gradients():
    g = torch.Generator().manual_seed(3)
    n_rays, per = 9, 6
    sigmas = (torch.rand(n_rays * per, generator=g) * 4).double().to(DEVICE)
    values = torch.rand(n_rays * per, 2, generator=g).double().to(DEVICE)
    t0 = torch.rand(n_rays * per, generator=g).double().to(DEVICE)
    info = torch.stack((torch.arange(n_rays) * per, torch.randint(0, per + 1, (n_rays,), generator=g)), 1)
    info = info.to(torch.int32).to(DEVICE)
    for outputs in ((0,), (1,), (2,), (3,), (0, 2), (0, 1, 2, 3)):
        got, want = [], []
        for fn, dtype, into in ((composite, torch.float32, got), (_composite_reference, torch.float64, want)):
            s, v = sigmas.to(dtype).requires_grad_(), values.to(dtype).requires_grad_()
            out = fn(s, v, t0.to(dtype), (t0 + 0.1).to(dtype), info)
            loss = sum(
                (out[i] * torch.linspace(0.5, 1.5, out[i].numel(), device=DEVICE).view(out[i].shape)).sum()
                for i in outputs
            )
            grads = torch.autograd.grad(loss, (s, v), allow_unused=True)
            into.extend(torch.zeros_like(t) if gr is None else gr for gr, t in zip(grads, (s, v)))
        for a, b in zip(got, want):
            torch.testing.assert_close(a.double(), b, rtol=1e-4, atol=1e-5)


def test_composite_without_samples_gives_zeros():
    for n_rays, n_samples in ((3, 0), (0, 4)):
        sigmas = torch.ones(n_samples, device=DEVICE, requires_grad=True)
        values = torch.ones(n_samples, 2, device=DEVICE, requires_grad=True)
        t0 = torch.zeros(n_samples, device=DEVICE)
        info = torch.zeros(n_rays, 2, dtype=torch.int32, device=DEVICE)
        c, d, o, w = composite(sigmas, values, t0, t0 + 0.1, info)
        assert not c.any() and not d.any() and not o.any() and not w.any()
        assert c.shape == (n_rays, 2) and w.shape == (n_samples,)
