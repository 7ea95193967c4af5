"""The contrast-maximisation motion prior: flow recovery on synthetic streams, invalid windows,
divergence, the cache, and the pictures. CPU, ~1e4 events per stream."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest
import torch

from error_support import input_error
from fastev.priors import cmax
from fastev.priors import prior as prior_mod
from fastev.priors.cmax import MAX_FLOW_FRACTION, CMaxSettings, ascend, flow_and_defined, flow_from_params, param_count
from fastev.priors.images import flow_to_color, write_prior_images
from fastev.priors.prior import (
    compute_motion_prior,
    contrast_gain,
    load_or_compute_prior,
    prior_cache_key,
    settings_from_config,
)
from fastev.priors.windows import make_windows
from fastev.scene.events import EventStream

W, H = 96, 72


@pytest.fixture(autouse=True)
def _one_torch_thread():
    # the tensors here are tiny: several OpenMP threads only spin against each other (measured:
    # up to 18x slower on a loaded 2-core machine)
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


# ------------------------------------------------------------------------------ synthetic streams
def translation(v):
    v = np.asarray(v, dtype=float)
    return lambda p, t: p + t[:, None] * v


def zoom_rotate(center, rate, omega):
    c = np.asarray(center, dtype=float)

    def motion(p, t):
        s, a = np.exp(rate * t), omega * t
        d = p - c
        rot = np.stack([np.cos(a) * d[:, 0] - np.sin(a) * d[:, 1], np.sin(a) * d[:, 0] + np.cos(a) * d[:, 1]], 1)
        return c + s[:, None] * rot

    return motion


def parallax(v_near, v_far, split_row):
    """Rows above ``split_row`` (at t = 0) are near and move at v_near, the others at v_far."""
    vn, vf = np.asarray(v_near, dtype=float), np.asarray(v_far, dtype=float)
    return lambda p, t: p + t[:, None] * np.where((p[:, 1] < split_row)[:, None], vn, vf)


def edge_stream(motion, *, n_events=10_000, n_edges=60, length=12.0, shift=(0.0, 0.0), margin=0.3, seed=0):
    """Events sampled on moving line segments (0.5 px spread), over 1 s; and edge sample points at t=0."""
    rng = np.random.default_rng(seed)
    centres = np.stack(
        [rng.uniform(-margin * W, (1 + margin) * W, n_edges), rng.uniform(-margin * H, (1 + margin) * H, n_edges)], 1
    ) + np.asarray(shift)
    ang = rng.uniform(0, np.pi, n_edges)
    direc = np.stack([np.cos(ang), np.sin(ang)], 1)
    k = rng.integers(0, n_edges, 3 * n_events)
    p = centres[k] + rng.uniform(-0.5, 0.5, 3 * n_events)[:, None] * length * direc[k]
    t = np.sort(rng.uniform(0.0, 1.0, 3 * n_events))
    xy = np.rint(motion(p, t) + rng.normal(0, 0.5, p.shape)).astype(np.int64)
    inside = np.flatnonzero((xy[:, 0] >= 0) & (xy[:, 0] < W) & (xy[:, 1] >= 0) & (xy[:, 1] < H))
    keep = np.sort(rng.choice(inside, min(n_events, len(inside)), replace=False))
    ev = EventStream.from_arrays(xy[keep, 0], xy[keep, 1], t[keep], rng.choice([-1, 1], len(keep)), width=W, height=H)
    samples = (centres[:, None] + np.linspace(-0.5, 0.5, 7)[None, :, None] * length * direc[:, None]).reshape(-1, 2)
    return ev, samples


def endpoint_errors(prior, motion, samples, windows):
    """Mean endpoint error (px) per valid window, at the edge points inside the image at t0."""
    out = []
    for w in np.flatnonzero(prior.valid):
        a = motion(samples, np.full(len(samples), windows.t0[w]))
        b = motion(samples, np.full(len(samples), windows.t1[w]))
        xy = np.rint(a).astype(int)
        ok = (xy[:, 0] >= 0) & (xy[:, 0] < W) & (xy[:, 1] >= 0) & (xy[:, 1] < H)
        est = prior.flow[w, xy[ok, 1], xy[ok, 0]].astype(np.float64)
        out.append(float(np.linalg.norm(est - (b - a)[ok], axis=1).mean()))
    return np.array(out)


WINDOWS = make_windows(np.linspace(0.0, 1.0, 6), max_frames=3, seed=0)


def fit_each_window(events, windows, progress=True, device="cpu", **settings):
    """The prior fitted window by window (``anchor_frames=0``): the tests of the motion models, whose
    windows of 1-3 frames of a 5-frame stream are shorter than the default anchor of 20 frames."""
    s = settings_from_config({"anchor_frames": 0, **settings})
    return compute_motion_prior(events, windows, s, device=device, progress=progress)


@pytest.fixture(scope="module")
def translating():
    v = (40.0, -15.0)  # px/s: 8 to 24 px over a window
    return v, *edge_stream(translation(v), shift=(-0.5 * 40, 0.5 * 15))


# ------------------------------------------------------------------------------ flow recovery
def depth_bump(v_far, v_near, center, radius):
    """A smooth parallax field: content near ``center`` (a bump towards the camera) moves at v_near,
    far from it at v_far, blended by a Gaussian of ``radius`` px of the position at t = 0."""
    vf, vn, c = (np.asarray(a, dtype=float) for a in (v_far, v_near, center))

    def motion(p, t):
        near = np.exp(-0.5 * ((p - c) ** 2).sum(axis=1) / radius**2)[:, None]
        return p + t[:, None] * (vf + near * (vn - vf))

    return motion


@pytest.mark.parametrize("model", ["translation", "patch_flow", "grid_flow"])
def test_recovers_a_translation_with_forward_flow_sign(translating, model):
    v, ev, samples = translating
    prior = fit_each_window(ev, WINDOWS, model=model, progress=False)
    assert prior.valid.all() and not prior.diverged.any()
    epe = endpoint_errors(prior, translation(v), samples, WINDOWS)
    assert epe.max() < 1.0, epe
    # sign convention: flow[w, y, x] = (dx, dy) moved from t0 to t1 (content moves right and up)
    dur = WINDOWS.t1 - WINDOWS.t0
    mean_flow = prior.flow.astype(np.float64).mean(axis=(1, 2))
    np.testing.assert_allclose(mean_flow, dur[:, None] * np.array(v)[None], atol=1.0)
    assert (prior.gain > 1.2).all()
    assert prior.flow.dtype == np.float16 and prior.flow.shape == (len(WINDOWS), H, W, 2)
    grid = dataclasses.replace(CMaxSettings.defaults(), model=model).grid
    assert prior.params.shape == (len(WINDOWS), param_count(model, grid))
    np.testing.assert_array_equal(
        prior.density.sum(axis=(1, 2)), [len(ev.slice_time(a, b).t) for a, b in zip(WINDOWS.t0, WINDOWS.t1)]
    )


def test_homography_recovers_zoom_and_rotation():
    motion = zoom_rotate((W / 2, H / 2), rate=0.3, omega=0.3)
    ev, samples = edge_stream(motion, margin=0.3, seed=2)
    prior = fit_each_window(ev, WINDOWS, model="homography", progress=False)
    epe = endpoint_errors(prior, motion, samples, WINDOWS)
    assert epe.max() < 1.0, epe
    flat = fit_each_window(ev, WINDOWS, model="translation", progress=False)
    assert endpoint_errors(flat, motion, samples, WINDOWS).mean() > 2 * epe.mean()


def test_patch_flow_beats_homography_with_parallax():
    # two depth layers, flow 4x apart: where per-patch flow pays (the default is grid_flow, chosen on
    # the benchmark scenes' ground-truth flow, docs/BENCHMARKS.md)
    motion = parallax((60.0, 0.0), (15.0, 0.0), H / 2)
    ev, samples = edge_stream(motion, n_events=20_000, shift=(-30.0, 0.0), seed=3)
    errors = {
        m: endpoint_errors(fit_each_window(ev, WINDOWS, model=m, progress=False), motion, samples, WINDOWS).mean()
        for m in ("homography", "patch_flow")
    }
    assert errors["patch_flow"] < 0.75 * errors["homography"], errors
    assert CMaxSettings.defaults().model == "grid_flow"


def test_grid_flow_follows_a_smooth_parallax_field_that_a_homography_cannot():
    # the flow of an object seen from an orbit changes with depth across it: a bump moving 3x faster
    motion = depth_bump((15.0, 0.0), (45.0, 10.0), (W / 2, H / 2), radius=14.0)
    ev, samples = edge_stream(motion, n_events=20_000, shift=(-15.0, 0.0), seed=5)
    errors = {
        m: endpoint_errors(fit_each_window(ev, WINDOWS, model=m, progress=False), motion, samples, WINDOWS).mean()
        for m in ("homography", "grid_flow")
    }
    assert errors["grid_flow"] < 0.75 * errors["homography"], errors
    assert errors["grid_flow"] < 1.5, errors


def test_node_grids_refine_exactly():
    assert cmax._node_stages((17, 17)) == [(3, 3), (5, 5), (9, 9), (17, 17)]
    assert cmax._node_stages((2, 9)) == [(2, 3), (2, 5), (2, 9)]
    coarse = torch.randn(2, 2 * 3 * 5)
    fine = cmax._refine_nodes(coarse, (3, 5), (5, 9))
    # a bilinear field on 3 x 5 nodes is the same field on 5 x 9 nodes: compare the flow maps
    params = lambda nodes: np.concatenate([np.zeros((2, 2)), nodes.numpy()], axis=1)
    a = flow_from_params("grid_flow", params(coarse), (3, 5), H, W)
    b = flow_from_params("grid_flow", params(fine), (5, 9), H, W)
    np.testing.assert_allclose(a, b, atol=1e-5)
    assert np.abs(a).max() > 0.1


def test_batching_does_not_change_the_result(translating):
    _, ev, _ = translating
    one = fit_each_window(ev, WINDOWS, model="patch_flow", iterations=10, batch_windows=1, progress=False)
    all_ = fit_each_window(ev, WINDOWS, model="patch_flow", iterations=10, batch_windows=64, progress=False)
    np.testing.assert_allclose(one.params, all_.params, atol=1e-3)


def test_multi_start_search_scores_every_candidate_of_every_window_alone(translating):
    from fastev.priors.prior import _event_ranges, _gather

    _, ev, _ = translating
    batch, _ = _gather(ev, WINDOWS, _event_ranges(ev, WINDOWS), np.arange(len(WINDOWS)), torch.device("cpu"))
    s = dataclasses.replace(CMaxSettings.defaults(), multi_start=5)
    found = cmax._search_translation(batch, s)  # [B, 2]
    # the same search, one window and one candidate per launch
    sub = batch.subsample(cmax._CANDIDATE_EVENTS)
    scale = cmax._levels(s.levels, H, W)[0]
    radius = s.search_radius * max(H, W)
    axis = torch.linspace(-radius, radius, s.multi_start)
    cand = torch.stack(torch.meshgrid(axis, axis, indexing="xy"), dim=-1).reshape(-1, 2)
    for b in range(batch.n_windows):
        one = sub.windows(b, b + 1)
        xs, ys, h, w = one.at_scale(scale)
        scores = [
            float(
                cmax.iwe_contrast(
                    cmax.warp_events(
                        xs,
                        ys,
                        one.tau,
                        torch.ones_like(xs),
                        one.window_ids,
                        (c[None] * scale).contiguous(),
                        model="translation",
                        height=h,
                        width=w,
                    ),
                    s.sigma,
                )[0]
            )
            for c in cand
        ]
        assert torch.equal(found[b], cand[int(np.argmax(scores))]), b


def test_split_polarity_objective_is_the_sum_of_each_polaritys_contrast(translating):
    from fastev.priors.prior import _event_ranges, _gather

    _, ev, _ = translating
    batch, _ = _gather(
        ev, WINDOWS, _event_ranges(ev, WINDOWS), np.arange(len(WINDOWS)), torch.device("cpu"), by_polarity=True
    )
    plain, _ = _gather(ev, WINDOWS, _event_ranges(ev, WINDOWS), np.arange(len(WINDOWS)), torch.device("cpu"))
    # the same events per window, negatives first inside each window
    assert torch.equal(batch.offsets, plain.offsets) and plain.positive is None
    for b in range(batch.n_windows):
        a, z = int(batch.offsets[b]), int(batch.offsets[b + 1])
        pos = batch.positive[a:z].to(torch.int8)
        assert bool((pos[1:] >= pos[:-1]).all()) and 0 < int(pos.sum()) < z - a
    theta = torch.randn(batch.n_windows, 8, generator=torch.Generator().manual_seed(0)) * 0.05
    theta[:, 6:] = 0.0
    split = cmax._objective(batch, "homography", (1, 1), 0.5, 1.0, "split")(theta)  # [B]
    xs, ys, h, w = batch.at_scale(0.5)
    for b in range(batch.n_windows):
        want = 0.0
        for sign in (False, True):
            m = (batch.window_ids == b) & (batch.positive == sign)
            iwe = cmax.warp_events(
                xs[m],
                ys[m],
                batch.tau[m],
                torch.ones(int(m.sum())),
                torch.zeros(int(m.sum()), dtype=torch.int32),
                theta[b : b + 1].contiguous(),
                model="homography",
                height=h,
                width=w,
            )
            want += float(cmax.iwe_contrast(iwe, 1.0)[0])
        assert float(split[b]) == pytest.approx(want, rel=1e-5)
    together = cmax._objective(plain, "homography", (1, 1), 0.5, 1.0)(theta)
    assert not torch.allclose(split, together)
    with pytest.raises(ValueError, match="polarities"):
        cmax._objective(plain, "homography", (1, 1), 0.5, 1.0, "split")


@pytest.mark.parametrize("model", ["translation", "grid_flow"])
def test_split_polarity_recovers_a_translation(translating, model):
    v, ev, samples = translating
    prior = fit_each_window(ev, WINDOWS, model=model, polarity="split", progress=False)
    assert prior.valid.all() and not prior.diverged.any()
    epe = endpoint_errors(prior, translation(v), samples, WINDOWS)
    assert epe.max() < 1.0, epe
    assert prior.settings["polarity"] == "split"


def test_anchor_windows_give_short_windows_the_motion_of_longer_ones(translating, monkeypatch):
    v, ev, samples = translating
    short = make_windows(np.linspace(0.0, 1.0, 21), max_frames=2, seed=0)  # 1-2 frames: 2-8 px, ~500 events
    fitted = []
    real_fit = prior_mod.fit_windows

    def counting(batch, s, lines=None):
        fitted.append(batch.n_windows)
        return real_fit(batch, s, lines)

    monkeypatch.setattr(prior_mod, "fit_windows", counting)
    prior = compute_motion_prior(
        ev, short, settings_from_config({"model": "grid_flow", "anchor_frames": 6, "anchor_stride": 2}), progress=False
    )
    assert sum(fitted) == 8  # anchors of 0.3 s every 0.1 s, not the 20 windows
    assert prior.anchors[0] == 8 and prior.anchors[1] == pytest.approx(0.3)
    summary = prior.summary()
    assert summary["anchors"] == 8 and summary["anchor_s"] == pytest.approx(0.3) and "anchor_note" not in summary
    assert prior.valid.all() and not prior.diverged.any()
    epe = endpoint_errors(prior, translation(v), samples, short)
    assert epe.max() < 0.5, epe
    dur = short.t1 - short.t0
    np.testing.assert_allclose(prior.params[:, :2], dur[:, None] * np.array(v)[None], atol=0.5)
    # the final pass still scores every window on its own events
    np.testing.assert_array_equal(
        prior.density.sum(axis=(1, 2)), [len(ev.slice_time(a, b).t) for a, b in zip(short.t0, short.t1)]
    )
    assert np.isfinite(prior.gain).all()
    with input_error("priors.anchor_stride"):
        settings_from_config({"anchor_stride": 0})
    with input_error("priors.anchor_frames"):
        settings_from_config({"anchor_frames": -1})


def test_one_anchor_over_all_windows_is_named_in_the_summary(translating):
    """An anchor longer than the whole span (here 40 frames of a 20-frame stream) gives every window
    one constant velocity: the summary says so and names the settings that avoid it."""
    _, ev, _ = translating
    short = make_windows(np.linspace(0.0, 1.0, 21), max_frames=2, seed=0)
    prior = compute_motion_prior(
        ev, short, settings_from_config({"model": "translation", "anchor_frames": 40}), progress=False
    )
    summary = prior.summary()
    assert summary["anchors"] == 1 and summary["anchor_s"] == pytest.approx(float(short.t1.max() - short.t0.min()))
    assert "spans all 20 windows" in summary["anchor_note"] and "priors.anchor_frames=0" in summary["anchor_note"]
    own = compute_motion_prior(
        ev, short, settings_from_config({"model": "translation", "anchor_frames": 0}), progress=False
    )
    assert own.anchors == (0, 0.0) and "anchor_note" not in own.summary() and own.summary()["anchors"] == 0


def reversal_blip(p, t):
    """Positions [N, 2] px at times [N] s: 40 / -15 px/s, reversed for 0.45 s < t < 0.6 s."""
    return p + (t - 2.0 * np.clip(t - 0.45, 0.0, 0.15))[:, None] * np.array([40.0, -15.0])


def test_a_window_the_anchors_blur_is_fitted_on_its_own(monkeypatch, tmp_path):
    # the motion reverses for 0.15 s from t = 0.45 s; anchors of 0.6 s average over it, and the windows
    # across it get a motion that blurs their own events: they are fitted alone and keep the sharper fit
    ev, _ = edge_stream(reversal_blip, shift=(-10.0, 4.0))
    short = make_windows(np.linspace(0.0, 1.0, 21), max_frames=2, seed=0)
    kw = dict(model="translation", anchor_frames=12, anchor_stride=2)
    blurred = []
    real = prior_mod._refit_blurred

    anchor_gains = {}

    def spy(events, windows, ranges, ids, s, dev, p, iwe_fit, g, diverged, refitted, poses=None):
        blurred.extend(ids[g < s.refit_below].tolist())
        anchor_gains.update(zip(ids.tolist(), g.tolist()))
        return real(events, windows, ranges, ids, s, dev, p, iwe_fit, g, diverged, refitted, poses)

    monkeypatch.setattr(prior_mod, "_refit_blurred", spy)
    prior = compute_motion_prior(ev, short, settings_from_config({**kw}), progress=False)
    assert blurred and prior.refitted[blurred].all() and prior.refitted.sum() == len(blurred)
    assert min(anchor_gains[i] for i in blurred) < 0.95  # the reversal blurs them well beyond noise
    assert (prior.gain[prior.refitted] >= 1.0).all() and prior.summary()["refitted"] == len(blurred)
    alone = fit_each_window(ev, short.take(blurred), model="translation", progress=False)
    np.testing.assert_allclose(prior.params[blurred], alone.params, atol=1e-4)
    # the flag survives the cache
    cfg = {"model": "translation", "anchor_frames": 12, "anchor_stride": 2}
    first = load_or_compute_prior(tmp_path, ev, short, cfg, device="cpu", progress=False)
    again = load_or_compute_prior(tmp_path, ev, short, cfg, device="cpu", progress=False)
    np.testing.assert_array_equal(first.refitted, again.refitted)
    assert again.refitted.any()


def test_a_window_at_rest_level_gain_keeps_the_anchors_motion():
    # gains just under 1 are the noise of short windows, whose own fits overfit it (BENCHMARKS): only a
    # gain below refit_below triggers the refit; a window between the threshold and 1 keeps the anchors'
    ev, _ = edge_stream(reversal_blip, shift=(-10.0, 4.0))
    short = make_windows(np.linspace(0.0, 1.0, 21), max_frames=2, seed=0)
    kw = dict(model="translation", anchor_frames=12, anchor_stride=2)
    kept = compute_motion_prior(
        ev, short, settings_from_config({"refit_below": 0.01, **kw}), progress=False
    )  # no refit: the anchors' gains
    assert not kept.refitted.any()
    below = kept.valid & (kept.gain < 0.95)
    between = kept.valid & (kept.gain >= 0.95) & (kept.gain < 0.99)
    assert below.any() and between.any()
    mid = compute_motion_prior(ev, short, settings_from_config({"refit_below": 0.95, **kw}), progress=False)
    np.testing.assert_array_equal(mid.refitted, below)
    np.testing.assert_array_equal(mid.params[~below], kept.params[~below])
    default = compute_motion_prior(ev, short, settings_from_config({**kw}), progress=False)
    assert default.refitted[between].all() and default.refitted[below].all()
    same = ~default.refitted
    np.testing.assert_array_equal(kept.params[same], default.params[same])
    for bad in (0.0, 1.5, True, "often"):
        with input_error("priors.refit_below"):
            settings_from_config({"refit_below": bad})


def test_windows_take_keeps_the_chosen_windows_in_order():
    sub = WINDOWS.take([3, 0])
    assert sub.start_frames.tolist() == [WINDOWS.start_frames[3], WINDOWS.start_frames[0]]
    assert sub.t1.tolist() == [WINDOWS.t1[3], WINDOWS.t1[0]] and len(sub) == 2
    assert (sub.max_frames, sub.seed) == (WINDOWS.max_frames, WINDOWS.seed)


def test_contrast_gain_rescores_a_fit_as_the_prior_scored_it(translating):
    _, ev, _ = translating
    prior = fit_each_window(ev, WINDOWS, model="translation", iterations=20, progress=False)
    s = dataclasses.replace(CMaxSettings.defaults(), model="translation", iterations=20)
    np.testing.assert_allclose(contrast_gain(ev, WINDOWS, prior.params, s), prior.gain, rtol=1e-5)
    np.testing.assert_allclose(contrast_gain(ev, WINDOWS, np.zeros_like(prior.params), s), 1.0, rtol=1e-5)
    wrong = contrast_gain(ev, WINDOWS, -prior.params, s)  # the opposite motion smears the edges twice over
    assert (wrong < 1.0).all() and (prior.gain > 1.2).all()


# ------------------------------------------------------------------------------ invalid / diverged
def test_windows_with_too_few_events_are_invalid(translating):
    _, ev, _ = translating
    # a window in a gap of the stream: cut the events of (0.4, 0.6)
    keep = (ev.t < 0.4) | (ev.t >= 0.6)
    gappy = EventStream.from_arrays(ev.x[keep], ev.y[keep], ev.t[keep], ev.p[keep], width=W, height=H)
    windows = make_windows(np.array([0.0, 0.2, 0.4, 0.45, 0.6, 0.8, 1.0]), max_frames=1)
    prior = fit_each_window(gappy, windows, model="patch_flow", iterations=20, progress=False)
    assert prior.valid.tolist() == [True, True, False, False, True, True]
    assert float(np.abs(prior.flow[~prior.valid]).max()) == 0.0
    assert float(np.abs(prior.iwe[~prior.valid]).max()) == 0.0
    assert np.isnan(prior.gain[~prior.valid]).all() and np.isfinite(prior.gain[prior.valid]).all()
    summary = prior.summary()
    assert summary["invalid"] == 2 and summary["valid"] == 4 and "fewer than 100 events" in summary["invalid_reason"]


def test_ascend_freezes_a_row_at_its_best_when_it_turns_nan():
    calls = {"n": 0}

    def objective(theta):  # positive like a contrast; row 0 peaks at 3, row 1 at -2 but turns NaN
        calls["n"] += 1
        val = 20.0 - (theta[:, 0] - torch.tensor([3.0, -2.0])) ** 2
        if calls["n"] >= 5:
            val = torch.stack([val[0], val[1] * torch.tensor(float("nan"))])
        return val

    best, best_val, diverged = ascend(objective, torch.zeros(2, 1), steps=200, lr=torch.tensor([0.1]))
    assert diverged.tolist() == [False, True]
    assert abs(float(best[0, 0]) - 3.0) < 0.05
    assert torch.isfinite(best).all() and -2.0 < float(best[1, 0]) < 0.0 and torch.isfinite(best_val).all()


def test_ascend_stops_early_only_once_every_row_has_settled():
    calls = {"n": 0}
    peaks = torch.tensor([1.0, 6.0])  # row 1's peak is far: at lr 0.1 it takes ~60 steps to get there

    def objective(theta):
        calls["n"] += 1
        return 20.0 - (theta[:, 0] - peaks) ** 2

    best, _, diverged = ascend(objective, torch.zeros(2, 1), steps=300, lr=torch.tensor([0.1]))
    assert calls["n"] == 300 and not diverged.any()
    calls["n"] = 0
    early, _, diverged = ascend(objective, torch.zeros(2, 1), steps=300, lr=torch.tensor([0.1]), stop_tol=1e-4)
    assert 60 < calls["n"] < 300  # stopped early, and only after the far row had arrived
    assert not diverged.any() and torch.allclose(early[:, 0], peaks, atol=0.05)  # both rows at their peaks


def test_huge_steps_are_flagged_as_diverged_and_the_best_iterate_is_kept(translating):
    _, ev, _ = translating
    prior = fit_each_window(ev, WINDOWS, model="translation", lr=500.0, iterations=30, multi_start=1, progress=False)
    assert prior.diverged.any()
    assert np.isfinite(prior.params).all() and (prior.gain >= 0.999).all()
    assert prior.summary()["diverged"] == int(prior.diverged.sum())


def test_bad_settings_are_refused():
    with input_error("priors.model"):
        settings_from_config({"model": "affine"})
    with input_error("priors.patch_grid[0]"):
        settings_from_config({"patch_grid": (0, 4)})
    with input_error("priors.grid_nodes[0]"):
        settings_from_config({"grid_nodes": (1, 9)})
    with input_error("priors.grid_nodes[0]"):
        settings_from_config({"grid_nodes": (9.5, 9)})
    with input_error("priors.grid_smooth"):
        settings_from_config({"grid_smooth": -1.0})
    with input_error("priors.iterations"):
        settings_from_config({"iterations": 0})
    with input_error("priors.lr"):
        settings_from_config({"lr": float("nan")})
    with input_error("priors.stop_tol"):
        settings_from_config({"stop_tol": -0.1})
    with input_error("priors.polarity"):
        settings_from_config({"polarity": "both"})
    with input_error("priors.bogus"):
        prior_mod.settings_from_config({"bogus": 1})


# ------------------------------------------------------------------------------ flow from params
def test_flow_from_params_conventions():
    f = float(max(W, H))
    trans = flow_from_params("translation", np.array([[5.0, -2.0]]), (1, 1), H, W)
    assert np.allclose(trans[0], [5.0, -2.0])
    # a homography that is a translation gives the same flow; at rest, zero flow
    h = np.zeros((2, 8))
    h[0, 2], h[0, 5] = 5.0 / f, -2.0 / f
    homo = flow_from_params("homography", h, (1, 1), H, W)
    np.testing.assert_allclose(homo[0], trans[0], atol=1e-4)
    assert np.abs(homo[1]).max() == 0.0
    # patch_flow: global (0, 0); left patch moves +3 in x, right patch -3
    patches = flow_from_params("patch_flow", np.array([[0.0, 0.0, 3.0, 0.0, -3.0, 0.0]]), (1, 2), H, W)
    assert patches[0, 10, 5, 0] == 3.0 and patches[0, 10, W - 5, 0] == -3.0
    # with a global motion the patch is the one holding the content at the middle of the window
    shifted = flow_from_params("patch_flow", np.array([[20.0, 0.0, 3.0, 0.0, -3.0, 0.0]]), (1, 2), H, W)
    assert shifted[0, 10, W // 2 - 5, 0] == -3.0  # x + 0.5 * 20 lies in the right patch
    with input_error("params"):
        flow_from_params("patch_flow", np.zeros((1, 4)), (1, 2), H, W)
    # grid_flow on 2 x 2 nodes: vx = 8 on the left border nodes, 0 on the right ones; the field is
    # read at the content's position at the middle of the window (x + 0.5 * gx)
    grid = flow_from_params("grid_flow", np.array([[0.0, 0.0, 8.0, 0.0, 0.0, 0.0, 8.0, 0.0, 0.0, 0.0]]), (2, 2), H, W)
    np.testing.assert_allclose(grid[0, :, :, 0], 8.0 * (1 - (np.arange(W) + 0.5) / W)[None, :].repeat(H, 0), atol=1e-5)
    assert np.abs(grid[0, :, :, 1]).max() == 0.0


def test_flow_is_zero_and_undefined_where_a_homography_breaks_down():
    # strong perspective: the map's depth turns negative past a line, and blows up next to it
    h = np.zeros((2, 8))
    h[0, 6] = 3.0
    h[1, 2] = 3.0  # a translation of 3 x the longer side (normalised units): beyond the bound
    flow, defined = flow_and_defined("homography", h, (1, 1), H, W)
    assert np.isfinite(flow).all() and flow.dtype == np.float32
    assert defined[0].any() and not defined[0].all()
    assert np.abs(flow[0][~defined[0]]).max() == 0.0
    assert np.linalg.norm(flow[0][defined[0]], axis=-1).max() <= MAX_FLOW_FRACTION * max(H, W)
    assert not defined[1].any() and np.abs(flow[1]).max() == 0.0
    np.testing.assert_array_equal(flow_from_params("homography", h, (1, 1), H, W), flow)


def test_summary_counts_implausible_windows():
    n = 3
    density = np.zeros((n, H, W), dtype=np.uint16)
    density[:, 5, 5] = [500, 500, 3]  # the third window has too few events
    prior = prior_mod.MotionPrior(
        device_flow=torch.zeros((n, H, W, 2), dtype=torch.float16),
        density=density,
        iwe=np.zeros((n, H, W), np.float16),
        params=np.zeros((n, 2), np.float32),
        valid=np.array([True, False, False]),
        gain=np.array([1.5, np.nan, np.nan], np.float32),
        diverged=np.zeros(n, bool),
        model="translation",
        settings={"min_events": 100},
    )
    summary = prior.summary()
    assert summary["invalid"] == 2 and summary["implausible"] == 1


# ------------------------------------------------------------------------------ cache
CONFIG = {"iterations": 5, "multi_start": 3, "levels": 1}


def _count_computes(monkeypatch) -> list:
    """The keyword arguments of every compute_motion_prior call the cache makes from now on (a hit makes none)."""
    calls, real = [], prior_mod.compute_motion_prior

    def counting(*args, **kw):
        calls.append(kw)
        return real(*args, **kw)

    monkeypatch.setattr(prior_mod, "compute_motion_prior", counting)
    return calls


def test_cache_hit_stale_and_corrupt(tmp_path, translating, monkeypatch):
    _, ev, _ = translating
    calls = _count_computes(monkeypatch)
    first = load_or_compute_prior(tmp_path, ev, WINDOWS, CONFIG, device="cpu", progress=False)
    files = list((tmp_path / "priors").glob("motion_*.npz"))
    assert len(calls) == 1 and len(files) == 1
    assert files[0].name == f"motion_{prior_cache_key(ev, WINDOWS, settings_from_config(CONFIG))}.npz"

    again = load_or_compute_prior(tmp_path, ev, WINDOWS, CONFIG, device="cpu", progress=False)  # hit
    assert len(calls) == 1
    for name in ("flow", "density", "iwe", "params", "valid", "diverged"):
        np.testing.assert_array_equal(getattr(again, name), getattr(first, name))
    np.testing.assert_array_equal(np.isnan(again.gain), np.isnan(first.gain))
    assert again.summary() == first.summary()

    # batch_windows does not change the result: same cache
    load_or_compute_prior(tmp_path, ev, WINDOWS, {**CONFIG, "batch_windows": 2}, device="cpu", progress=False)
    assert len(calls) == 1
    # a changed setting, changed events, changed windows -> recompute under a new key
    load_or_compute_prior(tmp_path, ev, WINDOWS, {**CONFIG, "sigma": 2.0}, device="cpu", progress=False)
    assert len(calls) == 2
    shifted = EventStream.from_arrays(ev.x, ev.y, ev.t + 1e-4, ev.p, width=W, height=H)
    load_or_compute_prior(tmp_path, shifted, WINDOWS, CONFIG, device="cpu", progress=False)
    assert len(calls) == 3
    flipped = EventStream.from_arrays(ev.x, ev.y, ev.t, -ev.p, width=W, height=H)
    settings = settings_from_config(CONFIG)
    assert prior_cache_key(flipped, WINDOWS, settings) != prior_cache_key(ev, WINDOWS, settings)
    other = make_windows(np.linspace(0.0, 1.0, 6), max_frames=3, seed=1)
    assert prior_cache_key(ev, other, settings) != prior_cache_key(ev, WINDOWS, settings)

    # corrupt file -> recompute and rewrite a readable one
    files[0].write_bytes(b"not a zip file")
    fixed = load_or_compute_prior(tmp_path, ev, WINDOWS, CONFIG, device="cpu", progress=False)
    assert len(calls) == 4
    np.testing.assert_array_equal(fixed.params, first.params)
    with np.load(files[0]) as z:
        assert json.loads(str(z["meta"]))["settings"]["iterations"] == 5

    # a file under the right name whose content belongs to other settings is never loaded
    with np.load(files[0]) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    meta["settings"]["sigma"] = 3.0
    arrays["meta"] = np.array(json.dumps(meta, sort_keys=True))
    np.savez(files[0], **arrays)
    load_or_compute_prior(tmp_path, ev, WINDOWS, CONFIG, device="cpu", progress=False)
    assert len(calls) == 5
    # a truncated array is refused too
    with np.load(files[0]) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["params"] = arrays["params"][:2]
    np.savez(files[0], **arrays)
    load_or_compute_prior(tmp_path, ev, WINDOWS, CONFIG, device="cpu", progress=False)
    assert len(calls) == 6
    # values the prior never writes are refused as well: NaN parameters (crashed the flow's indexing),
    # parameters moving content beyond the sensor in a valid window, NaN gains or images, a gain <= 0
    valid_w = int(np.flatnonzero(first.valid)[0])
    damages = {
        "params": lambda a: a.__setitem__((valid_w, 0), np.nan),
        "params ": lambda a: a.__setitem__(valid_w, 1e30),
        "gain": lambda a: a.__setitem__(valid_w, np.nan),
        "gain ": lambda a: a.__setitem__(valid_w, -1.0),
        "iwe": lambda a: a.__setitem__((valid_w, 0, 0), np.nan),
        "anchors": lambda a: a.__setitem__(0, -1.0),
        "anchors ": lambda a: a.__setitem__(1, np.nan),
    }
    for n, (name, damage) in enumerate(damages.items()):
        with np.load(files[0]) as z:
            arrays = {k: z[k] for k in z.files}
        damage(arrays[name.strip()])
        np.savez(files[0], **arrays)
        again = load_or_compute_prior(tmp_path, ev, WINDOWS, CONFIG, device="cpu", progress=False)
        assert len(calls) == 7 + n, name
        np.testing.assert_array_equal(again.params, first.params)
    # a folder where the cache file goes: a clear error naming it, not IsADirectoryError
    files[0].unlink()
    files[0].mkdir()
    with input_error("path", where=str(files[0])) as e:
        load_or_compute_prior(tmp_path, ev, WINDOWS, CONFIG, device="cpu", progress=False)
    assert e.value.got == "a folder"


def test_cache_is_stored_and_old_or_damaged_files_are_recomputed(tmp_path, translating, monkeypatch, caplog):
    import zipfile

    _, ev, _ = translating
    calls = _count_computes(monkeypatch)
    first = load_or_compute_prior(tmp_path, ev, WINDOWS, CONFIG, device="cpu", progress=False)
    (path,) = (tmp_path / "priors").glob("motion_*.npz")
    assert first.device_flow.dtype == torch.float16 and first.device_flow.device.type == "cpu"
    assert np.shares_memory(first.flow, first.device_flow.numpy())  # a CPU prior's host flow is a view
    with zipfile.ZipFile(path) as z:  # stored uncompressed: read without decompressing
        assert {i.compress_type for i in z.infolist()} == {zipfile.ZIP_STORED}
    # the flow derived from the cache's parameters is the flow computed fresh, float16 for float16
    fresh = compute_motion_prior(ev, WINDOWS, settings_from_config(CONFIG), progress=False)  # not the counted one
    again = load_or_compute_prior(tmp_path, ev, WINDOWS, CONFIG, device="cpu", progress=False)
    assert len(calls) == 1 and first.valid.any() and np.abs(first.flow.astype(np.float32)).max() > 1.0
    torch.testing.assert_close(again.device_flow, fresh.device_flow, rtol=0, atol=0)
    np.testing.assert_array_equal(again.flow, first.flow)

    # a file of the previous format (compressed, format 6) under this format's name is recomputed,
    # and the previous format's own name is not this one's (its files are never opened)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays["meta"]))
    old = {**arrays, "meta": np.array(json.dumps({**meta, "format": 6}, sort_keys=True))}
    np.savez_compressed(path, **old)
    again = load_or_compute_prior(tmp_path, ev, WINDOWS, CONFIG, device="cpu", progress=False)
    assert len(calls) == 2 and "recomputing" in caplog.text
    np.testing.assert_array_equal(again.flow, first.flow)
    key = prior_cache_key(ev, WINDOWS, settings_from_config(CONFIG))
    monkeypatch.setattr(prior_mod, "_FORMAT", 6)
    assert prior_cache_key(ev, WINDOWS, settings_from_config(CONFIG)) != key
    monkeypatch.setattr(prior_mod, "_FORMAT", meta["format"])

    # a truncated file, and one with a byte changed inside an array's data (the zip's checksum), are recomputed
    whole = path.read_bytes()
    path.write_bytes(whole[: len(whole) // 2])
    load_or_compute_prior(tmp_path, ev, WINDOWS, CONFIG, device="cpu", progress=False)
    assert len(calls) == 3 and path.read_bytes() == whole
    with zipfile.ZipFile(path) as z:
        info = z.getinfo("density.npy")
    name_len, extra_len = np.frombuffer(whole[info.header_offset + 26 : info.header_offset + 30], "<u2")
    at = info.header_offset + 30 + int(name_len) + int(extra_len) + info.file_size // 2  # inside the counts
    path.write_bytes(whole[:at] + bytes([whole[at] ^ 1]) + whole[at + 1 :])
    caplog.clear()
    again = load_or_compute_prior(tmp_path, ev, WINDOWS, CONFIG, device="cpu", progress=False)
    assert len(calls) == 4 and "unreadable" in caplog.text and path.read_bytes() == whole
    np.testing.assert_array_equal(again.density, first.density)

    # a valid window whose cached motion is undefined on its event pixels is refused (derived on the device)
    w = int(np.flatnonzero(first.valid)[0])
    arrays["params"][w] = 1e30
    np.savez(path, **arrays)
    caplog.clear()
    load_or_compute_prior(tmp_path, ev, WINDOWS, CONFIG, device="cpu", progress=False)
    assert len(calls) == 5 and f"motion undefined on the event pixels of valid window {w}" in caplog.text


# ------------------------------------------------------------------------------ images and progress
def test_images_are_written(tmp_path, translating, capsys):
    _, ev, _ = translating
    prior = compute_motion_prior(ev, WINDOWS, settings_from_config({"iterations": 5}), progress=True)
    assert "motion prior: 5/5 window [" in capsys.readouterr().err  # the bar of the 5 windows, finished
    paths = write_prior_images(prior, ev, WINDOWS, tmp_path / "img", n=2)
    assert len(paths) == 2 * 3 + 1 and all(p.exists() for p in paths)
    for p in paths[:-1]:
        img = cv2.imread(str(p))
        assert img.shape == (H, W, 3)
    flow_path = paths[2]
    assert flow_path.name.endswith("_flow.png")
    w = int(flow_path.name.split("_")[1])
    flow_img = cv2.imread(str(flow_path))
    assert np.array_equal(flow_img, flow_to_color(prior.flow[w].astype(np.float32)))  # the window's own flow
    assert (flow_img != 255).any()  # the stream moves 8-24 px: not the white of rest
    # colours: rightwards red, no motion white
    wheel = flow_to_color(np.array([[[1.0, 0.0], [0.0, 0.0]]]))
    assert wheel[0, 0].tolist() == [0, 0, 255] and wheel[0, 1].tolist() == [255, 255, 255]


def test_progress_is_silent_when_off(translating, capsys):
    _, ev, _ = translating
    compute_motion_prior(ev, WINDOWS, settings_from_config({"iterations": 2, "multi_start": 1}), progress=False)
    assert capsys.readouterr().err == ""


def test_cmax_uses_the_warp_kernel(translating):
    from fastev_kernels import testing

    _, ev, _ = translating
    with testing.count_launches() as launches:
        compute_motion_prior(
            ev, WINDOWS, settings_from_config({"iterations": 3, "multi_start": 1, "levels": 1}), progress=False
        )
    assert launches["warp_events.backward"] > 0 and launches["warp_events.forward"] > 0
    assert cmax.T_REF == 0.5


@pytest.mark.parametrize("grid", [(17, 17), (3, 5), (1, 4)])
def test_grid_flow_map_equals_the_kernels_node_stencil(grid):
    # the per-pixel flow map is built separably (along x, then y); it must equal grid_node_weights'
    # four-node stencil read at (x, y) + T_REF * g, the form the Warp kernel warps events with
    from fastev_kernels.event_warp import grid_node_weights

    rng = np.random.default_rng(3)
    params = np.concatenate([rng.normal(0, 20, (5, 2)), rng.normal(0, 4, (5, 2 * grid[0] * grid[1]))], axis=1)
    params[0, :2] = [-1e3, 2e3]  # a shift far outside the image: both axes clamp
    got = cmax._raw_flow("grid_flow", params, grid, H, W)
    ys, xs = np.mgrid[0:H, 0:W].astype(np.float64)
    for i in range(len(params)):
        idx, wts = grid_node_weights(
            torch.from_numpy(xs + cmax.T_REF * params[i, 0]),
            torch.from_numpy(ys + cmax.T_REF * params[i, 1]),
            H,
            W,
            grid,
        )
        nodes = torch.from_numpy(params[i, 2:]).view(-1, 2)
        want = (wts[..., None] * nodes[idx]).sum(dim=-2).numpy()
        np.testing.assert_allclose(got[i], want, atol=1e-9)


def test_coarse_thinning_keeps_every_kth_event_and_the_floor():
    from fastev.priors.cmax import EventBatch

    counts = [10_000, 3_000, 40_000]
    n = sum(counts)
    wid = torch.repeat_interleave(torch.arange(3, dtype=torch.int32), torch.tensor(counts))
    offsets = torch.tensor([0, 10_000, 13_000, n])
    xs = torch.arange(n, dtype=torch.float32)
    batch = EventBatch(xs, xs.clone(), torch.zeros(n), wid, offsets, 8, 8)
    thin = batch.thinned(1 / 16, 2000)
    # strides min(16, count // 2000): 5, 1, 16 -> 2000, 3000, 2500 events, from each window's first
    assert (thin.offsets[1:] - thin.offsets[:-1]).tolist() == [2000, 3000, 2500]
    assert thin.xs[:3].tolist() == [0.0, 5.0, 10.0] and float(thin.xs[2000]) == 10_000.0
    assert batch.thinned(1.0, 2000) is batch


def test_windows_and_event_streams_built_by_hand_are_checked():
    from fastev.priors.windows import Windows

    with input_error("t0, t1") as e:
        Windows(np.array([0, 1]), np.array([1, 2]), np.array([0.0, 0.5]), np.array([0.5, 0.5]), 2, 0)
    assert e.value.got.startswith("window 1:")  # the window it names
    with input_error("t0, t1"):
        Windows(np.array([0]), np.array([1]), np.array([np.nan]), np.array([0.5]), 1, 0)
    with input_error("end_frames"):
        Windows(np.array([0, 1]), np.array([1]), np.array([0.0, 0.5]), np.array([0.5, 1.0]), 2, 0)
    ok = dict(x=[1], y=[1], t=[0.1], width=4, height=4)
    with input_error("p") as e:
        EventStream.from_arrays(p=[1.5], **ok)
    assert e.value.got.startswith("p[0]")  # the event it names
    for size in ("5", 4.7, True):
        with input_error("sensor size"):
            EventStream.from_arrays(p=[1], **{**ok, "width": size})
    with input_error("x"):
        EventStream(
            x=np.array([1.0]), y=np.array([1], np.int16), t=np.array([0.1]), p=np.array([1], np.int8), width=4, height=4
        )
