"""fastev_kernels.event_warp: the Warp kernel against its torch reference, semantics, edge cases."""

from __future__ import annotations

import functools

import pytest
import torch

from fastev_kernels import event_warp as ew
from fastev_kernels import testing
from fastev_kernels.event_warp import _warp_events_reference, iwe_contrast, param_count, warp_events
from kernel_support import DEVICE, ON_CUDA, close_scaled, refused

H, WD = 20, 30
GRID = (2, 3)

# tensors of the tests' own values, on the test device
_tensor, _zeros, _ones, _linspace = (
    functools.partial(f, device=DEVICE) for f in (torch.tensor, torch.zeros, torch.ones, torch.linspace)
)


def _iwe_close(got, want):
    """Kernel against reference: images to 1e-4; on CUDA (votes added in any order) to 1e-3 relative and
    1e-4 of the largest value."""
    if ON_CUDA:
        close_scaled(got, want, rtol=1e-3, atol_rel=1e-4)
    else:
        torch.testing.assert_close(got, want, atol=1e-4, rtol=1e-4)


def _grad_close(got, want):
    """Kernel against reference: parameter gradients to 1e-3; on CUDA to 1e-3 relative and 1e-3 of the
    largest value (sums over thousands of events, in any order)."""
    if ON_CUDA:
        close_scaled(got, want, rtol=1e-3, atol_rel=1e-3)
    else:
        torch.testing.assert_close(got, want, atol=1e-3, rtol=1e-3)


def _inputs(
    model: str, n: int = 3000, windows: int = 3, dtype=torch.float32, seed: int = 0, height: int = H, width: int = WD
):
    g = torch.Generator().manual_seed(seed)
    xs = torch.rand(n, generator=g, dtype=dtype) * width
    ys = torch.rand(n, generator=g, dtype=dtype) * height
    dts = torch.rand(n, generator=g, dtype=dtype) - 0.5
    weights = torch.randn(n, generator=g, dtype=dtype)
    wid = torch.randint(0, windows, (n,), generator=g, dtype=torch.int32)
    k = param_count(model, GRID)
    scale = 0.2 if model == "homography" else 6.0
    params = torch.randn(windows, k, generator=g, dtype=dtype) * scale
    return [t.to(DEVICE) for t in (xs, ys, dts, weights, wid, params)]


def _run(fn, args, model, **kw):
    xs, ys, dts, weights, wid, params = args
    return fn(
        xs,
        ys,
        dts,
        weights,
        wid,
        params,
        model=model,
        height=kw.get("height", H),
        width=kw.get("width", WD),
        patch_grid=GRID,
    )


@pytest.mark.parametrize("model", ew.MODELS)
@pytest.mark.parametrize("sort", [False, True])  # sorted by window: long runs of one window a thread
def test_forward_and_backward_match_reference(model, sort):
    args = _inputs(model)
    if sort:
        order = torch.argsort(args[4], stable=True)
        args = [t[order].contiguous() for t in args[:5]] + [args[5]]
    p_k = args[5].clone().requires_grad_(True)
    p_r = args[5].clone().requires_grad_(True)
    iwe_k = _run(warp_events, args[:5] + [p_k], model)
    iwe_r = _run(_warp_events_reference, args[:5] + [p_r], model)
    _iwe_close(iwe_k, iwe_r)
    assert iwe_k.abs().sum() > 0
    grad_out = torch.randn_like(iwe_k)
    (g_k,) = torch.autograd.grad(iwe_k, p_k, grad_out)
    (g_r,) = torch.autograd.grad(iwe_r, p_r, grad_out)
    _grad_close(g_k, g_r)
    assert g_k.abs().sum() > 0


