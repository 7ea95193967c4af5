"""composite: Taichi forward/backward against the torch reference, gradcheck, edge cases."""

import math

import pytest
import torch

from fastev_kernels import compositing, testing
from fastev_kernels.compositing import _composite_reference, composite
from kernel_support import DEVICE, ON_CUDA, close_scaled, refused

# Kernel against reference: the kernels agree to ~1e-7 here, while typical sigma gradients of these rays
# are ~1e-3 and value gradients ~2e-3, so an absolute floor of 1e-6 still checks every entry.
OUT_TOL = dict(rtol=1e-5, atol=1e-6)
GRAD_TOL = dict(rtol=1e-5, atol=1e-6)


def assert_kernel_close(got, want, tol=GRAD_TOL):
    """Kernel against reference at ``tol``; on CUDA (another exp, lanes summed in another order) at 1e-3
    relative and 1e-4 of the largest value."""
    if ON_CUDA:
        close_scaled(got, want, rtol=1e-3, atol_rel=1e-4)
    else:
        torch.testing.assert_close(got, want, **tol)


def random_rays(seed, n_rays=64, max_count=40, channels=3, sigma_scale=30.0, dtype=torch.float32):
    """Packed samples with varied counts (including empty rays) and a few dense rays."""
    gen = torch.Generator().manual_seed(seed)
    counts = torch.randint(0, max_count + 1, (n_rays,), generator=gen)
    counts[:3] = torch.tensor([0, 1, max_count])
    n = int(counts.sum())
    starts = torch.cumsum(counts, 0) - counts
    info = torch.stack((starts, counts), 1).to(torch.int32)
    dt = 0.01 + 0.05 * torch.rand(n, generator=gen)
    first = torch.repeat_interleave(starts, counts)
    t_ends = torch.cumsum(dt, 0)
    t_starts = t_ends - dt
    base = t_starts[first] - 0.5
    sigmas = sigma_scale * torch.rand(n, generator=gen) ** 2
    sigmas[torch.rand(n, generator=gen) < 0.1] = 0.0
    values = torch.rand(n, channels, generator=gen)
    return [x.to(dtype).to(DEVICE) for x in (sigmas, values, t_starts - base, t_ends - base)] + [info.to(DEVICE)]


def outputs_and_grads(fn, sigmas, values, t_starts, t_ends, info, seed, use=(True, True, True, True)):
    sigmas = sigmas.clone().requires_grad_(True)
    values = values.clone().requires_grad_(True)
    out = fn(sigmas, values, t_starts, t_ends, info)
    gen = torch.Generator().manual_seed(seed)
    loss = sum(
        (torch.randn(o.shape, generator=gen, dtype=o.dtype).to(o.device) * o).sum() for o, u in zip(out, use) if u
    )
    grads = torch.autograd.grad(loss, (sigmas, values), allow_unused=True)
    g_sigma, g_values = (torch.zeros_like(x) if g is None else g for g, x in zip(grads, (sigmas, values)))
    return out, g_sigma, g_values


def assert_all_close(got, want):
    """Four outputs, then the sigma and value gradients, of the kernel against the reference."""
    for g, w in zip(got[0], want[0]):
        assert_kernel_close(g, w, OUT_TOL)
    assert_kernel_close(got[1], want[1])
    assert_kernel_close(got[2], want[2])


@pytest.mark.parametrize("channels", [1, 3])
@pytest.mark.parametrize("threshold", [0.0, 1e-4, 0.3])
def test_forward_backward_match_reference(channels, threshold):
    """Every output and both gradients, with no early stop (0), the default stop and an early one (0.3)."""
    inputs = random_rays(channels, channels=channels)
    got = outputs_and_grads(lambda *a: composite(*a, transmittance_threshold=threshold), *inputs, seed=0)
    want = outputs_and_grads(lambda *a: _composite_reference(*a, threshold), *inputs, seed=0)
    assert_all_close(got, want)
    g_sigma = got[1].abs()
    assert g_sigma[g_sigma > 0].median() > 100 * GRAD_TOL["atol"]  # the tolerance is small against them
    if threshold > 0:  # samples with density but no weight: past a stop
        assert ((got[0][3] == 0) & (inputs[0] > 0)).any()


