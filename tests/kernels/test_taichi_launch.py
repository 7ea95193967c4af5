"""Launch plans (fastev_kernels.taichi_launch): the same results as Taichi's own launch, and the plan used."""

import subprocess
import sys

import pytest
import torch

from fastev_kernels.backend import ensure_taichi
from fastev_kernels.taichi_launch import planned
from kernel_support import DEVICE


@pytest.fixture(scope="module")
def ti():
    ensure_taichi(DEVICE)
    import taichi

    return taichi


@pytest.fixture(autouse=True)
def plans_on(monkeypatch):
    monkeypatch.setenv("FASTEV_TAICHI_PLANS", "1")  # whatever the suite's environment says


@pytest.fixture(scope="module")
def kernels(ti):
    """A kernel with every planned argument kind: arrays (scalar and vector elements, dtype-generic), a
    signed and an unsigned integer, a float and a template."""

    @ti.kernel
    def axpy(
        x: ti.types.ndarray(ndim=1),
        points: ti.types.ndarray(dtype=ti.math.vec3, ndim=1),
        out: ti.types.ndarray(ndim=2),
        shift: ti.i32,
        mask: ti.u32,
        scale: ti.f32,
        squared: ti.template(),
    ):
        for i in range(x.shape[0]):
            v = x[i] * scale + shift + ti.cast(mask & ti.u32(i), ti.f32)
            if ti.static(squared):
                v = v * v
            out[i, 0] = v
            out[i, 1] = points[i].sum()

    return axpy


def _expected(x, points, shift, mask, scale, squared):
    v = x.double() * scale + shift + (mask & torch.arange(x.shape[0], device=x.device)).double()
    v = v * v if squared else v
    return torch.stack((v, points.double().sum(dim=1)), dim=1)


def _counting(monkeypatch, kernel):
    """Count the calls that go through Taichi's own launch path."""
    calls = []
    primal = kernel._primal
    original = primal.launch_kernel
    monkeypatch.setattr(primal, "launch_kernel", lambda *a: calls.append(1) or original(*a))
    return calls


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_planned_launches_give_taichis_results_and_skip_its_path(kernels, monkeypatch, dtype):
    calls = _counting(monkeypatch, kernels)
    fast = planned(kernels)
    g = torch.Generator().manual_seed(0)
    for n, shift, mask, scale, squared in ((7, 2, 5, 0.5, False), (13, -3, 6, 2.0, False), (4, 1, 3, -1.5, True)):
        x = torch.rand(n, generator=g, dtype=dtype).to(DEVICE)
        points = torch.rand(n, 3, generator=g, dtype=torch.float32).to(DEVICE)
        out = torch.zeros(n, 2, dtype=dtype, device=DEVICE)
        fast(x, points, out, shift, mask, scale, squared)
        torch.testing.assert_close(
            out.double(), _expected(x, points, shift, mask, scale, squared), rtol=1e-5, atol=1e-5
        )
    # one call through Taichi for each kind (float/double arrays x template value); the second size is planned
    assert len(calls) == 2
    assert len(fast.plans) == 2


def test_a_plan_launches_new_sizes_and_values_without_taichis_path(kernels, monkeypatch):
    fast = planned(kernels)
    x, points, out = (torch.ones(3, device=DEVICE), torch.ones(3, 3, device=DEVICE), torch.zeros(3, 2, device=DEVICE))
    fast(x, points, out, 0, 0, 1.0, False)
    calls = _counting(monkeypatch, kernels)
    for n in (1, 5, 64):
        x, points = torch.full((n,), 2.0, device=DEVICE), torch.ones(n, 3, device=DEVICE)
        out = torch.zeros(n, 2, device=DEVICE)
        fast(x, points, out, 1, 0, 3.0, False)
        assert torch.equal(out[:, 0].cpu(), torch.full((n,), 7.0)) and torch.equal(
            out[:, 1].cpu(), torch.full((n,), 3.0)
        )
    assert calls == []


def test_tensors_that_need_taichis_own_path_keep_it(kernels, monkeypatch):
    fast = planned(kernels)
    calls = _counting(monkeypatch, kernels)
    x = torch.ones(4, device=DEVICE, requires_grad=True)
    points, out = torch.ones(4, 3, device=DEVICE), torch.zeros(4, 2, device=DEVICE)
    for _ in range(2):
        fast(x, points, out, 0, 0, 1.0, False)
    assert len(calls) == 2 and fast.plans == {}
    assert x.grad is not None  # what Taichi does for a tensor that requires grad, kept


def test_a_non_contiguous_tensor_is_refused_by_the_plan_as_by_taichi(kernels):
    fast = planned(kernels)
    points, out = torch.ones(4, 3, device=DEVICE), torch.zeros(4, 2, device=DEVICE)
    fast(torch.ones(4, device=DEVICE), points, out, 0, 0, 1.0, False)
    with pytest.raises(ValueError, match="contiguous"):
        fast(torch.ones(8, device=DEVICE)[::2], points, out, 0, 0, 1.0, False)


def test_plans_off_calls_taichi_every_time(kernels, monkeypatch):
    monkeypatch.setenv("FASTEV_TAICHI_PLANS", "0")
    fast = planned(kernels)
    calls = _counting(monkeypatch, kernels)
    for _ in range(3):
        fast(
            torch.ones(4, device=DEVICE),
            torch.ones(4, 3, device=DEVICE),
            torch.zeros(4, 2, device=DEVICE),
            0,
            0,
            1.0,
            False,
        )
    assert len(calls) == 3 and fast.plans == {}


def test_the_ops_kernels_are_planned():
    from fastev_kernels import compositing, hash_encoding, marching, occupancy, patch_grad
    from fastev_kernels.taichi_launch import _Planned

    ensure_taichi(DEVICE)
    made = [
        *compositing._kernels(3),
        *hash_encoding._kernels(2, True),
        marching._kernel(),
        occupancy._walk_kernel(),
        patch_grad._forward_kernel(),
        patch_grad._backward_kernel(True, True, False),
    ]
    assert all(isinstance(k, _Planned) for k in made)


def test_plans_are_made_again_after_taichi_is_initialised_again(tmp_path):
    # ti.init again (or ti.reset) destroys the program the plans launch into; a stale plan crashed the process
    code = """
import torch, taichi as ti
from fastev_kernels.backend import ensure_taichi
from fastev_kernels.taichi_launch import planned
ensure_taichi(torch.device("cpu"))

@ti.kernel
def fill(out: ti.types.ndarray(ndim=1), v: ti.f32):
    for i in range(out.shape[0]):
        out[i] = v

fast = planned(fill)
results = []
for round in range(3):
    for v in (1.0, 2.0):
        out = torch.zeros(5)
        fast(out, v)
        results.append(out.tolist())
    if round == 0:
        ti.init(arch=ti.cpu, log_level=ti.WARN)
    if round == 1:
        ti.reset()
        ti.init(arch=ti.cpu, log_level=ti.WARN)
print(results == [[1.0] * 5, [2.0] * 5] * 3, len(fast.plans))
"""
    script = tmp_path / "reinit.py"  # a file: Taichi reads its kernels' source
    script.write_text(code)
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.split()[-2:] == ["True", "1"]