@pytest.mark.parametrize("model", ew.MODELS)
def test_reference_gradcheck_float64(model):
    xs, ys, dts, weights, wid, params = _inputs(model, n=40, windows=2, dtype=torch.float64, seed=3)
    params = params.clone().requires_grad_(True)

    def f(p):
        return _warp_events_reference(xs, ys, dts, weights, wid, p, model=model, height=H, width=WD, patch_grid=GRID)

    assert torch.autograd.gradcheck(f, (params,), eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("model", ew.MODELS)
def test_kernel_backward_against_finite_differences(model):
    # smooth objective (contrast) so that the float32 kernel gradient is checked without the reference
    args = _inputs(model, n=4000, windows=2, seed=5)
    params = args[5].clone().requires_grad_(True)
    value = iwe_contrast(_run(warp_events, args[:5] + [params], model), sigma=2.0).sum()
    (grad,) = torch.autograd.grad(value, params)
    # along the gradient the directional derivative is largest, so float32 differences resolve it
    step = 1e-3
    direction = grad / grad.norm()
    with torch.no_grad():
        up = iwe_contrast(_run(warp_events, args[:5] + [params + step * direction], model), sigma=2.0).sum()
        down = iwe_contrast(_run(warp_events, args[:5] + [params - step * direction], model), sigma=2.0).sum()
    numeric = (up - down) / (2 * step)
    analytic = (grad * direction).sum()
    assert float(analytic) > 0
    assert abs(float(numeric - analytic)) <= 0.1 * float(analytic)


def test_the_warp_kernel_ran_and_reference_switch(monkeypatch):
    args = _inputs("translation")
    p = args[5].clone().requires_grad_(True)
    with testing.count_launches() as launches:
        iwe = _run(warp_events, args[:5] + [p], "translation")
        iwe.sum().backward()
    assert launches == {"warp_events.forward": 1, "warp_events.backward": 1}
    monkeypatch.setenv("FASTEV_KERNELS_REFERENCE", "1")
    with testing.count_launches() as launches:
        ref = _run(warp_events, args, "translation")
    assert launches == {}
    torch.testing.assert_close(ref, iwe.detach(), atol=1e-4, rtol=1e-4)


def test_translation_moves_events_back_and_votes_bilinearly():
    # event at x = 5.25, y = 2.0, dt = 0.5 with vx = 2 -> x' = 4.25: votes 0.75 to x=4, 0.25 to x=5
    xs, ys, dts = _tensor([5.25]), _tensor([2.0]), _tensor([0.5])
    iwe = warp_events(
        xs,
        ys,
        dts,
        _tensor([2.0]),
        _zeros(1, dtype=torch.int32),
        _tensor([[2.0, 0.0]]),
        model="translation",
        height=4,
        width=8,
    )
    expected = _zeros(1, 4, 8)
    expected[0, 2, 4] = 1.5
    expected[0, 2, 5] = 0.5
    torch.testing.assert_close(iwe, expected)


def test_homography_velocity_of_a_translation_equals_translation():
    args = _inputs("translation", n=500, windows=2, seed=7)
    f = float(max(H, WD))
    h = _zeros(2, 8)
    h[:, 2] = args[5][:, 0] / f
    h[:, 5] = args[5][:, 1] / f
    a = _run(warp_events, args, "translation")
    b = _run(warp_events, args[:5] + [h], "homography")
    torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)


def test_homography_scaling_contracts_about_the_image_centre():
    # A = s I (h0 = h4 = s): u' = u (1 - dt s); an event at the centre stays, others move towards it
    xs, ys = _tensor([15.0, 25.0]), _tensor([10.0, 10.0])
    h = _zeros(1, 8)
    h[0, 0] = h[0, 4] = 0.5
    iwe = warp_events(
        xs, ys, _ones(2), _ones(2), _zeros(2, dtype=torch.int32), h, model="homography", height=H, width=WD
    )
    assert float(iwe[0, 10, 15]) == pytest.approx(1.0)  # centre (cx, cy) = (15, 10)
    assert float(iwe[0, 10, 20]) == pytest.approx(1.0)  # 25 -> 15 + 10 * 0.5


