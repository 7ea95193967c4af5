"""The Event Camera Dataset's layout end to end: the real shapes_rotation slice (of the test recordings,
FASTEV_TEST_DATA), the true flow of a rotating camera, and the reader's bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from conftest import NO_DATA, SHARED_DATA
from fastev.cli import main
from fastev.priors.validation import rotation_displacement
from fastev.scene import Scene
from fastev.scene.camera import PinholeCamera
from fastev.scene.convert import convert
from fastev.scene.trajectory import quaternion_to_rotation

ECD = SHARED_DATA / "real" / "ecd_shapes_rotation"
# the slice's calib.txt, fx fy cx cy k1 k2 p1 p2 k3 (for the tests that need no data files)
ECD_CALIB = (
    199.092366542,
    198.82882047,
    132.192071378,
    110.712660011,
    -0.368436311798,
    0.150947243557,
    -0.000296130534385,
    -0.000759431726241,
    0.0,
)
needs_slice = pytest.mark.skipif(not (ECD / "events.txt").is_file(), reason=f"real/{ECD.name} {NO_DATA}")


def _turn(axis: str, angle: float) -> np.ndarray:
    """[4, 4] camera-to-world of a camera at the origin turned by ``angle`` radians about a world axis."""
    c, s = np.cos(angle), np.sin(angle)
    R = {
        "z": [[c, -s, 0], [s, c, 0], [0, 0, 1]],
        "y": [[c, 0, s], [0, 1, 0], [-s, 0, c]],
        "x": [[1, 0, 0], [0, c, -s], [0, s, c]],
    }[axis]
    P = np.eye(4)
    P[:3, :3] = R
    return P


# ---------------------------------------------------------------------------------------------- true flow
def test_rotation_about_the_optical_axis_turns_pixels_about_the_principal_point():
    cam = PinholeCamera(150.0, 150.0, 20.3, 14.6, 40, 30)
    theta = np.radians(2.0)
    flow = rotation_displacement(cam, np.eye(4), _turn("z", theta))
    # the camera turns by +theta about its z axis, so the content turns by -theta about (cx, cy)
    v, u = np.mgrid[0:30, 0:40].astype(np.float64)
    x, y = u - cam.cx, v - cam.cy
    want_u = np.cos(theta) * x + np.sin(theta) * y + cam.cx
    want_v = -np.sin(theta) * x + np.cos(theta) * y + cam.cy
    np.testing.assert_allclose(flow[..., 0], want_u - u, atol=1e-9)
    np.testing.assert_allclose(flow[..., 1], want_v - v, atol=1e-9)
    assert abs(flow[0, 0, 0]) > 0.4  # a corner moves (the test can fail)
    # only the rotation between the two poses counts: the same turn from elsewhere, with the centre moved
    start, end = _turn("x", 0.3), _turn("x", 0.3) @ _turn("z", theta)
    end[:3, 3] = [0.5, -0.2, 0.1]
    np.testing.assert_allclose(rotation_displacement(cam, start, end), flow, atol=1e-9)


def test_rotation_without_distortion_is_the_homography_k_r_k_inverse():
    cam = PinholeCamera(120.0, 118.0, 15.5, 11.0, 32, 24)
    c2w_0, c2w_1 = _turn("y", 0.02) @ _turn("x", -0.01), _turn("y", -0.03)
    K = cam.K
    H = K @ c2w_1[:3, :3].T @ c2w_0[:3, :3] @ np.linalg.inv(K)
    v, u = np.mgrid[0:24, 0:32].astype(np.float64)
    q = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    p = H @ q
    want = (p[:2] / p[2]).T.reshape(24, 32, 2) - np.stack([u, v], axis=-1)
    np.testing.assert_allclose(rotation_displacement(cam, c2w_0, c2w_1), want, atol=1e-9)


def test_rotation_with_the_slices_distortion_matches_opencv():
    """Undistort (OpenCV's iterative solver), turn the ray, project and distort again (cv2.projectPoints)."""
    fx, fy, cx, cy, *dist = ECD_CALIB
    cam = PinholeCamera(fx, fy, cx, cy, 240, 180, tuple(dist))
    c2w_0, c2w_1 = _turn("y", 0.01), _turn("y", 0.035) @ _turn("x", 0.01)
    v, u = np.mgrid[0:180:7, 0:240:7].astype(np.float64)
    pix = np.stack([u.ravel(), v.ravel()], axis=-1)
    K, d = cam.K, np.asarray(dist)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    ideal = cv2.undistortPoints(pix[:, None], K, d, criteria=crit).reshape(-1, 2)
    rays = np.concatenate([ideal, np.ones((len(ideal), 1))], axis=1) @ (c2w_1[:3, :3].T @ c2w_0[:3, :3]).T
    seen, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, d)
    want = seen.reshape(-1, 2) - pix
    got = rotation_displacement(cam, c2w_0, c2w_1)[v.astype(int).ravel(), u.astype(int).ravel()]
    assert np.abs(want).max() > 5.0  # a turn of a few pixels
    np.testing.assert_allclose(got, want, atol=1e-4)