@pytest.mark.parametrize(
    "use",
    [
        (True, False, False, False),
        (False, True, False, False),
        (False, False, True, False),
        (False, False, False, True),
    ],
)
def test_gradients_from_each_output_alone(use):
    inputs = random_rays(11, n_rays=32)
    got = outputs_and_grads(composite, *inputs, seed=1, use=use)
    want = outputs_and_grads(_composite_reference, *inputs, seed=1, use=use)
    assert_kernel_close(got[1], want[1])
    assert_kernel_close(got[2], want[2])


def test_reference_gradcheck_float64():
    sigmas, values, t_starts, t_ends, info = random_rays(
        5, n_rays=6, max_count=6, channels=2, sigma_scale=20.0, dtype=torch.float64
    )
    sigmas = sigmas.clamp(min=0.1).requires_grad_(True)
    values = values.requires_grad_(True)
    fn = lambda s, v: _composite_reference(s, v, t_starts, t_ends, info, 0.0)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (sigmas, values))


def test_kernel_gradient_against_finite_differences():
    sigmas, values, t_starts, t_ends, info = random_rays(6, n_rays=4, max_count=8, channels=1, sigma_scale=10.0)
    sigmas = sigmas.clamp(min=0.5)
    w = torch.randn(4, 1, device=DEVICE)

    def loss(s):
        color, depth, opacity, _ = composite(s, values, t_starts, t_ends, info)
        return (color * w).sum() + depth.sum() + opacity.sum()

    s = sigmas.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(loss(s), s)
    eps = 1e-2
    for i in range(sigmas.numel()):
        e = torch.zeros_like(sigmas)
        e[i] = eps
        fd = (loss(sigmas + e) - loss(sigmas - e)) / (2 * eps)
        assert grad[i].item() == pytest.approx(fd.item(), rel=2e-2, abs=1e-4)


def test_edge_cases():
    # ray 0: empty; ray 1: one sample; ray 2: opaque first sample terminates the ray; ray 3: sigma 0
    sigmas = torch.tensor([2.0, 1e4, 5.0, 7.0, 0.0, 0.0], device=DEVICE)
    values = torch.tensor([[0.5], [1.0], [0.3], [0.2], [0.9], [0.9]], device=DEVICE)
    t_starts = torch.tensor([1.0, 2.0, 2.1, 2.2, 0.0, 0.5], device=DEVICE)
    t_ends = t_starts + torch.tensor([0.5, 0.1, 0.1, 0.1, 0.5, 0.5], device=DEVICE)
    info = torch.tensor([[0, 0], [0, 1], [1, 3], [4, 2]], dtype=torch.int32, device=DEVICE)
    s = sigmas.clone().requires_grad_(True)
    v = values.clone().requires_grad_(True)
    color, depth, opacity, weights = composite(s, v, t_starts, t_ends, info)
    a = 1.0 - math.exp(-1.0)
    torch.testing.assert_close(weights, torch.tensor([a, 1.0, 0.0, 0.0, 0.0, 0.0], device=DEVICE))
    torch.testing.assert_close(color[:, 0], torch.tensor([0.0, 0.5 * a, 1.0, 0.0], device=DEVICE))
    torch.testing.assert_close(depth, torch.tensor([0.0, 1.25 * a, 2.05, 0.0], device=DEVICE))
    torch.testing.assert_close(opacity, torch.tensor([0.0, a, 1.0, 0.0], device=DEVICE))
    (color.sum() + depth.sum() + opacity.sum()).backward()
    assert (s.grad[2:4] == 0).all() and (v.grad[2:4] == 0).all()  # after termination
    torch.testing.assert_close(v.grad[:, 0], torch.tensor([a, 1.0, 0.0, 0.0, 0.0, 0.0], device=DEVICE))
    # d/dsigma of (0.5 + 1.25 + 1) * (1 - exp(-0.5 sigma)) at sigma = 2
    assert s.grad[0].item() == pytest.approx(2.75 * 0.5 * math.exp(-1.0), rel=1e-5)
    # sigma 0: weight 0, but the gradient is dt * (T_next * dL/dw_i - sum_{k>i} w_k dL/dw_k)
    torch.testing.assert_close(
        s.grad[4:], torch.tensor([0.5 * (0.9 + 0.25 + 1), 0.5 * (0.9 + 0.75 + 1)], device=DEVICE)
    )
    ref = _composite_reference(sigmas, values, t_starts, t_ends, info)
    for g, w in zip((color, depth, opacity, weights), ref):
        torch.testing.assert_close(g, w)