def test_patch_flow_uses_the_patch_of_the_original_position():
    # grid (1, 2): left half moves by +4 px, right half by -4 px (warp subtracts dt * v)
    xs, ys = _tensor([3.0, 20.0]), _tensor([5.0, 5.0])
    params = _tensor([[-4.0, 0.0, 4.0, 0.0]])
    iwe = warp_events(
        xs,
        ys,
        _ones(2),
        _ones(2),
        _zeros(2, dtype=torch.int32),
        params,
        model="patch_flow",
        height=H,
        width=WD,
        patch_grid=(1, 2),
    )
    assert float(iwe[0, 5, 7]) == pytest.approx(1.0)
    assert float(iwe[0, 5, 16]) == pytest.approx(1.0)
    assert float(iwe.sum()) == pytest.approx(2.0)


def test_grid_flow_interpolates_between_nodes_from_border_to_border():
    # nodes (1, 2): vx = -8 at the left border (x = -0.5), 0 at the right border (x = WD - 0.5);
    # the middle column x = 14.5 moves by +4 px, an event left of the first node keeps its velocity
    xs, ys = _tensor([14.5, -2.0, 29.4]), _tensor([5.0, 5.0, 5.0])
    params = _tensor([[-8.0, 0.0, 0.0, 0.0]])
    iwe = warp_events(
        xs,
        ys,
        _ones(3),
        _ones(3),
        _zeros(3, dtype=torch.int32),
        params,
        model="grid_flow",
        height=H,
        width=WD,
        patch_grid=(1, 2),
    )
    assert float(iwe[0, 5, 18:20].sum()) == pytest.approx(1.0)  # 14.5 + 4 = 18.5
    assert float(iwe[0, 5, 18]) == pytest.approx(0.5)
    assert float(iwe[0, 5, 6]) == pytest.approx(1.0)  # -2 + 8 = 6
    assert float(iwe[0, 5, 29]) == pytest.approx(
        1.0 - (29.4 + 8.0 * 0.1 / 30.0 - 29.0), abs=1e-4
    )  # vx = -8 * 0.5 / 150
    # all nodes equal: a translation
    t = _tensor([[2.5, -1.0]])
    args = (
        torch.rand(200, device=DEVICE) * WD,
        torch.rand(200, device=DEVICE) * H,
        torch.rand(200, device=DEVICE) - 0.5,
        _ones(200),
        _zeros(200, dtype=torch.int32),
    )
    torch.testing.assert_close(
        warp_events(*args, t.repeat(1, 6), model="grid_flow", height=H, width=WD, patch_grid=(2, 3)),
        warp_events(*args, t, model="translation", height=H, width=WD),
    )


def test_grid_node_weights_are_the_kernels_stencil():
    g = torch.Generator().manual_seed(4)
    xs, ys = (torch.rand(500, generator=g) * WD).to(DEVICE), (torch.rand(500, generator=g) * H).to(DEVICE)
    idx, w = ew.grid_node_weights(xs, ys, H, WD, (4, 5))
    torch.testing.assert_close(w.sum(dim=1), _ones(500))
    assert int(idx.min()) >= 0 and int(idx.max()) < 20 and bool((w >= 0).all())
    # the field they interpolate is the one the kernel warps with: one event per point, dt = 1
    nodes = (torch.randn(1, 40, generator=g) * 3.0).to(DEVICE)
    vx = (w * nodes[0, 2 * idx]).sum(dim=1)
    vy = (w * nodes[0, 2 * idx + 1]).sum(dim=1)
    for i in range(0, 500, 97):
        iwe = warp_events(
            xs[i : i + 1],
            ys[i : i + 1],
            _ones(1),
            _ones(1),
            _zeros(1, dtype=torch.int32),
            nodes,
            model="grid_flow",
            height=H,
            width=WD,
            patch_grid=(4, 5),
        )
        ref = _warp_events_reference(
            xs[i : i + 1] - vx[i],
            ys[i : i + 1] - vy[i],
            _zeros(1),
            _ones(1),
            _zeros(1, dtype=torch.int32),
            _zeros(1, 2),
            model="translation",
            height=H,
            width=WD,
        )
        torch.testing.assert_close(iwe, ref, atol=1e-4, rtol=1e-4)


