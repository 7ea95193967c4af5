"""The motion prior with known camera motion (priors.epipolar): the node lines against direct
projection, and the fit on synthetic streams whose flow a camera's motion explains. CPU, tiny sizes."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_priors import H, W, _one_torch_thread, depth_bump, edge_stream, endpoint_errors

from error_support import input_error
from fastev.priors import cmax
from fastev.priors import prior as prior_mod
from fastev.priors.epipolar import CameraMotion, scene_motion
from fastev.priors.prior import compute_motion_prior, load_or_compute_prior, prior_cache_key, settings_from_config
from fastev.priors.windows import make_windows
from fastev.scene.camera import PinholeCamera
from fastev.scene.trajectory import Trajectory, look_at

pytestmark = pytest.mark.usefixtures(_one_torch_thread.__name__)  # one torch thread: tiny tensors

CAMERA = PinholeCamera(80.0, 80.0, (W - 1) / 2, (H - 1) / 2, W, H)
TIMES = np.linspace(0.0, 1.0, 6)
WINDOWS = make_windows(TIMES, max_frames=3, seed=0)


def sliding(direction, speed=0.5) -> CameraMotion:
    """A camera looking along +z (identity rotation) whose centre moves ``speed`` x direction per second."""
    poses = np.tile(np.eye(4), (len(TIMES), 1, 1))
    poses[:, :3, 3] = speed * TIMES[:, None] * np.asarray(direction, dtype=float)
    return CameraMotion(CAMERA, Trajectory(TIMES, poses))


def turning(degrees_per_s: float) -> CameraMotion:
    """A camera at the origin turning about its y axis (yaw), ``degrees_per_s``."""
    poses = np.tile(np.eye(4), (len(TIMES), 1, 1))
    for i, t in enumerate(TIMES):
        a = np.deg2rad(degrees_per_s * t)
        poses[i, :3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    return CameraMotion(CAMERA, Trajectory(TIMES, poses))


def projected(pose: np.ndarray, points: np.ndarray) -> np.ndarray:
    """[N, 2] pixels of world points [N, 3] in the camera of camera-to-world ``pose``."""
    return np.stack(CAMERA.project((points - pose[:3, 3]) @ pose[:3, :3]), axis=-1)


# ------------------------------------------------------------------------------ the lines
def test_a_sliding_camera_gives_lines_away_from_its_motion_and_no_rotation():
    a, e, ok = sliding((1.0, 0.0, 0.0)).node_lines(np.array([0.2]), np.array([0.6]), (5, 7), H, W)
    assert a.shape == (1, 35, 2) and e.shape == (1, 35, 2) and ok.all()
    np.testing.assert_allclose(a, 0.0, atol=1e-9)  # points at infinity stay put
    np.testing.assert_allclose(e, np.broadcast_to([-1.0, 0.0], e.shape), atol=1e-9)  # content moves left
    _, e_fwd, _ = sliding((0.0, 0.0, 1.0)).node_lines(np.array([0.2]), np.array([0.6]), (5, 7), H, W)
    x, y = cmax.node_positions((5, 7), H, W)
    away = np.stack([x - CAMERA.cx, y - CAMERA.cy], axis=-1)  # moving forward: away from the centre
    unit = away / np.maximum(np.linalg.norm(away, axis=-1, keepdims=True), 1e-12)
    off_centre = np.linalg.norm(away, axis=-1) > 1.0
    np.testing.assert_allclose(e_fwd[0][off_centre], unit[off_centre], atol=1e-6)


def test_a_turning_camera_moves_every_node_by_its_rotation_alone():
    motion = turning(20.0)
    t0, t1 = np.array([0.2]), np.array([0.6])
    a, e, ok = motion.node_lines(t0, t1, (3, 4), H, W)
    assert ok.all()
    np.testing.assert_array_equal(e, 0.0)  # no travel: the flow is the rotation's, fully known
    p0, pr, p1 = motion.trajectory.interpolate(np.array([0.2, 0.4, 0.6]))
    x, y = cmax.node_positions((3, 4), H, W)
    rays = np.stack([(x - CAMERA.cx) / CAMERA.fx, (y - CAMERA.cy) / CAMERA.fy, np.ones_like(x)], axis=-1)
    far = 1e6 * rays @ pr[:3, :3].T + pr[:3, 3]  # the points seen at the nodes at t_ref, far away
    np.testing.assert_allclose(a[0], projected(p1, far) - projected(p0, far), atol=1e-3)
    assert np.abs(a[0, :, 0]).min() > 5.0  # 8 degrees of yaw move content by pixels


def test_the_flow_of_any_point_lies_on_its_nodes_line():
    # an orbit: the camera circles a centre at 4 m, looking at it; points at 3-5 m in front of it
    times = np.linspace(0.0, 1.0, 6)
    poses = np.stack(
        [look_at(np.array([4 * np.cos(a), 4 * np.sin(a), 0.5]), np.zeros(3)) for a in np.deg2rad(10.0) * times]
    )
    motion = CameraMotion(CAMERA, Trajectory(times, poses))
    t0, t1 = np.array([0.1]), np.array([0.9])
    a, e, ok = motion.node_lines(t0, t1, (4, 5), H, W)
    assert ok.all() and (np.linalg.norm(e, axis=-1) > 0.99).all()
    p0, pr, p1 = motion.trajectory.interpolate(np.array([0.1, 0.5, 0.9]))
    x, y = cmax.node_positions((4, 5), H, W)
    rays = np.stack([(x - CAMERA.cx) / CAMERA.fx, (y - CAMERA.cy) / CAMERA.fy, np.ones_like(x)], axis=-1)
    for depth in (3.0, 4.0, 5.0):
        points = depth * rays @ pr[:3, :3].T + pr[:3, 3]
        flow = projected(p1, points) - projected(p0, points)
        r = flow - a[0]
        across = r[:, 0] * e[0, :, 1] - r[:, 1] * e[0, :, 0]
        # first order in the inverse depth: across the line by under 1 % of the displacement
        assert np.abs(across).max() < 0.01 * np.linalg.norm(flow, axis=-1).max(), (depth, np.abs(across).max())


def test_nodes_behind_the_camera_and_windows_that_turn_too_far_have_no_lines():
    # +-14 degrees of yaw either side of t_ref: a fish-eye-wide pinhole (78 degrees
    # from the axis at the sensor's side edges) turns its side columns behind it, the middle one not
    wide = dataclasses.replace(CAMERA, fx=10.0, fy=10.0)
    _, _, ok = dataclasses.replace(turning(70.0), camera=wide).node_lines(
        np.array([0.2]), np.array([0.6]), (3, 3), H, W
    )
    assert ok.reshape(3, 3).tolist() == [[False, True, False]] * 3

    # an orbit that turns far within a window bends the lines past MAX_LINE_ERROR_PX: no line at any node
    def orbit(deg: float) -> CameraMotion:
        poses = np.stack(
            [look_at(np.array([4 * np.cos(a), 4 * np.sin(a), 0.5]), np.zeros(3)) for a in np.deg2rad(deg) * TIMES]
        )
        return CameraMotion(CAMERA, Trajectory(TIMES, poses))

    assert orbit(20.0).node_lines(np.array([0.0]), np.array([1.0]), (5, 5), H, W)[2].all()
    bent = orbit(120.0).node_lines(np.array([0.0]), np.array([1.0]), (5, 5), H, W)[2]
    assert bent.mean() < 0.5  # the centre column still sees the orbit's centre on its line; the window is fitted free


def test_lines_need_the_events_sensor_and_poses_over_the_windows():
    motion = sliding((1.0, 0.0, 0.0))
    with input_error("camera", where="motion prior"):
        motion.node_lines(np.array([0.2]), np.array([0.6]), (3, 3), H + 1, W)
    with input_error("timestamps"):  # poses over every window
        motion.node_lines(np.array([0.2]), np.array([1.5]), (3, 3), H, W)


# ------------------------------------------------------------------------------ the fit
@pytest.fixture(scope="module")
def parallax_stream():
    """Content moving left, 3x faster on a bump near the centre: a camera sliding right past a surface
    with a bump towards it (the flow is horizontal everywhere, its size the inverse depth)."""
    motion = depth_bump((-15.0, 0.0), (-45.0, 0.0), (W / 2, H / 2), radius=14.0)
    ev, samples = edge_stream(motion, n_events=20_000, shift=(15.0, 0.0), seed=5)
    return motion, ev, samples


def fit(ev, motion=None, **settings):
    return compute_motion_prior(
        ev,
        WINDOWS,
        settings_from_config({"model": "grid_flow", "anchor_frames": 0, **settings}),
        progress=False,
        motion=motion,
    )


def test_known_camera_motion_keeps_the_flow_on_its_lines(parallax_stream):
    truth, ev, samples = parallax_stream
    free = fit(ev)
    on_lines = fit(ev, sliding((1.0, 0.0, 0.0)))
    assert on_lines.epipolar and not free.epipolar
    assert on_lines.summary()["epipolar"] is True and on_lines.valid.all()
    # every node on a horizontal line: no vertical flow anywhere (the free fit has some)
    assert np.abs(on_lines.flow[..., 1]).max() == 0.0
    assert np.abs(free.flow[..., 1].astype(np.float32)).max() > 0.05
    e_lines = endpoint_errors(on_lines, truth, samples, WINDOWS)
    e_free = endpoint_errors(free, truth, samples, WINDOWS)
    assert e_lines.mean() < 1.0 and e_lines.mean() < e_free.mean(), (e_lines, e_free)


def test_wrong_camera_motion_binds_the_flow_to_its_lines(parallax_stream):
    # the poses say the camera moved down, the events say the content moved left: the lines win,
    # which shows that they constrain the fit (and why the poses must be the events' own)
    truth, ev, samples = parallax_stream
    wrong = fit(ev, sliding((0.0, 1.0, 0.0)))
    node_flow = wrong.params[:, 2:].reshape(len(WINDOWS), -1, 2)
    np.testing.assert_allclose(node_flow[..., 0], 0.0, atol=1e-5)
    assert endpoint_errors(wrong, truth, samples, WINDOWS).mean() > 5.0


def test_epipolar_setting(parallax_stream):
    _, ev, _ = parallax_stream
    with input_error("priors.epipolar", where="motion prior"):  # no poses
        fit(ev, None, epipolar="poses", iterations=2)
    with input_error("priors.epipolar", where="priors config"):
        settings_from_config({"epipolar": "maybe"})
    # "none" ignores the poses; other models have no nodes to put on lines
    assert not fit(ev, sliding((1.0, 0.0, 0.0)), epipolar="none", iterations=2).epipolar
    other = compute_motion_prior(
        ev,
        WINDOWS,
        settings_from_config({"model": "homography", "anchor_frames": 0, "iterations": 2}),
        progress=False,
        motion=sliding((1.0, 0.0, 0.0)),
    )
    assert not other.epipolar
    with input_error("timestamps"):  # poses over every window
        late = Trajectory(TIMES + 0.5, sliding((1.0, 0.0, 0.0)).trajectory.poses)
        fit(ev, CameraMotion(CAMERA, late), iterations=2)


def test_the_cache_key_holds_the_poses_used(tmp_path, parallax_stream, monkeypatch):
    _, ev, _ = parallax_stream
    cfg = {"model": "grid_flow", "anchor_frames": 0, "iterations": 3, "multi_start": 3, "levels": 1}
    s = settings_from_config(cfg)
    right, down = sliding((1.0, 0.0, 0.0)), sliding((0.0, 1.0, 0.0))
    keys = {
        prior_cache_key(ev, WINDOWS, s),
        prior_cache_key(ev, WINDOWS, s, right),
        prior_cache_key(ev, WINDOWS, s, down),
    }
    assert len(keys) == 3
    # poses that the settings do not use change nothing
    off = settings_from_config({**cfg, "epipolar": "none"})
    assert prior_cache_key(ev, WINDOWS, off, right) == prior_cache_key(ev, WINDOWS, off)
    calls = []
    real = prior_mod.compute_motion_prior
    monkeypatch.setattr(prior_mod, "compute_motion_prior", lambda *a, **k: (calls.append(1), real(*a, **k))[1])
    first = load_or_compute_prior(tmp_path, ev, WINDOWS, cfg, progress=False, motion=right)
    again = load_or_compute_prior(tmp_path, ev, WINDOWS, cfg, progress=False, motion=right)
    assert len(calls) == 1 and again.epipolar and first.epipolar
    assert again.fits_on_lines == first.fits_on_lines == (len(WINDOWS), len(WINDOWS))
    np.testing.assert_array_equal(again.flow, first.flow)
    load_or_compute_prior(tmp_path, ev, WINDOWS, cfg, progress=False, motion=down)
    assert len(calls) == 2


def test_scene_motion_is_none_without_poses():
    class EventsOnly:
        trajectory = None
        camera = CAMERA

    assert scene_motion(EventsOnly()) is None


def test_windows_where_the_camera_turns_too_far_are_fitted_without_lines(parallax_stream):
    # the camera slides right, and from t = 0.4 s also spins (200 degrees by 1 s): the windows after
    # 0.4 s have no lines and are fitted as without poses, the others on their lines, in one batch
    _, ev, _ = parallax_stream
    poses = sliding((1.0, 0.0, 0.0)).trajectory.poses.copy()
    for i, t in enumerate(TIMES):
        a = np.deg2rad(max(0.0, t - 0.4) * 200.0 / 0.6)
        poses[i, :3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    spinning = CameraMotion(CAMERA, Trajectory(TIMES, poses))
    exact = dict(stop_tol=0.0, iterations=10)  # rows stop together otherwise: batches would differ
    mixed = fit(ev, spinning, **exact)
    on = WINDOWS.t1 <= 0.4 + 1e-9
    assert 0 < on.sum() < len(WINDOWS)
    assert mixed.fits_on_lines == (int(on.sum()), len(WINDOWS)) and mixed.epipolar
    assert mixed.summary()["fits_on_lines"] == int(on.sum()) and mixed.summary()["fits_with_poses"] == len(WINDOWS)
    free = fit(ev, None, **exact)
    np.testing.assert_allclose(mixed.params[~on], free.params[~on], atol=1e-5)
    lines = fit(ev, sliding((1.0, 0.0, 0.0)), **exact)
    np.testing.assert_allclose(mixed.params[on], lines.params[on], atol=1e-5)
    assert np.abs(mixed.flow[on][..., 1]).max() == 0.0
