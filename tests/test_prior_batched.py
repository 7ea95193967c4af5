"""The motion prior's batched paths: every window's events gathered at once, and the flow on tensors,
held against the per-window numpy construction they replace. CPU, tiny streams."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from test_priors import _one_torch_thread
from torch.overrides import TorchFunctionMode

from fastev.priors import prior as prior_mod
from fastev.priors.cmax import T_REF, CMaxSettings, FitResult, ascend, fit_windows, flow_and_defined, param_count
from fastev.priors.prior import compute_motion_prior, settings_from_config
from fastev.priors.window_events import WindowEvents, event_ranges, subpixel_jitter
from fastev.priors.windows import make_windows
from fastev.scene.events import EventStream

W, H = 12, 9


pytestmark = pytest.mark.usefixtures(_one_torch_thread.__name__)  # tiny tensors: one torch thread


def _stream(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0.0, 1.0, n))
    return EventStream.from_arrays(
        rng.integers(0, W, n), rng.integers(0, H, n), t, rng.choice([-1, 1], n), width=W, height=H
    )


@pytest.mark.parametrize("by_polarity", [False, True])
def test_gather_equals_the_per_window_construction(by_polarity):
    ev = _stream()
    t0 = np.array([0.0, 0.1, 0.35, 0.9, 0.5])  # overlapping, out of order, one empty at the end
    t1 = np.array([0.2, 0.4, 0.6, 0.9, 0.75])
    ranges = event_ranges(ev, t0, t1)
    assert ranges.tolist() == [list(ev.index_range(a, b)) for a, b in zip(t0, t1)]
    batch, counts, offsets = WindowEvents(ev, torch.device("cpu")).gather(t0, t1, ranges, by_polarity)
    for w in range(len(t0)):
        idx = np.arange(*ranges[w])
        if by_polarity:
            idx = idx[np.argsort(ev.p[idx] > 0, kind="stable")]
        a, b = offsets[w], offsets[w + 1]
        jx, jy = subpixel_jitter(idx)
        np.testing.assert_array_equal(batch.xs[a:b].numpy(), ev.x[idx] + jx)
        np.testing.assert_array_equal(batch.ys[a:b].numpy(), ev.y[idx] + jy)
        tau = ((ev.t[idx] - t0[w]) / (t1[w] - t0[w]) - T_REF).astype(np.float32)
        np.testing.assert_array_equal(batch.tau[a:b].numpy(), tau)
        assert (batch.window_ids[a:b].numpy() == w).all()
        want = np.zeros((H, W), dtype=np.int64)
        np.add.at(want, (ev.y[idx], ev.x[idx]), 1)
        np.testing.assert_array_equal(counts[w].numpy(), want)
        if by_polarity:
            np.testing.assert_array_equal(batch.positive[a:b].numpy(), ev.p[idx] > 0)
    assert batch.offsets.tolist() == offsets.tolist() and offsets[-1] > 0


def _homography_flow_loop(h, height, width):
    """The content's displacement at each pixel under one homography velocity h [8], by the formula of the
    module docstring, pixel by pixel (NaN where undefined)."""
    f, cx, cy = max(width, height), width / 2, height / 2
    a = np.array([[h[0], h[1], h[2]], [h[3], h[4], h[5]], [h[6], h[7], 0.0]])
    from_ref = np.eye(3) - (1 - T_REF) * a
    m = np.linalg.inv(from_ref) @ (np.eye(3) + T_REF * a)
    out = np.full((height, width, 2), np.nan)
    for y in range(height):
        for x in range(width):
            p = m @ [(x - cx) / f, (y - cy) / f, 1.0]
            if p[2] > 1e-8:
                out[y, x] = (cx + f * p[0] / p[2] - x, cy + f * p[1] / p[2] - y)
    return out


def test_homography_flow_of_every_window_at_once_equals_each_windows_map():
    rng = np.random.default_rng(1)
    params = rng.normal(0, 0.3, (4, 8))
    params[3] = 0.0
    params[3, [0, 4]] = 2.0  # from_ref singular: undefined everywhere
    flow, defined = flow_and_defined("homography", params, (1, 1), H, W)
    assert not defined[3].any() and defined[:3].any()
    for w in range(3):
        want = _homography_flow_loop(params[w], H, W)
        ok = np.isfinite(want).all(axis=-1) & ((want**2).sum(axis=-1) <= max(H, W) ** 2)
        np.testing.assert_array_equal(defined[w], ok)
        np.testing.assert_allclose(flow[w][ok], want[ok], atol=1e-4)


def test_patch_flow_reads_the_patch_of_the_content_at_the_reference_time():
    rows, cols = 3, 4
    rng = np.random.default_rng(2)
    params = rng.normal(0, 3, (2, param_count("patch_flow", (rows, cols))))
    flow, _ = flow_and_defined("patch_flow", params, (rows, cols), H, W)
    for w in range(2):
        for y, x in ((0, 0), (4, 7), (8, 11), (5, 2)):
            r = int(np.clip(np.floor((y + T_REF * params[w, 1]) * rows / H), 0, rows - 1))
            c = int(np.clip(np.floor((x + T_REF * params[w, 0]) * cols / W), 0, cols - 1))
            np.testing.assert_allclose(flow[w, y, x], params[w, 2 + 2 * (r * cols + c) :][:2], atol=1e-6)


def test_groups_of_rows_stop_as_their_own_ascents_would():
    peaks = torch.tensor([1.0, 1.2, 3.0, 2.5, 0.5])  # rows 2-3 (group 1) take longer to settle
    groups = torch.tensor([0, 0, 1, 1, 2])
    calls = []

    def objective_of(rows):
        def objective(theta):
            calls.append(len(rows))
            return 20.0 - (theta[:, 0] - peaks[rows]) ** 2

        return objective

    kw = dict(steps=100, lr=torch.tensor([0.1]), stop_tol=1e-4)
    together = ascend(objective_of(torch.arange(5)), torch.zeros(5, 1), groups=groups, **kw)
    steps_together = len(calls)
    alone, steps_alone = [], []
    for g in range(3):
        rows = torch.nonzero(groups == g)[:, 0]
        calls.clear()
        alone.append(ascend(objective_of(rows), torch.zeros(len(rows), 1), **kw))
        steps_alone.append(len(calls))
    assert steps_alone[0] < steps_alone[1] and steps_alone[2] < steps_alone[1]  # the groups stop apart
    assert steps_together == max(steps_alone)  # one launch per step for all, until the last group stops
    for got, want in zip(together, alone_joined := [torch.cat(parts) for parts in zip(*alone)]):
        torch.testing.assert_close(got, want, rtol=0, atol=0)
    ungrouped = ascend(objective_of(torch.arange(5)), torch.zeros(5, 1), **kw)[0]
    assert not torch.equal(ungrouped, alone_joined[0])  # group 0 ascends further when it must wait for group 1


class _HostReads(TorchFunctionMode):
    """Counts the torch calls that make the host wait for a GPU: values read on the host and copies to it."""

    names = {"__bool__", "item", "__int__", "__float__", "__index__", "tolist", "cpu", "numpy"}

    def __init__(self):
        super().__init__()
        self.n = 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        self.n += getattr(func, "__name__", "") in self.names
        return func(*args, **(kwargs or {}))


def _fit_reads(n_windows: int, iterations: int, groups: int) -> tuple[int, FitResult]:
    ev = _stream(n=400 * n_windows, seed=3)
    edges = np.linspace(0.0, 1.0, n_windows + 1)
    t0, t1 = edges[:-1], edges[1:]
    batch, _, _ = WindowEvents(ev, torch.device("cpu")).gather(t0, t1, event_ranges(ev, t0, t1))
    batch.groups = torch.arange(n_windows) * groups // n_windows
    s = dataclasses.replace(
        CMaxSettings.defaults(),
        model="grid_flow",
        grid_nodes=(5, 5),
        iterations=iterations,
        multi_start=3,
        stop_tol=0.0,
    )
    with _HostReads() as reads:
        fit = fit_windows(batch, s)
    return reads.n, fit


def test_the_fit_reads_the_host_as_often_for_any_number_of_windows_and_steps():
    _fit_reads(1, 1, 1)  # once first: what is built once per process (the blur's taps) is not counted
    few, fit_few = _fit_reads(2, 4, 1)
    many, fit_many = _fit_reads(9, 8, 3)
    assert few == many, (few, many)  # no host work per window, per group or per ascent step
    assert few < 40
    assert fit_many.params.shape == (9, param_count("grid_flow", (5, 5))) and torch.isfinite(fit_many.params).all()


@pytest.mark.parametrize("anchor_frames", [0, 4])
def test_a_chunk_fitted_in_one_call_gives_each_group_its_own_fit(monkeypatch, anchor_frames):
    rng = np.random.default_rng(4)
    n = 6000
    t = np.sort(rng.uniform(0.0, 1.0, n))
    x0, y0 = rng.uniform(0, W, 40), rng.uniform(0, H, 40)
    k = rng.integers(0, 40, n)  # 40 dots moving right at 6 px/s
    ev = EventStream.from_arrays(
        np.clip(np.round(x0[k] + 6 * t), 0, W - 1), np.clip(np.round(y0[k]), 0, H - 1), t, np.ones(n), width=W, height=H
    )
    windows = make_windows(np.linspace(0.0, 1.0, 11), max_frames=2, seed=0)
    s = settings_from_config(
        dict(model="translation", iterations=30, multi_start=1, batch_windows=3, min_events=50)
        | dict(anchor_frames=anchor_frames, anchor_stride=2, refit_below=1.0)
    )
    per_group = compute_motion_prior(ev, windows, s, progress=False)
    monkeypatch.setattr(prior_mod, "_one_fit_call", lambda device: True)
    one_call = compute_motion_prior(ev, windows, s, progress=False)
    assert per_group.valid.sum() >= 8
    np.testing.assert_array_equal(one_call.valid, per_group.valid)
    np.testing.assert_allclose(one_call.params, per_group.params, atol=1e-3)  # float sums only
    np.testing.assert_array_equal(one_call.refitted, per_group.refitted)
