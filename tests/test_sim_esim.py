"""The ESIM event generator on synthetic log-intensity signals (no rendering)."""

from __future__ import annotations

import numpy as np
import pytest

from fastev.sim.esim import (
    EsimSettings,
    EventBuffer,
    EventGenerator,
    bayer_channels,
    log_intensity,
    sensor_image,
    subdivisions,
)


def settings(**kw) -> EsimSettings:
    base = dict(
        threshold_pos=0.25,
        threshold_neg=0.25,
        threshold_sigma=0.0,
        threshold_min=0.01,
        log_eps=0.1,
        gamma=2.2,
        adaptive_fraction=0.5,
        max_subdivisions=8,
        refractory=0.0,
        shot_noise_rate=0.0,
        leak_rate=0.0,
    )
    base.update(kw)
    return EsimSettings(**base)


def run(
    L: np.ndarray,  # [F, H, W]
    times: np.ndarray,
    s: EsimSettings,
    seed: int = 0,
):
    gen = EventGenerator(L[0], times[0], s, np.random.default_rng(seed))
    buf = EventBuffer()
    for t, Lk in zip(times[1:], L[1:]):
        buf.add(gen.advance(t, Lk))
    return gen, buf.arrays()


def smooth_signals(frames: int, h: int, w: int, seed: int = 1) -> np.ndarray:
    """[frames, h, w] random smooth log-intensity curves with several thresholds of change."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0, 1, frames)[:, None, None]
    amp, freq, phase = rng.uniform(0.2, 1.5, (3, h, w)) * np.array([1.0, 6.0, 6.28])[:, None, None]
    return -1.0 + amp * np.sin(freq * t + phase) + 0.3 * np.sin(17 * t + 2 * phase)


def net_counts(x, y, t, p, times, h, w, sign):
    """[F, H, W] number of events of polarity ``sign`` with timestamp <= times[k]."""
    out = np.zeros((len(times), h, w), np.int64)
    sel = p == sign
    for k, tk in enumerate(times):
        m = sel & (t <= tk)
        np.add.at(out[k], (y[m], x[m]), 1)
    return out


def test_reference_tracks_log_intensity_with_per_pixel_thresholds():
    h, w, frames = 6, 7, 60
    L = smooth_signals(frames, h, w)
    times = np.linspace(0.0, 0.5, frames)
    gen, (x, y, t, p) = run(L, times, settings(threshold_sigma=0.03, threshold_neg=0.3))
    assert len(t) > 200 and np.all(np.diff(t) >= 0)
    c_pos, c_neg = gen.thresholds
    assert c_pos.std() > 0.01 and abs(c_neg.mean() - 0.3) < 0.03
    npos = net_counts(x, y, t, p, times, h, w, 1)
    nneg = net_counts(x, y, t, p, times, h, w, -1)
    ref = L[0] + c_pos * npos - c_neg * nneg
    resid = L - ref
    assert np.all(resid < c_pos + 1e-9) and np.all(resid > -c_neg - 1e-9)
    # the per-pixel thresholds matter: the nominal C does not satisfy the bound everywhere
    resid_nominal = L - (L[0] + 0.25 * npos - 0.3 * nneg)
    assert np.any(resid_nominal >= 0.25) or np.any(resid_nominal <= -0.3)


def test_timestamps_interpolate_a_linear_ramp_exactly():
    a = 3.3  # log units per second
    times = np.linspace(0.0, 1.0, 7)  # coarse frames: many crossings per interval
    L = (a * times)[:, None, None] * np.ones((1, 1, 2))
    L[:, 0, 1] *= -1  # second pixel ramps down
    _, (x, y, t, p) = run(L, times, settings())
    n = int(np.floor(a / 0.25))
    expect = np.arange(1, n + 1) * 0.25 / a
    np.testing.assert_allclose(t[x == 0], expect, atol=1e-12)
    np.testing.assert_allclose(t[x == 1], expect, atol=1e-12)
    assert np.all(p[x == 0] == 1) and np.all(p[x == 1] == -1)


def test_refractory_period_drops_close_events():
    a, r = 25.0, 0.05  # crossings every 0.01 s; refractory 0.05 s
    times = np.linspace(0.0, 1.0, 11)
    L = (a * times)[:, None, None] * np.ones((1, 1, 1))
    _, (_, _, t_all, _) = run(L, times, settings())
    gen, (_, _, t, _) = run(L, times, settings(refractory=r))
    assert len(t_all) == 100
    assert 15 <= len(t) <= 21
    assert np.all(np.diff(t) >= r - 1e-12)
    # the reference still moved by every crossing: no backlog of events after the ramp
    assert abs(gen.ref[0] - L[-1, 0, 0]) < 0.25


def test_leak_and_shot_noise_rates():
    times = np.linspace(0.0, 1.0, 21)
    L = np.full((21, 10, 10), -1.0)
    _, (_, _, t, p) = run(L, times, settings(leak_rate=8.0))
    per_pixel = len(t) / 100
    assert 7.0 <= per_pixel <= 9.0 and np.all(p == 1)
    _, (x, _, t, p) = run(L, times, settings(shot_noise_rate=5.0))
    assert 500 - 4 * 23 < len(t) < 500 + 4 * 23
    assert 0.4 < np.mean(p == 1) < 0.6
    assert np.all(np.diff(t) >= 0)


def test_same_seed_same_events_and_different_seed_differs():
    L = smooth_signals(30, 5, 5)
    times = np.linspace(0, 0.3, 30)
    s = settings(threshold_sigma=0.03, shot_noise_rate=20.0)
    a = run(L, times, s, seed=4)[1]
    b = run(L, times, s, seed=4)[1]
    c = run(L, times, s, seed=5)[1]
    for u, v in zip(a, b):
        np.testing.assert_array_equal(u, v)
    assert len(a[2]) != len(c[2]) or not np.array_equal(a[2], c[2])


def test_subdivisions_follow_the_largest_change():
    s = settings(max_subdivisions=8)
    La = np.zeros((2, 3))
    Lb = La.copy()
    Lb[0, 0] = 0.3  # 0.3 / (0.5 * 0.25) -> 3 parts
    Lb[1, 2] = 5.0  # a silhouette step, left out below
    valid = np.ones((2, 3), bool)
    valid[1, 2] = False
    assert subdivisions(La, Lb, valid, s) == 3
    assert subdivisions(La, Lb, np.ones((2, 3), bool), s) == 8
    assert subdivisions(La, La, valid, s) == 1
    assert subdivisions(La, Lb, valid, settings(max_subdivisions=1)) == 1


def test_log_intensity_and_sensor_images():
    v = np.array([0.0, 0.5, 1.0])
    np.testing.assert_allclose(log_intensity(v, 0.1, 2.2), np.log(0.1 + v**2.2))
    ch = bayer_channels(2, 2)
    assert ch.tolist() == [[0, 1], [1, 2]]
    rgb = np.zeros((4, 4, 3), np.float32)
    rgb[..., 0], rgb[..., 1], rgb[..., 2] = 0.9, 0.5, 0.1
    bayer = sensor_image(rgb, "bayer_rggb")
    assert bayer[0, 0] == np.float32(0.9) and bayer[0, 1] == np.float32(0.5) and bayer[1, 1] == np.float32(0.1)
    mono = sensor_image(rgb, "mono")
    np.testing.assert_allclose(mono, 0.299 * 0.9 + 0.587 * 0.5 + 0.114 * 0.1, rtol=1e-6)


def test_frames_must_advance_in_time():
    gen = EventGenerator(np.zeros((2, 2)), 0.0, settings(), np.random.default_rng(0))
    gen.advance(0.1, np.zeros((2, 2)))
    with pytest.raises(ValueError):
        gen.advance(0.1, np.zeros((2, 2)))
