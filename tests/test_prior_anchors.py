"""Anchor windows of the motion prior (``fastev.priors.anchors``): placement and the velocity integral."""

from __future__ import annotations

import numpy as np
import pytest

from fastev.priors.anchors import _params_from_anchors_reference, anchor_windows, frame_period, params_from_anchors
from fastev.priors.windows import Windows, make_windows

FRAMES = np.linspace(0.0, 1.0, 101)  # 100 frames of 10 ms


def test_anchors_span_the_windows_and_are_evenly_spaced():
    w = make_windows(FRAMES, max_frames=50, seed=0)
    assert frame_period(w) == pytest.approx(0.01)
    a = anchor_windows(w, frames=20, stride=5)
    np.testing.assert_allclose(a.windows.t1 - a.windows.t0, 0.2)  # every anchor 20 frames long
    assert a.windows.t0[0] == pytest.approx(0.0) and a.windows.t1[-1] == pytest.approx(1.0)
    np.testing.assert_allclose(np.diff(a.centres), 0.05)  # 5 frames apart
    assert len(a) == 17  # centres 0.1, 0.15, ..., 0.9
    # the last anchor ends at the span's end even off the stride's grid
    b = anchor_windows(w, frames=20, stride=7)
    assert b.windows.t1[-1] == pytest.approx(1.0) and np.diff(b.centres)[-1] <= 0.07 + 1e-12
    # a span shorter than one anchor: one anchor over all of it
    short = make_windows(FRAMES[:6], max_frames=2, seed=0)
    c = anchor_windows(short, frames=20, stride=5)
    assert len(c) == 1 and c.windows.t0[0] == 0.0 and c.windows.t1[0] == pytest.approx(0.05)


def test_only_anchors_that_overlap_a_window_are_kept():
    w = make_windows(FRAMES, max_frames=4, seed=0)
    two = w.take([10, 80])  # windows near 0.1 s and near 0.8 s
    a = anchor_windows(two, frames=20, stride=5)
    for t0, t1 in zip(a.windows.t0, a.windows.t1):
        assert any(t0 < b and t1 > s for s, b in zip(two.t0, two.t1))
    assert len(a) < len(anchor_windows(w, frames=20, stride=5))
    with pytest.raises(ValueError, match="stride"):
        anchor_windows(w, frames=20, stride=0)


def _anchors_with_velocity(vel_fn, k: int = 3):
    w = make_windows(FRAMES, max_frames=50, seed=1)
    a = anchor_windows(w, frames=20, stride=5)
    dur = a.windows.t1 - a.windows.t0
    params = np.stack([vel_fn(c) * d for c, d in zip(a.centres, dur)]).astype(np.float32)  # [J, k]
    return w, a, params


def test_window_params_are_the_integral_of_a_linear_velocity():
    # v(t) = a + b t per parameter: piecewise linear interpolation is exact inside the anchors' centres
    a_, b_ = np.array([3.0, -2.0, 0.5]), np.array([10.0, 4.0, -1.0])
    w, anchors, params = _anchors_with_velocity(lambda t: a_ + b_ * t)
    out, has, div = params_from_anchors(w, anchors, params, np.ones(len(anchors), bool), np.zeros(len(anchors), bool))
    assert has.all() and not div.any() and out.dtype == np.float32
    inside = (w.t0 >= anchors.centres[0]) & (w.t1 <= anchors.centres[-1])
    t0, t1 = w.t0[inside, None], w.t1[inside, None]
    exact = a_ * (t1 - t0) + b_ * (t1**2 - t0**2) / 2
    np.testing.assert_allclose(out[inside], exact, rtol=1e-5, atol=1e-6)
    # before the first centre the velocity is held at the first anchor's
    early = w.t1 <= anchors.centres[0]
    np.testing.assert_allclose(out[early], (a_ + b_ * anchors.centres[0]) * (w.t1 - w.t0)[early, None], rtol=1e-5)


def test_invalid_anchors_are_skipped_and_divergence_is_passed_on():
    w, anchors, params = _anchors_with_velocity(lambda t: np.array([5.0, 1.0, 0.0]))
    ok = np.ones(len(anchors), bool)
    ok[4:7] = False  # a gap of three anchors: their neighbours bridge it
    diverged = np.zeros(len(anchors), bool)
    diverged[10] = True
    params[4:7] = 1e6  # garbage that must not be used
    out, has, div = params_from_anchors(w, anchors, params, ok, diverged)
    assert has.all()
    np.testing.assert_allclose(out[:, 0], 5.0 * (w.t1 - w.t0), rtol=1e-5)
    over10 = (w.t0 < anchors.windows.t1[10]) & (w.t1 > anchors.windows.t0[10])
    np.testing.assert_array_equal(div, over10)
    # no valid anchor overlapping a window: no prior for it
    lone = Windows(np.array([0]), np.array([1]), np.array([0.0]), np.array([0.01]), 1, 0)
    a1 = anchor_windows(lone, frames=1, stride=1)
    out1, has1, _ = params_from_anchors(lone, a1, np.ones((1, 2), np.float32), np.zeros(1, bool), np.zeros(1, bool))
    assert not has1.any() and (out1 == 0).all()


def test_a_curved_velocity_is_integrated_along_its_interpolant():
    # v(t) = (t^2, cos 6t): the window's parameters integrate the piecewise linear interpolant through
    # the anchors' velocities knot by knot (not just the trapezoid of its two ends)
    w, anchors, params = _anchors_with_velocity(lambda t: np.array([t * t, np.cos(6 * t)]))
    out, has, _ = params_from_anchors(w, anchors, params, np.ones(len(anchors), bool), np.zeros(len(anchors), bool))
    vel = params / (anchors.windows.t1 - anchors.windows.t0)[:, None]
    for i in np.flatnonzero(w.t1 - w.t0 > 0.2):
        t = np.linspace(w.t0[i], w.t1[i], 20001)
        for j in range(2):
            v = np.interp(t, anchors.centres, vel[:, j])
            ref = float(np.sum(0.5 * (v[1:] + v[:-1]) * np.diff(t)))
            assert out[i, j] == pytest.approx(ref, rel=1e-4, abs=1e-6)


@pytest.mark.parametrize("stride", [5, 7, 200])
def test_the_integral_of_all_windows_at_once_equals_the_loop_over_windows(stride):
    # random velocities, gaps of invalid anchors, windows starting before the first centre and ending after
    # the last, an off-grid last anchor (stride 7) and a single anchor (stride 200)
    rng = np.random.default_rng(stride)
    w = make_windows(FRAMES, max_frames=50, seed=2)
    a = anchor_windows(w, frames=20, stride=stride)
    params = rng.normal(0.0, 10.0, (len(a), 4)).astype(np.float32)
    ok = rng.random(len(a)) > 0.3
    ok[0] = True
    diverged = rng.random(len(a)) > 0.7
    got = params_from_anchors(w, a, params, ok, diverged)
    want = _params_from_anchors_reference(w, a, params, ok, diverged)
    np.testing.assert_allclose(got[0], want[0], rtol=1e-5, atol=1e-4)
    assert np.abs(got[0]).max() > 1.0
    np.testing.assert_array_equal(got[1], want[1])
    np.testing.assert_array_equal(got[2], want[2])