def test_zero_events_give_zero_image_and_zero_gradient():
    empty = _zeros(0)
    params = torch.randn(4, 8, device=DEVICE, requires_grad=True)
    iwe = warp_events(
        empty, empty, empty, empty, _zeros(0, dtype=torch.int32), params, model="homography", height=5, width=6
    )
    assert iwe.shape == (4, 5, 6) and float(iwe.detach().abs().sum()) == 0.0
    (g,) = torch.autograd.grad(iwe.sum(), params)
    assert float(g.abs().sum()) == 0.0


def test_events_outside_are_dropped_and_border_votes_are_partial():
    # x' = -0.25 keeps 0.75 of its vote in column 0; x' = -1.5 and x' = 8.2 (width 8) vanish
    xs = _tensor([0.75, 0.0, 7.0])
    ys = _tensor([1.0, 1.0, 1.0])
    dts = _tensor([1.0, 1.0, -1.0])
    params = _tensor([[1.0, 0.0], [1.5, 0.0], [1.2, 0.0]])
    wid = torch.arange(3, dtype=torch.int32, device=DEVICE)
    p = params.clone().requires_grad_(True)
    iwe = warp_events(xs, ys, dts, _ones(3), wid, p, model="translation", height=3, width=8)
    out = iwe.detach()
    assert float(out[0, 1, 0]) == pytest.approx(0.75) and float(out[0].sum()) == pytest.approx(0.75)
    assert float(out[1].sum()) == 0.0 and float(out[2].sum()) == 0.0
    ref = _warp_events_reference(xs, ys, dts, _ones(3), wid, params, model="translation", height=3, width=8)
    torch.testing.assert_close(out, ref)
    (g,) = torch.autograd.grad(iwe[0, 1, 0], p)
    assert float(g[0, 0]) == pytest.approx(-1.0)  # vote = frac(x'), dx'/dvx = -dt = -1
    # a homography with non-positive depth drops the event
    h = _zeros(1, 8)
    h[0, 6] = 100.0
    deep = warp_events(
        _tensor([29.0]),
        _tensor([5.0]),
        _ones(1),
        _ones(1),
        _zeros(1, dtype=torch.int32),
        h,
        model="homography",
        height=H,
        width=WD,
    )
    assert float(deep.sum()) == 0.0


def test_many_windows_in_one_launch_equal_one_window_at_a_time():
    xs, ys, dts, weights, wid, params = _inputs("patch_flow", n=4000, windows=40, seed=11)
    together = _run(warp_events, [xs, ys, dts, weights, wid, params], "patch_flow")
    for w in (0, 17, 39):
        m = wid == w
        alone = _run(
            warp_events,
            [
                xs[m].contiguous(),
                ys[m].contiguous(),
                dts[m].contiguous(),
                weights[m].contiguous(),
                _zeros(int(m.sum()), dtype=torch.int32),
                params[w : w + 1].contiguous(),
            ],
            "patch_flow",
        )
        torch.testing.assert_close(together[w], alone[0], atol=1e-5, rtol=1e-5)


