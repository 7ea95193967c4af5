"""The scene data model: EventStream, PinholeCamera, Trajectory, Scene and its folder format.

Every bad input must raise InputError naming the file (or object) and the field.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fastev.errors import InputError
from fastev.scene import EventStream, GroundTruth, PinholeCamera, Scene, SceneMeta, Trajectory, look_at
from fastev.scene.trajectory import quaternion_to_rotation, rotation_to_quaternion

W, H = 16, 12


def _rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _pose(R: np.ndarray, c) -> np.ndarray:
    P = np.eye(4)
    P[:3, :3], P[:3, 3] = R, c
    return P


def _orbit(n: int = 5, t0: float = 0.0, t1: float = 1.0) -> Trajectory:
    t = np.linspace(t0, t1, n)
    poses = np.stack([look_at([2 * np.cos(a), 2 * np.sin(a), 0.5], [0, 0, 0]) for a in np.linspace(0, 1, n)])
    return Trajectory(t, poses, source="orbit")


def _events(n: int = 50, seed: int = 0, t1: float = 1.0) -> EventStream:
    rng = np.random.default_rng(seed)
    return EventStream.from_arrays(
        rng.integers(0, W, n),
        rng.integers(0, H, n),
        np.sort(rng.uniform(0, t1, n)),
        rng.choice([-1, 1], n),
        width=W,
        height=H,
        source="mem",
    )


def _scene(with_gt: bool = True) -> Scene:
    ev = _events()
    cam = PinholeCamera.from_fov(W, H, 60.0)
    tr = _orbit(5, -0.1, 1.1)
    gt = None
    if with_gt:
        gt = GroundTruth(
            times=np.array([0.2, 0.8]),
            poses=tr.interpolate(np.array([0.2, 0.8])),
            intensity=np.full((2, H, W), 0.5, np.float32),
            depth=np.ones((2, H, W), np.float32),
            mask=np.ones((2, H, W), bool),
        )
    return Scene(ev, cam, tr, SceneMeta(name="t", contrast_threshold=0.25), gt)


# ------------------------------------------------------------------------------------------------ events
@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(x=[0, 1], y=[0, 1], t=[0.5, 0.1], p=[1, -1]), "t"),  # unsorted
        (dict(x=[0, 1], y=[0, 1], t=[0.0, np.nan], p=[1, -1]), "t"),  # NaN time
        (dict(x=[0, W], y=[0, 1], t=[0.0, 0.1], p=[1, -1]), "x"),  # outside the sensor
        (dict(x=[0, 1], y=[-1, 1], t=[0.0, 0.1], p=[1, -1]), "y"),
        (dict(x=[0, 1], y=[0, 1], t=[0.0, 0.1], p=[1, 2]), "p"),  # bad polarity
        (dict(x=[0, 1, 2], y=[0, 1], t=[0.0, 0.1], p=[1, -1]), "x"),  # wrong length
        (dict(x=[0.5, 1], y=[0, 1], t=[0.0, 0.1], p=[1, -1]), "x"),  # non-integer pixel
        (dict(x=[0, 1], y=[0, 1], t=np.zeros((2, 1)), p=[1, -1]), "t"),  # wrong shape of t
        (dict(x=[0, 1], y=[0, 1], t=np.array(["a", "b"]), p=[1, -1]), "t"),  # wrong dtype
    ],
)
def test_event_stream_rejects_bad_input(kwargs, field):
    with pytest.raises(InputError) as e:
        EventStream.from_arrays(**kwargs, width=W, height=H, source="rec/events.npz")
    assert e.value.where == "rec/events.npz"
    assert e.value.field == field


def test_event_stream_binary_polarity_sort_and_duplicates():
    ev = EventStream.from_arrays(
        [3, 1, 2], [0, 1, 2], [0.2, 0.1, 0.1], [1, 0, 1], width=W, height=H, polarity="binary", sort=True
    )
    assert ev.t.tolist() == [0.1, 0.1, 0.2]  # stable sort, duplicate times allowed
    assert ev.x.tolist() == [1, 2, 3]
    assert ev.p.tolist() == [-1, 1, 1]
    assert ev.x.dtype == np.int16 and ev.p.dtype == np.int8 and ev.t.dtype == np.float64
    with pytest.raises(InputError) as e:
        EventStream.from_arrays([0], [0], [0.0], [-1], width=W, height=H, polarity="binary", source="f")
    assert e.value.field == "p"


def test_event_stream_windows_and_accumulation():
    ev = EventStream.from_arrays([0, 1, 1, 2], [0, 0, 0, 1], [0.0, 0.1, 0.2, 0.3], [1, 1, -1, -1], width=4, height=2)
    assert ev.index_range(0.1, 0.3) == (1, 3)
    assert ev.accumulate().tolist() == [[1, 0, 0, 0], [0, 0, -1, 0]]
    assert ev.counts().tolist() == [[1, 2, 0, 0], [0, 0, 1, 0]]
    cum = ev.cumulative_at(np.array([0.0, 0.15, 1.0]))
    assert (cum[2] - cum[0]).tolist() == ev.accumulate().tolist()
    assert cum[1].tolist() == [[1, 1, 0, 0], [0, 0, 0, 0]]
    assert ev.polarity_balance() == 0.5


# ------------------------------------------------------------------------------------------------ trajectory
def test_trajectory_rejects_bad_poses():
    good = np.tile(np.eye(4), (3, 1, 1))
    cases = []
    dup = (np.array([0.0, 0.0, 0.0]), good, "timestamps")  # duplicate-only timestamps
    unsorted = (np.array([0.0, 2.0, 1.0]), good, "timestamps")
    nan_t = (np.array([0.0, np.nan, 1.0]), good, "timestamps")
    nan_pose = good.copy()
    nan_pose[1, 0, 3] = np.nan
    scaled = good.copy()
    scaled[2, :3, :3] *= 1.5  # not orthonormal
    mirror = good.copy()
    mirror[0, 0, 0] = -1  # det -1
    bottom = good.copy()
    bottom[1, 3, 0] = 0.5  # last row not 0 0 0 1
    t = np.array([0.0, 1.0, 2.0])
    cases = [
        dup,
        unsorted,
        nan_t,
        (t, nan_pose, "poses[1]"),
        (t, scaled, "poses[2]"),
        (t, mirror, "poses[0]"),
        (t, bottom, "poses[1]"),
        (t, good[:2], "poses"),
        (np.zeros(0), good[:0], "timestamps"),
    ]
    for times, poses, field in cases:
        with pytest.raises(InputError) as e:
            Trajectory(times, poses, source="scene/trajectory.npz")
        assert e.value.where == "scene/trajectory.npz"
        assert e.value.field == field, (field, str(e.value))


def test_se3_interpolation_matches_known_poses():
    # a camera turning about z at a constant rate while its centre moves on a straight line
    omega, v, c0 = 0.7, np.array([0.3, -0.2, 0.1]), np.array([1.0, 2.0, 3.0])
    t = np.linspace(0.0, 2.0, 9)
    tr = Trajectory(t, np.stack([_pose(_rot_z(omega * s), c0 + v * s) for s in t]))
    q = np.array([0.0, 0.11, 0.5, 1.3, 1.999, 2.0])
    out = tr.interpolate(q)
    for s, P in zip(q, out):
        np.testing.assert_allclose(P, _pose(_rot_z(omega * s), c0 + v * s), atol=1e-12)
    np.testing.assert_allclose(tr.interpolate(t), tr.poses, atol=1e-12)
    with pytest.raises(InputError) as e:
        tr.interpolate(np.array([2.5]))
    assert e.value.field == "timestamps"
    assert tr.covers(0.0, 2.0) and not tr.covers(-0.1, 1.0)
    single = Trajectory(np.array([1.0]), tr.poses[:1])
    np.testing.assert_allclose(single.interpolate(np.array([1.0])), tr.poses[:1])


def test_slerp_takes_the_short_way_and_stays_rigid():
    a, b = _rot_z(np.deg2rad(170)), _rot_z(np.deg2rad(-170))  # 20 degrees apart across +-180
    tr = Trajectory(np.array([0.0, 1.0]), np.stack([_pose(a, [0, 0, 0]), _pose(b, [0, 0, 0])]))
    mid = tr.interpolate(np.array([0.5]))[0]
    np.testing.assert_allclose(mid[:3, :3], _rot_z(np.pi), atol=1e-12)
    np.testing.assert_allclose(mid[:3, :3] @ mid[:3, :3].T, np.eye(3), atol=1e-12)


def test_quaternion_round_trip_including_half_turns():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(200, 4))
    q = np.concatenate([q, [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0.7071068, 0.7071068, 0, 0]]])
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R = quaternion_to_rotation(q)
    back = rotation_to_quaternion(R)
    np.testing.assert_allclose(quaternion_to_rotation(back), R, atol=1e-12)
    assert np.all(back[:, 3] >= 0)
    np.testing.assert_allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-9)


# ------------------------------------------------------------------------------------------------ camera
def test_camera_distortion_round_trip():
    cam = PinholeCamera(300.0, 310.0, 160.2, 119.7, 320, 240, (-0.3, 0.12, 1e-3, -5e-4, -0.02))
    v, u = np.mgrid[0:240:7, 0:320:9].astype(np.float64)
    x, y = cam.undistort_points(u.ravel(), v.ravel(), iterations=50)
    u2, v2 = cam.distort_normalised(x, y)
    assert np.abs(u2 - u.ravel()).max() < 1e-6 and np.abs(v2 - v.ravel()).max() < 1e-6
    # the ray directions of the pixel centres project back onto the pixel centres
    d = cam.pixel_directions().reshape(-1, 3).astype(np.float64)
    pu, pv = cam.project(d)
    vv, uu = np.mgrid[0:240, 0:320]
    assert np.abs(pu - uu.ravel()).max() < 1e-3 and np.abs(pv - vv.ravel()).max() < 1e-3


def test_camera_ideal_and_errors():
    cam = PinholeCamera.from_fov(W, H, 90.0)
    assert cam.fx == pytest.approx(W / 2) and not cam.distorted
    np.testing.assert_allclose(PinholeCamera.from_matrix(cam.K, W, H).K, cam.K)
    for bad in (dict(fx=-1.0), dict(fy=np.nan), dict(width=0), dict(distortion=(0.1, 0.2))):
        kw = dict(fx=10.0, fy=10.0, cx=5.0, cy=5.0, width=W, height=H) | bad
        with pytest.raises(InputError) as e:
            PinholeCamera(**kw)
        assert e.value.where == "camera"
    with pytest.raises(InputError) as e:
        PinholeCamera.from_dict({"fx": 1, "fy": 1, "cx": 0, "cy": 0, "width": 4}, where="s/scene.yaml")
    assert e.value.where == "s/scene.yaml" and e.value.field == "camera.height"


# ------------------------------------------------------------------------------------------------ scene
def test_scene_round_trip(tmp_path):
    sc = _scene()
    sc.save(tmp_path / "s")
    back = Scene.load(tmp_path / "s")
    for k in ("x", "y", "t", "p"):
        np.testing.assert_array_equal(getattr(back.events, k), getattr(sc.events, k))
    np.testing.assert_array_equal(back.trajectory.poses, sc.trajectory.poses)
    np.testing.assert_array_equal(back.gt.intensity, sc.gt.intensity)
    assert back.camera == sc.camera and back.meta.contrast_threshold == 0.25
    assert back.require_poses() is back.trajectory


def test_scene_save_refuses_existing_and_is_atomic(tmp_path):
    sc = _scene()
    sc.save(tmp_path / "s")
    with pytest.raises(FileExistsError):
        sc.save(tmp_path / "s")
    bad = _scene()
    bad.gt.depth[0, 0, 0] = np.nan  # write_npz refuses it after events.npz was written
    with pytest.raises(ValueError):
        bad.save(tmp_path / "s", overwrite=True)
    with pytest.raises(ValueError):
        bad.save(tmp_path / "new")
    assert not (tmp_path / "new").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]  # no temporary folders left
    assert Scene.load(tmp_path / "s").gt is not None  # the old scene is intact


def _saved(tmp_path: Path) -> Path:
    return _scene().save(tmp_path / "s")


def _refused(d, file: str, field: str) -> None:
    """Scene.load(d) fails with an InputError naming ``file`` and ``field``."""
    with pytest.raises(InputError) as e:
        Scene.load(d)
    assert e.value.where.endswith(file) and e.value.field == field


def test_scene_load_truncated_npz_names_file(tmp_path):
    d = _saved(tmp_path)
    data = (d / "events.npz").read_bytes()
    (d / "events.npz").write_bytes(data[: len(data) // 2])
    _refused(d, "events.npz", "file")


def test_scene_load_missing_array_and_wrong_shapes(tmp_path):
    d = _saved(tmp_path)
    z = dict(np.load(d / "events.npz"))
    np.savez(d / "events.npz", x=z["x"], y=z["y"], t=z["t"])
    _refused(d, "events.npz", "p")

    d = _saved(tmp_path / "b")
    tr = dict(np.load(d / "trajectory.npz"))
    np.savez(d / "trajectory.npz", timestamps=tr["timestamps"], poses=tr["poses"][:, :3, :])
    _refused(d, "trajectory.npz", "poses")

    d = _saved(tmp_path / "c")
    g = dict(np.load(d / "gt.npz"))
    g["depth"] = g["depth"][:, :-1]
    np.savez(d / "gt.npz", **g)
    _refused(d, "gt.npz", "depth")


def test_scene_load_events_outside_sensor_and_unsorted(tmp_path):
    d = _saved(tmp_path)
    z = dict(np.load(d / "events.npz"))
    z["x"][3] = W + 2
    np.savez(d / "events.npz", **z)
    _refused(d, "events.npz", "x")
    z["x"][3] = 0
    z["t"][[3, 4]] = z["t"][[4, 3]] + np.array([0.0, 1e-3])
    np.savez(d / "events.npz", **z)
    with pytest.raises(InputError) as e:
        Scene.load(d)
    assert e.value.field == "t"


def test_scene_load_non_rigid_and_nan_poses(tmp_path):
    d = _saved(tmp_path)
    tr = dict(np.load(d / "trajectory.npz"))
    tr["poses"][2, :3, :3] *= 2
    np.savez(d / "trajectory.npz", **tr)
    _refused(d, "trajectory.npz", "poses[2]")
    tr["poses"][2, :3, :3] /= 2
    tr["poses"][1, 0, 3] = np.nan
    np.savez(d / "trajectory.npz", **tr)
    with pytest.raises(InputError) as e:
        Scene.load(d)
    assert e.value.field == "poses[1]"


def test_scene_load_yaml_errors(tmp_path):
    with pytest.raises(InputError) as e:
        Scene.load(tmp_path)
    assert e.value.field == "scene.yaml"
    d = _saved(tmp_path)
    text = (d / "scene.yaml").read_text()
    (d / "scene.yaml").write_text(text.replace("format_version: 1", "format_version: 7"))
    _refused(d, "scene.yaml", "format_version")
    (d / "scene.yaml").write_text(text.replace("count: 50", "count: 51"))
    with pytest.raises(InputError) as e:
        Scene.load(d)
    assert e.value.where.endswith("events.npz")
    (d / "scene.yaml").write_text("format: [unclosed\n")
    with pytest.raises(InputError) as e:
        Scene.load(d)
    assert e.value.field == "yaml"


def test_require_poses_events_only_and_coverage():
    ev = _events(t1=1.0)
    cam = PinholeCamera.from_fov(W, H, 60.0)
    only = Scene(ev, cam, None, SceneMeta(name="only"))
    with pytest.raises(InputError) as e:
        only.require_poses()
    assert e.value.field == "trajectory" and "--poses" in str(e.value)
    short = Scene(ev, cam, _orbit(5, 0.3, 0.6), SceneMeta(name="short"))
    with pytest.raises(InputError) as e:
        short.require_poses()
    assert e.value.where == "orbit" and e.value.field == "timestamps"


def test_scene_checks_sensor_size_and_meta():
    ev = _events()
    with pytest.raises(InputError) as e:
        Scene(ev, PinholeCamera.from_fov(W + 1, H, 60.0), None, SceneMeta())
    assert e.value.field == "sensor size"
    with pytest.raises(InputError) as e:
        SceneMeta(aabb=(0, 0, 0, 1, 1))
    assert e.value.field == "bounds.aabb"
    with pytest.raises(InputError) as e:
        SceneMeta(color="rgb")
    assert e.value.field == "color"
    with pytest.raises(InputError) as e:
        SceneMeta(contrast_threshold=-0.2)
    assert e.value.field == "contrast_threshold"
