"""Times derived from one clock by different float64 formulas must agree: a scene whose last event and
last pose meet is always accepted (coverage checks, interpolation, anchors, ground-truth views)."""

from __future__ import annotations

import numpy as np
import pytest

from fastev.errors import InputError
from fastev.priors.anchors import anchor_windows
from fastev.priors.windows import make_windows
from fastev.scene.scene import GroundTruth
from fastev.scene.trajectory import TIME_FLOOR_S, Trajectory, time_tolerance


def _orbit(times: np.ndarray) -> Trajectory:
    """A camera turning about the vertical axis, one pose per time (only the times matter here)."""
    a = np.linspace(0, 1.5, len(times))
    c, s = np.cos(a), np.sin(a)
    poses = np.tile(np.eye(4), (len(times), 1, 1))
    poses[:, 0, 0], poses[:, 0, 2], poses[:, 2, 0], poses[:, 2, 2] = c, s, -s, c
    poses[:, :3, 3] = np.stack([2 * s, np.zeros_like(a), -2 * c], 1)
    return Trajectory(times, poses, source="trajectory.npz")


def test_the_reported_scene_is_covered():
    # the two ends of the report: windows (anchors) to 58.999917599105146 s, poses to 58.99991759910514 s
    tr = _orbit(np.linspace(0.0, 58.99991759910514, 60))
    assert tr.covers(0.0, 58.999917599105146)
    pose = tr.interpolate(np.array([58.999917599105146]))[0]
    np.testing.assert_allclose(pose, tr.poses[-1], atol=1e-12)


@pytest.mark.parametrize("scale", [1.0, 1e-3, 59.0, 1e6, 1.7e9])
def test_eventnerf_pose_times_windows_and_anchors_agree(scale):
    """Pose i of F at i / (F - 1) * max(t) (EventNeRF's formula, not numpy's linspace), for many F and
    last-event times: every training window and every anchor lies inside the poses' span, and the
    trajectory can be looked up at all their ends."""
    rng = np.random.default_rng(7)
    for _ in range(12):
        f = int(rng.integers(2, 1200))
        t_max = float(rng.uniform(0.2, 1.0)) * scale
        times = np.array([i / (f - 1) * t_max for i in range(f)])
        if scale >= 1e9:  # an absolute clock: the poses start far from 0
            times = times * 1e-9 + scale
        tr = _orbit(times)
        w = make_windows(times, int(rng.integers(1, 60)), seed=int(rng.integers(0, 100)))
        assert tr.covers(float(w.t0.min()), float(w.t1.max()))
        for frames, stride in ((4, 2), (10, 5), (50, 25), (3 * f, 1)):
            a = anchor_windows(w, frames, stride).windows
            assert a.t0.min() >= times[0] and a.t1.max() <= times[-1]
            tr.interpolate(np.concatenate([a.t0, a.t1]))


def test_tolerance_is_tight():
    tr = _orbit(np.linspace(0.0, 1.0, 11))
    tol = tr.tolerance
    assert tol == TIME_FLOOR_S
    assert tr.covers(-0.5 * tol, 1.0 + 0.5 * tol)
    assert not tr.covers(-3 * tol, 1.0)
    assert not tr.covers(0.0, 1.0 + 3 * tol)
    with pytest.raises(InputError) as e:
        tr.interpolate(np.array([1.0 + 1e-6]))
    assert e.value.field == "timestamps"
    assert time_tolerance(1.7e9) < 1e-4  # an absolute seconds clock keeps sub-0.1 ms checks


def test_ground_truth_view_times_at_the_span_ends():
    t_max = 0.9871234567
    tr = _orbit(np.linspace(0.0, t_max, 1001))
    views = np.array([i / 4 * t_max for i in range(5)]) + np.array([0, 0, 0, 0, 2e-16])
    gt = GroundTruth(times=views, poses=tr.interpolate(np.minimum(views, t_max)))
    gt.validate("gt.npz", 4, 4, tr)
    late = GroundTruth(times=views + np.array([0, 0, 0, 0, 1e-6]), poses=gt.poses)
    with pytest.raises(InputError) as e:
        late.validate("gt.npz", 4, 4, tr)
    assert e.value.field == "times"