@pytest.mark.cpu_only("the CPU's launch split over threads")
def test_cpu_launch_split_at_window_boundaries_gives_the_same_images_and_gradients(monkeypatch):
    # a batch sorted by window is split into one launch per CPU thread; lower the size threshold so a
    # small batch splits, and compare with the single launch
    xs, ys, dts, weights, wid, params = _inputs("grid_flow", n=6000, windows=7, seed=5)
    order = torch.argsort(wid, stable=True)
    args = [t[order].contiguous() for t in (xs, ys, dts, weights, wid)] + [params]
    monkeypatch.setattr(ew, "_MIN_CHUNK", 1000)
    monkeypatch.setattr(torch, "get_num_threads", lambda: 3)
    chunks = ew._window_chunks(args[4])
    assert chunks is not None and len(chunks) == 3
    assert chunks[0][0] == 0 and chunks[-1][1] == 6000
    for (_, b), (c, _) in zip(chunks[:-1], chunks[1:]):
        assert b == c and args[4][b - 1] != args[4][b]  # a cut never falls inside a window
    p = params.clone().requires_grad_(True)
    split = _run(warp_events, args[:5] + [p], "grid_flow")
    (split * _linspace(-1, 1, split.numel()).view_as(split)).sum().backward()
    monkeypatch.setattr(ew, "_window_chunks", lambda window_ids: None)
    q = params.clone().requires_grad_(True)
    whole = _run(warp_events, args[:5] + [q], "grid_flow")
    (whole * _linspace(-1, 1, whole.numel()).view_as(whole)).sum().backward()
    torch.testing.assert_close(split, whole, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(p.grad, q.grad, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("model", ew.MODELS)
@pytest.mark.parametrize("sort", [True, False])
@pytest.mark.parametrize("run", [1, 7, 4096])
def test_backward_sums_runs_of_events_to_the_same_gradient(model, sort, run, monkeypatch):
    # the backward sums consecutive events of one window in registers (one atomic add per run): any
    # run length, sorted or interleaved windows, events outside the image, gives the reference's gradient
    xs, ys, dts, weights, wid, params = _inputs(model, n=2000, windows=4, seed=8)
    xs = xs * 1.2 - 0.1 * WD  # some events warp outside
    if sort:
        order = torch.argsort(wid, stable=True)
        xs, ys, dts, weights, wid = (t[order].contiguous() for t in (xs, ys, dts, weights, wid))
    monkeypatch.setitem(ew._RUN_LENGTH, DEVICE.type, run)
    monkeypatch.setattr(ew, "_window_chunks", lambda window_ids: None)
    p_k, p_r = params.clone().requires_grad_(True), params.clone().requires_grad_(True)
    out = torch.randn(4, H, WD, generator=torch.Generator().manual_seed(2)).to(DEVICE)
    (g_k,) = torch.autograd.grad((_run(warp_events, [xs, ys, dts, weights, wid, p_k], model) * out).sum(), p_k)
    (g_r,) = torch.autograd.grad(
        (_run(_warp_events_reference, [xs, ys, dts, weights, wid, p_r], model) * out).sum(), p_r
    )
    _grad_close(g_k, g_r)
    # one event a thread where they write scattered entries: grid_flow, and patch_flow on CUDA
    single = model == "grid_flow" or (model == "patch_flow" and ON_CUDA)
    assert ew._run_length(ew._MODEL_ID[model], DEVICE) == (1 if single else run)


@pytest.mark.cpu_only("the CPU's launch split over threads")
def test_window_chunks_refuse_unsorted_or_small_batches(monkeypatch):
    monkeypatch.setattr(ew, "_MIN_CHUNK", 10)
    monkeypatch.setattr(torch, "get_num_threads", lambda: 2)
    assert ew._window_chunks(_tensor([1, 0] * 50, dtype=torch.int32)) is None  # not sorted
    assert ew._window_chunks(_zeros(100, dtype=torch.int32)) is None  # one window
    assert ew._window_chunks(_zeros(15, dtype=torch.int32)) is None  # too few events
    assert ew._window_chunks(_tensor([0] * 90 + [1] * 10, dtype=torch.int32)) == [(0, 90), (90, 100)]


@pytest.mark.parametrize("sigma", [0.0, 1.3])
@pytest.mark.parametrize("mask_kind", [None, "shared", "per_window"])
@pytest.mark.parametrize("chunk_pixels", [None, 99, 250])  # one chunk; one window a chunk; two, then one
def test_iwe_contrast_matches_its_autograd_reference(sigma, mask_kind, chunk_pixels, monkeypatch):
    if chunk_pixels is not None:
        monkeypatch.setattr(ew, "_CHUNK_PIXELS", chunk_pixels)
    g = torch.Generator().manual_seed(3)
    img = torch.rand(3, 9, 11, generator=g).to(DEVICE)
    assert len(ew._pixel_chunks(img)) == (1 if ON_CUDA else {None: 1, 99: 3, 250: 2}[chunk_pixels])  # CPU only
    mask = (
        None
        if mask_kind is None
        else (torch.rand(*((9, 11) if mask_kind == "shared" else (3, 9, 11)), generator=g) > 0.4).to(DEVICE)
    )
    a = img.clone().requires_grad_(True)
    b = img.clone().requires_grad_(True)
    out, ref = iwe_contrast(a, sigma, mask), ew._iwe_contrast_reference(b, sigma, mask)
    torch.testing.assert_close(out, ref)
    w = _tensor([0.5, -2.0, 1.0])
    (out * w).sum().backward()
    (ref * w).sum().backward()
    torch.testing.assert_close(a.grad, b.grad)


def test_contrast_gradient_points_to_the_true_velocity():
    # a dot moving at vx = 10 px per unit dt: the contrast gradient at vx = 8 must push vx up
    g = torch.Generator().manual_seed(0)
    dts = (torch.rand(400, generator=g) - 0.5).to(DEVICE)
    xs = 15.0 + 10.0 * dts
    ys = torch.full_like(xs, 10.0)
    params = _tensor([[8.0, 0.0]], requires_grad=True)
    c = iwe_contrast(
        warp_events(
            xs.contiguous(),
            ys,
            dts,
            torch.ones_like(xs),
            _zeros(400, dtype=torch.int32),
            params,
            model="translation",
            height=H,
            width=WD,
        )
    )
    (grad,) = torch.autograd.grad(c.sum(), params)
    assert grad[0, 0] > 0
    with torch.no_grad():
        at_truth = iwe_contrast(
            warp_events(
                xs.contiguous(),
                ys,
                dts,
                torch.ones_like(xs),
                _zeros(400, dtype=torch.int32),
                _tensor([[10.0, 0.0]]),
                model="translation",
                height=H,
                width=WD,
            )
        )
    assert at_truth > c


@pytest.mark.parametrize("dim", [1, 2])
@pytest.mark.parametrize("size", [9, 2])  # 2: narrower than the kernel's radius
def test_blur_axis_is_a_zero_padded_convolution(dim, size):
    # against conv1d (cross-correlation, zero padding) with taps that are not symmetric
    g = torch.Generator().manual_seed(5)
    img = torch.rand(2, size, size + 3, generator=g, dtype=torch.float64).to(DEVICE)
    k = torch.rand(7, generator=g, dtype=torch.float64).to(DEVICE)
    x = img.movedim(dim, -1)  # the blurred axis last
    ref = torch.nn.functional.conv1d(x.reshape(-1, 1, x.shape[-1]), k.view(1, 1, -1), padding=3)
    ref = ref.view(x.shape).movedim(-1, dim)
    torch.testing.assert_close(ew._blur_axis(img, k, dim), ref)


def test_iwe_contrast_mask_sigma_and_gradcheck():
    img = torch.rand(2, 9, 11, dtype=torch.float64, device=DEVICE)
    # sigma 0: plain population variance
    torch.testing.assert_close(iwe_contrast(img, sigma=0.0), img.var(dim=(1, 2), unbiased=False))
    mask = _zeros(9, 11, dtype=torch.bool)
    mask[2:5, 3:8] = True
    masked = iwe_contrast(img, sigma=0.0, mask=mask)
    torch.testing.assert_close(masked, img[:, 2:5, 3:8].reshape(2, -1).var(dim=1, unbiased=False))
    # smoothing with normalised taps keeps an interior mass
    dot = _zeros(1, 15, 15, dtype=torch.float64)
    dot[0, 7, 7] = 1.0
    k = ew._blur_axis(
        ew._blur_axis(dot, ew._gaussian_1d(1.5, dot.dtype, dot.device), 2),
        ew._gaussian_1d(1.5, dot.dtype, dot.device),
        1,
    )
    assert float(k.sum()) == pytest.approx(1.0)
    x = img.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t: iwe_contrast(t, sigma=1.3, mask=mask), (x,))


def test_bad_inputs_raise_kernel_input_error():
    xs, ys, dts, weights, wid, params = _inputs("translation", n=10)
    call = dict(model="translation", height=H, width=WD)
    with refused("xs"):
        warp_events(xs.double(), ys, dts, weights, wid, params, **call)
    with refused("window_ids"):
        warp_events(xs, ys, dts, weights, wid.long(), params, **call)
    with refused("params"):
        warp_events(xs, ys, dts, weights, wid, _zeros(3, 8), **call)
    with refused("ys"):
        warp_events(xs, ys[:5], dts, weights, wid, params, **call)
    with refused("ys"):  # the right size, strided: refused for its layout
        warp_events(xs, torch.rand(20, device=DEVICE)[::2], dts, weights, wid, params, **call)
    with refused("window_ids"):
        warp_events(xs, ys, dts, weights, wid + 3, params, **call)
    with refused("model"):
        warp_events(xs, ys, dts, weights, wid, params, model="affine", height=H, width=WD)
    with refused("patch_grid[0]"):
        warp_events(xs, ys, dts, weights, wid, params, model="patch_flow", height=H, width=WD, patch_grid=(0, 2))
    with refused("height"):
        warp_events(xs, ys, dts, weights, wid, params, model="translation", height=0, width=WD)
    with refused("xs"):  # float32 [10] on another device
        warp_events(xs.to("meta"), ys, dts, weights, wid, params, **call)
    with refused("iwe"):
        iwe_contrast(_zeros(4, 4))


def test_homography_with_events_behind_the_camera_matches_reference():
    """Large perspective parts put the projective depth c of many events at or below 0 (dropped) and others
    at small positive c (warped far, mostly outside): kernel and reference agree forward and backward."""
    xs, ys, dts, weights, wid, params = _inputs("homography", n=3000, windows=2, seed=21)
    params[:, 6:] = _tensor([[8.0, -6.0], [-5.0, 9.0]])
    f = float(max(WD, H))
    u, v = (xs - WD * 0.5) / f, (ys - H * 0.5) / f
    p = params[wid.long()]
    c = 1.0 - dts * (p[:, 6] * u + p[:, 7] * v)
    assert (c <= 0).sum() > 100 and ((c > 0) & (c < 0.5)).sum() > 100 and (c > 0.9).sum() > 100
    p_k = params.clone().requires_grad_(True)
    p_r = params.clone().requires_grad_(True)
    iwe_k = _run(warp_events, [xs, ys, dts, weights, wid, p_k], "homography")
    iwe_r = _run(_warp_events_reference, [xs, ys, dts, weights, wid, p_r], "homography")
    _iwe_close(iwe_k, iwe_r)
    kept = float(iwe_k.detach().abs().sum())
    assert 0 < kept < float(weights.abs().sum()) * 0.9  # some votes land, many are dropped
    grad_out = torch.randn_like(iwe_k)
    (g_k,) = torch.autograd.grad(iwe_k, p_k, grad_out)
    (g_r,) = torch.autograd.grad(iwe_r, p_r, grad_out)
    _grad_close(g_k, g_r)
    assert g_k[:, 6:].abs().sum() > 0