# ---------------------------------------------------------------------------------------------- the real slice
@pytest.mark.shared
@needs_slice
def test_the_slice_converts_with_its_sensor_calibration_and_poses(tmp_path, capsys):
    assert main(["convert", str(ECD), str(tmp_path / "scene"), "--quiet"]) == 0
    sc = Scene.load(tmp_path / "scene")
    raw = np.loadtxt(ECD / "events.txt")  # t x y p, as the dataset writes them
    gt = np.loadtxt(ECD / "groundtruth.txt")  # t px py pz qx qy qz qw
    assert len(sc.events) == len(raw) == 20_000
    assert (sc.events.width, sc.events.height) == (240, 180) and "DAVIS240C" in sc.meta.extra["sensor_size"]
    np.testing.assert_allclose(sc.events.t, raw[:, 0], atol=1e-12)
    assert sc.events.x.max() < 240 and sc.events.y.max() < 180
    assert int((sc.events.p > 0).sum()) == int((raw[:, 3] == 1).sum())
    cam = sc.camera
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == ECD_CALIB[:4] and cam.distortion == ECD_CALIB[4:]
    tr = sc.require_poses()
    assert len(tr) == 27 and tr.covers(sc.events.t_start, sc.events.t_end)
    np.testing.assert_allclose(tr.timestamps, gt[:, 0])
    np.testing.assert_allclose(tr.centres, gt[:, 1:4])
    np.testing.assert_allclose(tr.poses[:, :3, :3], quaternion_to_rotation(gt[:, 4:8]), atol=1e-12)
    capsys.readouterr()
    assert main(["inspect", str(tmp_path / "scene"), "--no-image"]) == 0
    out = capsys.readouterr().out
    assert "240 x 180  (the Event Camera Dataset's DAVIS240C, assumed (no images.txt))" in out
    assert "27 over 0.13 s" in out and "distortion -0.3684 0.1509" in out
    # the camera only rotates: training stops before it starts, naming the poses, and writes nothing
    assert main(["train", str(tmp_path / "scene"), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "trajectory.npz: field poses: expected camera translation" in err and "only rotates" in err
    assert not (tmp_path / "run").exists()


@pytest.mark.shared
@needs_slice
def test_the_prior_on_the_slice_follows_the_rotation(tmp_path):
    """One window, poses 4-22 (the 90 ms the events cover), fitted on its own events without the poses:
    the rotation's flow there is 9.3 px and the prior's error about 2.7 px (its fit also sees the parallax
    of the camera's 12 mm of travel, which the rotation's flow leaves out); the bound is loose."""
    from fastev.priors.prior import compute_motion_prior, settings_from_config
    from fastev.priors.validation import error_summary, scored_pixels, window_errors
    from fastev.priors.windows import Windows

    convert(ECD, tmp_path / "scene", progress=False)
    sc = Scene.load(tmp_path / "scene")
    t, P = sc.trajectory.timestamps, sc.trajectory.poses
    w = Windows(np.array([4]), np.array([22]), t[[4]], t[[22]], 18, 0)
    prior = compute_motion_prior(sc.events, w, settings_from_config({"anchor_frames": 0}), progress=False)
    assert prior.valid.all() and prior.gain[0] > 1.5  # the fit sharpens the window's events

    def truth(i):
        m = scored_pixels(prior.density[i])
        return None if m is None else (rotation_displacement(sc.camera, P[w.start_frames[i]], P[w.end_frames[i]]), m)

    r = error_summary(*window_errors(prior, truth)[:2])
    assert r["windows"] == 1 and 9.0 < r["median_flow_px"] < 9.7
    assert np.isfinite(r["median_epe_px"]) and r["median_epe_px"] < 4.0


# ---------------------------------------------------------------------------------------------- bad input
def _write_ecd(folder, t: np.ndarray, gt_lines: list[str] | None = None) -> None:
    """An ECD folder as the dataset writes it: events.txt ``t x y p``, calib.txt, groundtruth.txt with its
    header comment (``gt_lines`` replace its pose lines)."""
    folder.mkdir()
    rng = np.random.default_rng(3)
    n = len(t)
    rows = np.stack([t, rng.integers(0, 240, n), rng.integers(0, 180, n), rng.integers(0, 2, n)], axis=1)
    np.savetxt(folder / "events.txt", rows, fmt=["%.9f", "%d", "%d", "%d"])
    (folder / "calib.txt").write_text(" ".join(f"{v}" for v in ECD_CALIB) + "\n")
    if gt_lines is None:
        times = np.linspace(t.min() - 0.01, t.max() + 0.01, 5)
        gt_lines = [f"{s:.9f} 4.45 1.52 1.43 0.48 -0.50 0.57 -0.43" for s in times]
    (folder / "groundtruth.txt").write_text("# timestamp px py pz qx qy qz qw\n" + "\n".join(gt_lines) + "\n")


def test_unsorted_events_are_refused_by_name_and_sorted_on_request(tmp_path, capsys):
    t = np.sort(np.random.default_rng(0).uniform(1.0, 1.1, 400))
    t[[100, 101]] = t[[101, 100]]  # two events out of order
    _write_ecd(tmp_path / "ecd", t)
    assert main(["convert", str(tmp_path / "ecd"), str(tmp_path / "scene"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'ecd' / 'events.txt'}: field t: expected timestamps sorted in time" in err
    read = [float(f"{v:.9f}") for v in t[[100, 101]]]  # as events.txt holds them
    assert f"fastev convert --sort); got t[101] = {read[1]!r} s < t[100] = {read[0]!r} s" in err
    assert not (tmp_path / "scene").exists()
    assert main(["convert", str(tmp_path / "ecd"), str(tmp_path / "scene"), "--quiet", "--sort"]) == 0
    sc = Scene.load(tmp_path / "scene")
    np.testing.assert_allclose(sc.events.t, np.sort(t), atol=1e-9)


@pytest.mark.parametrize(
    "bad, said",
    [
        ("1.05 4.45 1.52 1.43 0.48 -0.50 0.57x -0.43", "line 4: '0.57x' is not a number"),
        ("1.05 4.45 1.52 1.43 0.48 -0.50 0.57", "line 4: 7 numbers, not 8"),
    ],
)
def test_a_malformed_groundtruth_line_is_named_by_its_line(tmp_path, capsys, bad, said):
    t = np.sort(np.random.default_rng(0).uniform(1.0, 1.1, 400))
    lines = [f"{s:.9f} 4.45 1.52 1.43 0.48 -0.50 0.57 -0.43" for s in (0.98, 1.0, 1.12, 1.15)]
    lines[2] = bad  # the file's 4th line (after the header)
    _write_ecd(tmp_path / "ecd", t, lines)
    assert main(["convert", str(tmp_path / "ecd"), str(tmp_path / "scene"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"{tmp_path / 'ecd' / 'groundtruth.txt'}: field text: expected t px py pz qx qy qz qw" in err
    assert said in err and "Traceback" not in err and not (tmp_path / "scene").exists()