def test_no_samples_and_gaps_in_packing():
    empty = torch.zeros(0, device=DEVICE)
    out = composite(
        empty, torch.zeros(0, 3, device=DEVICE), empty, empty, torch.zeros(5, 2, dtype=torch.int32, device=DEVICE)
    )
    assert out[0].shape == (5, 3) and (out[0] == 0).all() and out[3].shape == (0,)
    sigmas, values, t_starts, t_ends, info = random_rays(8, n_rays=16)
    sparse = info[::2].contiguous()  # every other ray: samples in between unused
    got = outputs_and_grads(composite, sigmas, values, t_starts, t_ends, sparse, seed=2)
    want = outputs_and_grads(_composite_reference, sigmas, values, t_starts, t_ends, sparse, seed=2)
    assert_all_close(got, want)


def test_kernel_really_runs_and_reference_switch(monkeypatch):
    inputs = random_rays(9, n_rays=8)
    with testing.count_launches() as launches:
        got = outputs_and_grads(composite, *inputs, seed=3)
    assert launches == {"composite.forward": 1, "composite.backward": 1}
    monkeypatch.setenv("FASTEV_KERNELS_REFERENCE", "1")
    with testing.count_launches() as launches:
        ref = outputs_and_grads(composite, *inputs, seed=3)
    assert launches == {}
    assert_all_close(got, ref)  # the switch gives the reference's result


def test_bad_inputs():
    sigmas, values, t_starts, t_ends, info = random_rays(10, n_rays=4)
    with refused("sigmas"):
        composite(sigmas.double(), values, t_starts, t_ends, info)
    with refused("values"):
        composite(sigmas, values[:-1], t_starts, t_ends, info)
    with refused("values"):
        composite(sigmas, values.t().contiguous().t(), t_starts, t_ends, info)
    with refused("t_ends"):
        composite(sigmas, values, t_starts, t_ends.to("meta"), info)
    with refused("packed_info"):
        composite(sigmas, values, t_starts, t_ends, info.long())
    bad = info.clone()
    bad[-1, 1] += 1
    with refused("packed_info"):
        composite(sigmas, values, t_starts, t_ends, bad)


@pytest.mark.parametrize("samples_per_lane", [1, 3, 10_000])
def test_any_lane_split_matches_reference(monkeypatch, samples_per_lane):
    """One lane per sample (up to MAX_LANES), a few samples a lane, one lane per ray: same result,
    including lanes that start after the ray terminated and lanes past a short ray's end."""
    monkeypatch.setattr(compositing, "SAMPLES_PER_LANE", samples_per_lane)
    inputs = random_rays(12, n_rays=24, max_count=90, sigma_scale=80.0)
    lanes = compositing.lanes_for(inputs[0].shape[0], 24)
    assert lanes == {1: compositing.MAX_LANES, 3: math.ceil(inputs[0].shape[0] / 24 / 3), 10_000: 1}[samples_per_lane]
    got = outputs_and_grads(composite, *inputs, seed=4)
    want = outputs_and_grads(_composite_reference, *inputs, seed=4)
    assert_all_close(got, want)
    assert (1.0 - got[0][2]).min() < 1e-4  # some rays terminated early
