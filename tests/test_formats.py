"""Dataset readers and writers, each on small files written here by hand (as the format specifies)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import NO_DATA
from conftest import SHARED_DATA as SHARED
from fastev.errors import InputError
from fastev.scene import EventStream, GroundTruth, PinholeCamera, Scene, SceneMeta, Trajectory, look_at
from fastev.scene.formats import (
    FORMATS,
    MissingDependencyError,
    ReadOptions,
    detect_format,
    eventnerf,
    read_recording,
    write_scene,
)
from fastev.scene.formats.base import polarity_mode, resolve_clock
from fastev.scene.formats.poses import read_intrinsics, read_poses
from fastev.scene.trajectory import rotation_to_quaternion

AEDAT = SHARED / "events" / "dvxplorer_sample.aedat4"
W, H = 20, 14


def _raw_events(n: int = 300, seed: int = 0, t1: float = 1.0):
    rng = np.random.default_rng(seed)
    return (rng.integers(0, W, n), rng.integers(0, H, n), np.sort(rng.uniform(0.0, t1, n)), rng.choice([-1, 1], n))


def _orbit(times: np.ndarray) -> np.ndarray:
    """[F, 4, 4] camera-to-world poses on a circle of radius 2 looking at the origin."""
    return np.stack([look_at([2 * np.cos(a), 2 * np.sin(a), 0.4], [0, 0, 0]) for a in 0.8 * times])


def _scene(gt: bool = True, width: int = W, height: int = H) -> Scene:
    rng = np.random.default_rng(1)
    n = 400
    ev = EventStream.from_arrays(
        rng.integers(0, width, n),
        rng.integers(0, height, n),
        np.sort(rng.uniform(0.1, 0.9, n)),
        rng.choice([-1, 1], n),
        width=width,
        height=height,
    )
    t = np.linspace(0.0, 1.0, 21)
    tr = Trajectory(t, _orbit(t))
    g = None
    if gt:
        vt = np.array([0.25, 0.5, 0.75])
        img = rng.integers(0, 256, (3, height, width, 3)).astype(np.float32) / 255.0
        g = GroundTruth(times=vt, poses=tr.interpolate(vt), intensity=img.astype(np.float32))
    cam = PinholeCamera(18.0, 18.5, (width - 1) / 2 + 0.3, (height - 1) / 2 - 0.2, width, height)
    return Scene(ev, cam, tr, SceneMeta(name="synthetic"), g)


def _err(fn, *args, **kw) -> InputError:
    with pytest.raises(InputError) as e:
        fn(*args, **kw)
    return e.value


# ---------------------------------------------------------------------------------------------- time units
def test_time_unit_rule():
    c = resolve_clock(np.array([0.0015, 0.25, 0.5]), "auto", "f")
    assert c.unit == "s" and c.origin == 0
    c = resolve_clock(np.array([1605537493718345, 1605537493718400], np.int64), "auto", "f")
    assert c.unit == "us" and c.origin == 1605537493718345
    np.testing.assert_allclose(c.seconds(np.array([1605537493718345, 1605537493718400])), [0.0, 55e-6], atol=1e-15)
    c = resolve_clock(np.array([10.0, 250.0, 4000.0]), "auto", "f")  # whole-number floats: microseconds
    assert c.unit == "us" and c.origin == 10
    c = resolve_clock(np.array([10, 20], np.int64), "ns", "f")
    np.testing.assert_allclose(c.seconds(np.array([10, 20])), [0.0, 1e-8])
    e = _err(resolve_clock, np.array([0.0, np.inf]), "auto", "file.npz")
    assert e.where == "file.npz" and e.field == "t"
    assert _err(ReadOptions, time_unit="minutes").field == "time_unit"
    assert _err(ReadOptions, width=5).field == "width/height"


def test_polarity_rule():
    assert polarity_mode(np.array([0, 1, 1]), "f") == "binary"
    assert polarity_mode(np.array([-1, 1]), "f") == "signed"
    assert polarity_mode(np.array([1, 1]), "f") == "signed"
    assert polarity_mode(np.array([True, False]), "f") == "binary"
    for bad in ([-1, 0, 1], [0, 2]):
        assert _err(polarity_mode, np.array(bad), "f.npz").field == "p"


# ---------------------------------------------------------------------------------------------- plain npz
def test_npz_read_write_and_errors(tmp_path):
    x, y, t, p = _raw_events()
    np.savez(tmp_path / "ev.npz", x=x, y=y, t=t, p=(p > 0).astype(np.uint8), width=W, height=H)
    assert detect_format(tmp_path / "ev.npz") == "npz"
    rec = read_recording(tmp_path / "ev.npz")
    np.testing.assert_array_equal(rec.events.p, p)
    np.testing.assert_array_equal(rec.events.t, t)
    assert (rec.events.width, rec.events.height) == (W, H) and rec.camera is None and rec.trajectory is None

    sc = _scene(gt=False)
    write_scene(sc, tmp_path / "out.npz", "npz")
    back = read_recording(tmp_path / "out.npz")
    np.testing.assert_array_equal(back.events.t, sc.events.t)
    np.testing.assert_array_equal(back.events.p, sc.events.p)
    with pytest.raises(FileExistsError):
        write_scene(sc, tmp_path / "out.npz", "npz")

    np.savez(tmp_path / "nosize.npz", x=x, y=y, t=t, p=p)
    assert _err(read_recording, tmp_path / "nosize.npz").field == "sensor size"
    assert len(read_recording(tmp_path / "nosize.npz", options=ReadOptions(width=W, height=H)).events) == len(t)
    np.savez(tmp_path / "small.npz", x=x, y=y, t=t, p=p, width=W - 5, height=H)
    e = _err(read_recording, tmp_path / "small.npz")
    assert e.where.endswith("small.npz") and e.field == "x"
    np.savez(tmp_path / "nop.npz", x=x, y=y, t=t, width=W, height=H)
    e = _err(read_recording, tmp_path / "nop.npz", "npz")
    assert e.field == "p" and "arrays" in e.got
    data = (tmp_path / "ev.npz").read_bytes()
    (tmp_path / "trunc.npz").write_bytes(data[:100])
    e = _err(read_recording, tmp_path / "trunc.npz", "npz")
    assert e.where.endswith("trunc.npz") and e.field == "file"
    np.savez(tmp_path / "unsorted.npz", x=x, y=y, t=t[::-1], p=p, width=W, height=H)
    assert _err(read_recording, tmp_path / "unsorted.npz").field == "t"
    rec = read_recording(tmp_path / "unsorted.npz", options=ReadOptions(sort=True))
    np.testing.assert_array_equal(rec.events.t, t)


# ---------------------------------------------------------------------------------------------- ECD text
def _write_ecd(d: Path, t, x, y, p, poses_t, poses, calib="200 201 9.5 6.5 -0.1 0.01 0.001 0.002 0.0") -> None:
    d.mkdir()
    with open(d / "events.txt", "w") as f:
        for row in zip(t, x, y, (p > 0).astype(int)):
            f.write("{:.9f} {:d} {:d} {:d}\n".format(*row))
    (d / "calib.txt").write_text(calib + "\n")
    q = rotation_to_quaternion(poses[:, :3, :3])
    with open(d / "groundtruth.txt", "w") as f:
        f.write("# timestamp px py pz qx qy qz qw\n")
        for s, P, qq in zip(poses_t, poses, q):
            f.write(" ".join(f"{v:.9f}" for v in (s, *P[:3, 3], *qq)) + "\n")
    (d / "images").mkdir()
    cv2.imwrite(str(d / "images" / "frame_00000000.png"), np.zeros((H, W), np.uint8))
    (d / "images.txt").write_text("0.000000000 images/frame_00000000.png\n")


def test_ecd_text(tmp_path):
    x, y, t, p = _raw_events()
    pt = np.linspace(0.0, 1.0, 11)
    _write_ecd(tmp_path / "ecd", t, x, y, p, pt, _orbit(pt))
    assert detect_format(tmp_path / "ecd") == "ecd"
    assert detect_format(tmp_path / "ecd" / "events.txt") == "ecd"
    rec = read_recording(tmp_path / "ecd")
    np.testing.assert_allclose(rec.events.t, t, atol=1e-9)
    np.testing.assert_array_equal(rec.events.p, p)
    assert (rec.events.width, rec.events.height) == (W, H)  # from the first image
    assert (rec.camera.fx, rec.camera.cy) == (200.0, 6.5)
    assert rec.camera.distortion == (-0.1, 0.01, 0.001, 0.002, 0.0)
    np.testing.assert_allclose(rec.trajectory.poses, _orbit(pt), atol=1e-7)
    np.testing.assert_allclose(rec.trajectory.timestamps, pt)

    sc = _scene(gt=False)
    write_scene(sc, tmp_path / "out", "ecd")
    back = read_recording(tmp_path / "out", options=ReadOptions(width=W, height=H))
    np.testing.assert_allclose(back.events.t, sc.events.t, atol=1e-9)
    np.testing.assert_allclose(back.trajectory.poses, sc.trajectory.poses, atol=1e-7)
    assert back.camera.fx == sc.camera.fx
    guessed = read_recording(tmp_path / "out")  # no images.txt there: DAVIS240C
    assert (guessed.events.width, guessed.events.height) == (240, 180) and "DAVIS240C" in guessed.extra["sensor_size"]
    assert "sensor_size" not in rec.extra and "sensor_size" not in back.extra
    wide = _scene(gt=False, width=300, height=H)
    write_scene(wide, tmp_path / "wide", "ecd")
    e = _err(read_recording, tmp_path / "wide")  # events beyond the DAVIS240C
    assert e.field == "sensor size" and "--width" in e.expected and e.got.startswith(f"x up to {wide.events.x.max()},")


def test_ecd_errors(tmp_path):
    x, y, t, p = _raw_events()
    pt = np.linspace(0.0, 1.0, 5)
    poses = _orbit(pt)
    _write_ecd(tmp_path / "a", t, x, y, p, pt, poses)
    with open(tmp_path / "a" / "events.txt", "a") as f:
        f.write("0.9 3 4\n")
    e = _err(read_recording, tmp_path / "a")
    assert e.where.endswith("events.txt") and e.field == "text"
    _write_ecd(tmp_path / "b", t, x, y, p, pt, poses)
    lines = (tmp_path / "b" / "groundtruth.txt").read_text().splitlines()
    lines[2] = lines[2].rsplit(" ", 4)[0] + " 0 0 0 0"  # a zero quaternion
    (tmp_path / "b" / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    e = _err(read_recording, tmp_path / "b")
    assert e.where.endswith("groundtruth.txt") and e.field == "orientation[1]"
    _write_ecd(tmp_path / "c", t, x, y, p, pt, poses, calib="-5 200 9 6")
    e = _err(read_recording, tmp_path / "c")
    assert e.where.endswith("calib.txt") and e.field == "intrinsics"


# ---------------------------------------------------------------------------------------------- PAEv3d h5
def test_paev3d_h5(tmp_path):
    h5py = pytest.importorskip("h5py")
    x, y, t, p = _raw_events()
    t_us = np.round(t * 1e6) + 1_000_000
    with h5py.File(tmp_path / "event.h5", "w") as f:
        f.create_dataset("events", data=np.stack([t_us, x, y, p > 0], 1).astype(np.float64))
    assert detect_format(tmp_path / "event.h5") == "paev3d"
    opts = ReadOptions(width=W, height=H)
    rec = read_recording(tmp_path / "event.h5", options=opts)
    np.testing.assert_allclose(rec.events.t, (t_us - t_us[0]) * 1e-6, atol=1e-12)
    assert rec.time_origin_s == pytest.approx(t_us[0] * 1e-6) and rec.extra["time_unit"] == "us"
    np.testing.assert_array_equal(rec.events.p, p)
    assert _err(read_recording, tmp_path / "event.h5").field == "sensor size"

    with h5py.File(tmp_path / "sec.h5", "w") as f:  # seconds, another dataset name
        f.create_dataset("data/ev", data=np.stack([t, x, y, p > 0], 1))
    rec = read_recording(tmp_path / "sec.h5", options=opts)
    np.testing.assert_allclose(rec.events.t, t)
    assert rec.extra["h5_dataset"] == "data/ev"
    rec = read_recording(tmp_path / "sec.h5", options=ReadOptions(width=W, height=H, time_unit="ms"))
    np.testing.assert_allclose(rec.events.t, t * 1e-3)

    with h5py.File(tmp_path / "two.h5", "w") as f:
        f.create_dataset("a", data=np.zeros((3, 4)))
        f.create_dataset("b", data=np.zeros((3, 4)))
    e = _err(read_recording, tmp_path / "two.h5", "paev3d", opts)
    assert e.field == "dataset" and "'a'" in e.got and "'b'" in e.got
    assert len(read_recording(tmp_path / "two.h5", "paev3d", ReadOptions(width=W, height=H, dataset="b")).events) == 3

    with h5py.File(tmp_path / "badp.h5", "w") as f:
        f.create_dataset("events", data=np.stack([t, x, y, np.full_like(t, 2)], 1))
    e = _err(read_recording, tmp_path / "badp.h5", options=opts)
    assert e.where.endswith("badp.h5:events") and e.field == "p"
    (tmp_path / "trunc.h5").write_bytes((tmp_path / "event.h5").read_bytes()[:500])
    e = _err(read_recording, tmp_path / "trunc.h5", "paev3d", opts)
    assert e.where.endswith("trunc.h5") and e.field == "file"

    sc = _scene(gt=False)
    write_scene(sc, tmp_path / "written.h5", "paev3d")
    back = read_recording(tmp_path / "written.h5", options=ReadOptions(width=W, height=H, time_unit="s"))
    np.testing.assert_array_equal(back.events.t, sc.events.t)
    np.testing.assert_array_equal(back.events.x, sc.events.x)


# ---------------------------------------------------------------------------------------------- DSEC h5
def _write_dsec(path: Path, t_us: np.ndarray, x, y, p, offset: int, **kw) -> None:
    import h5py

    with h5py.File(path, "w") as f:
        g = f.create_group("events")
        g.create_dataset("x", data=x.astype(np.uint16), **kw)
        g.create_dataset("y", data=y.astype(np.uint16), **kw)
        g.create_dataset("t", data=t_us.astype(np.uint32), **kw)
        g.create_dataset("p", data=(p > 0).astype(np.uint8), **kw)
        ms = np.searchsorted(t_us, np.arange(int(t_us[-1] // 1000) + 1) * 1000)
        f.create_dataset("ms_to_idx", data=ms.astype(np.uint64))
        f.create_dataset("t_offset", data=np.int64(offset))


def test_dsec_h5(tmp_path):
    pytest.importorskip("h5py")
    x, y, t, p = _raw_events()
    t_us = np.round(t * 1e6).astype(np.int64)
    _write_dsec(tmp_path / "events.h5", t_us, x, y, p, 47_000_000_123)
    assert detect_format(tmp_path / "events.h5") == "dsec"
    rec = read_recording(tmp_path / "events.h5", options=ReadOptions(width=W, height=H))
    np.testing.assert_allclose(rec.events.t, t_us * 1e-6)
    assert rec.time_origin_s == pytest.approx(47_000.000123)
    np.testing.assert_array_equal(rec.events.p, p)
    assert rec.extra["dsec_t_offset_us"] == 47_000_000_123


def test_dsec_default_sensor_and_errors(tmp_path):
    h5py = pytest.importorskip("h5py")
    x, y, t, p = _raw_events()
    t_us = np.round(t * 1e6).astype(np.int64)
    _write_dsec(tmp_path / "events.h5", t_us, x, y, p, 0)
    rec = read_recording(tmp_path / "events.h5")
    assert (rec.events.width, rec.events.height) == (640, 480)
    with h5py.File(tmp_path / "events.h5", "a") as f:
        ms = f["ms_to_idx"][()]
        ms[3] += 2
        f["ms_to_idx"][...] = ms
    e = _err(read_recording, tmp_path / "events.h5")
    assert e.where.endswith("events.h5") and e.field == "ms_to_idx"
    _write_dsec(tmp_path / "f.h5", t_us.astype(np.float64), x, y, p, 0)
    with h5py.File(tmp_path / "f.h5", "a") as f:
        del f["events/t"]
        f["events"].create_dataset("t", data=t)
    e = _err(read_recording, tmp_path / "f.h5")
    assert e.field == "events/t"


def test_dsec_blosc(tmp_path, monkeypatch):
    h5py = pytest.importorskip("h5py")
    hdf5plugin = pytest.importorskip("hdf5plugin")
    x, y, t, p = _raw_events()
    t_us = np.round(t * 1e6).astype(np.int64)
    _write_dsec(tmp_path / "blosc.h5", t_us, x, y, p, 5, **hdf5plugin.Blosc())
    rec = read_recording(tmp_path / "blosc.h5", options=ReadOptions(width=W, height=H))
    np.testing.assert_array_equal(rec.events.x, x)
    # as it would be without hdf5plugin: the filter is not available
    monkeypatch.setattr(h5py.h5z, "filter_avail", lambda fid: False)
    with pytest.raises(MissingDependencyError, match="hdf5plugin") as e:
        read_recording(tmp_path / "blosc.h5", options=ReadOptions(width=W, height=H))
    assert "Blosc" in str(e.value) and "blosc.h5" in str(e.value)


# ---------------------------------------------------------------------------------------------- Robust e-NeRF
def _write_robust(d: Path, bayer: str = "", model: str = "plumb_bob", dist=(0.01, -0.002, 0.0, 0.0)) -> tuple:
    d.mkdir()
    x, y, t, p = _raw_events()
    ts = (np.round(t * 1e9) + 7_000_000_000).astype(np.int64)
    np.savez(d / "raw_events.npz", position=np.stack([x, y], 1).astype(np.uint16), timestamp=ts, polarity=p > 0)
    pt = np.linspace(0.0, 1.0, 9)
    P = _orbit(pt)
    np.savez(
        d / "camera_poses.npz",
        T_wc_position=P[:, :3, 3].astype(np.float32),
        T_wc_orientation=rotation_to_quaternion(P[:, :3, :3]).astype(np.float32),
        T_wc_timestamp=(np.round(pt * 1e9) + 7_000_000_000).astype(np.int64),
    )
    K = np.array([[30.0, 0, 9.5], [0, 31.0, 6.5], [0, 0, 1]], np.float32)
    np.savez(
        d / "camera_calibration.npz",
        intrinsics=K,
        distortion_params=np.array(dist, np.float32),
        distortion_model=np.array(model),
        img_height=np.array(H, np.uint16),
        img_width=np.array(W, np.uint16),
        pos_contrast_threshold=np.array(0.25, np.float32),
        neg_contrast_threshold=np.array(0.35, np.float32),
        refractory_period=np.array(0),
        bayer_pattern=np.array(bayer),
    )
    return ts, P


def test_robust_enerf(tmp_path):
    ts, P = _write_robust(tmp_path / "r", bayer="RGGB")
    assert detect_format(tmp_path / "r") == "robust_enerf"
    rec = read_recording(tmp_path / "r" / "raw_events.npz")
    np.testing.assert_allclose(rec.events.t, (ts - ts[0]) * 1e-9, atol=1e-12)
    assert rec.time_origin_s == pytest.approx(ts[0] * 1e-9)
    np.testing.assert_allclose(rec.trajectory.timestamps, np.linspace(0, 1, 9) + 7.0 - ts[0] * 1e-9, atol=1e-9)
    np.testing.assert_allclose(rec.trajectory.poses, P, atol=1e-6)
    assert rec.camera.fx == 30.0 and rec.camera.distortion[:2] == pytest.approx((0.01, -0.002))
    assert rec.contrast_threshold == pytest.approx(0.3) and rec.color == "bayer_rggb"
    assert rec.extra["pos_contrast_threshold"] == pytest.approx(0.25)


def test_robust_enerf_errors(tmp_path):
    _write_robust(tmp_path / "fish", model="equidistant")
    e = _err(read_recording, tmp_path / "fish")
    assert e.where.endswith("camera_calibration.npz") and e.field == "distortion_model"
    _write_robust(tmp_path / "keys")
    z = dict(np.load(tmp_path / "keys" / "raw_events.npz"))
    np.savez(tmp_path / "keys" / "raw_events.npz", xy=z["position"], timestamp=z["timestamp"], polarity=z["polarity"])
    e = _err(read_recording, tmp_path / "keys")
    assert e.where.endswith("raw_events.npz") and e.field == "position" and "'xy'" in e.got
    _write_robust(tmp_path / "pose")
    z = dict(np.load(tmp_path / "pose" / "camera_poses.npz"))
    z["T_wc_orientation"][4] *= 3
    np.savez(tmp_path / "pose" / "camera_poses.npz", **z)
    e = _err(read_recording, tmp_path / "pose")
    assert e.where.endswith("camera_poses.npz") and e.field == "orientation[4]"


# ---------------------------------------------------------------------------------------------- pose / intrinsics files
def test_pose_and_intrinsics_files(tmp_path):
    pt = np.linspace(0.0, 2.0, 7)
    P = _orbit(pt)
    q = rotation_to_quaternion(P[:, :3, :3])
    np.savetxt(tmp_path / "poses.txt", np.concatenate([pt[:, None] + 100.0, P[:, :3, 3], q], 1), fmt="%.12f")
    tr = read_poses(tmp_path / "poses.txt", time_origin_s=100.0)
    np.testing.assert_allclose(tr.timestamps, pt, atol=1e-9)
    np.testing.assert_allclose(tr.poses, P, atol=1e-9)
    np.savez(tmp_path / "traj.npz", timestamps=pt, poses=P)
    np.testing.assert_allclose(read_poses(tmp_path / "traj.npz").poses, P)
    np.savez(tmp_path / "other.npz", t=pt)
    e = _err(read_poses, tmp_path / "other.npz")
    assert e.where.endswith("other.npz") and "'t'" in e.got
    (tmp_path / "short.txt").write_text("0 1 2 3 0 0 0\n")
    e = _err(read_poses, tmp_path / "short.txt")
    assert e.where.endswith("short.txt") and e.field == "columns"

    (tmp_path / "calib.txt").write_text("100 101 9.5 6.5\n")
    cam = read_intrinsics(tmp_path / "calib.txt", W, H)
    assert (cam.fx, cam.fy, cam.cx, cam.cy, cam.width) == (100, 101, 9.5, 6.5, W)
    (tmp_path / "K.txt").write_text("100 0 9.5\n0 101 6.5\n0 0 1\n")
    assert read_intrinsics(tmp_path / "K.txt", W, H).K.tolist() == cam.K.tolist()
    (tmp_path / "en.txt").write_text("100 0 10 0\n0 101 7 0\n0 0 1 0\n0 0 0 1\n")
    assert read_intrinsics(tmp_path / "en.txt", W, H).K.tolist() == cam.K.tolist()  # pixel centres -0.5
    np.savez(tmp_path / "cal.npz", K=cam.K, distortion_params=np.array([0.1, 0.0, 0.0, 0.0]))
    assert read_intrinsics(tmp_path / "cal.npz", W, H).distortion == (0.1, 0, 0, 0, 0)
    (tmp_path / "bad.txt").write_text("1 2\n3 4\n")
    e = _err(read_intrinsics, tmp_path / "bad.txt", W, H)
    assert e.where.endswith("bad.txt") and e.field == "intrinsics"


# ---------------------------------------------------------------------------------------------- EventNeRF
def _write_eventnerf(
    root: Path, x, y, t, p, poses, K_rows: np.ndarray, chunks: int = 1, gt_images=None, gt_poses=None
) -> None:
    split = root / "train"
    for sub in ("intrinsics", "pose", "events", "rgb"):
        (split / sub).mkdir(parents=True)
    for i, P in enumerate(poses):
        np.savetxt(split / "pose" / f"r_{i:05d}.txt", P)
        np.savetxt(split / "intrinsics" / f"r_{i:05d}.txt", K_rows)
        cv2.imwrite(str(split / "rgb" / f"r_{i:05d}.png"), np.zeros((H, W, 3), np.uint8))
    for k, idx in enumerate(np.array_split(np.arange(len(t)), chunks)):
        np.savez(split / "events" / f"chunk_{k:04d}.npz", x=x[idx], y=y[idx], t=t[idx], p=p[idx])
    if gt_images is not None:
        test = root / "test"
        for sub in ("intrinsics", "pose", "rgb"):
            (test / sub).mkdir(parents=True)
        for i, (P, img) in enumerate(zip(gt_poses, gt_images)):
            np.savetxt(test / "pose" / f"{i:03d}.txt", P)
            np.savetxt(test / "intrinsics" / f"{i:03d}.txt", K_rows)
            cv2.imwrite(str(test / "rgb" / f"{i:03d}.png"), img[..., ::-1])


def test_eventnerf_read(tmp_path):
    x, y, t, p = _raw_events(t1=0.9)
    t[-1] = 1.0  # pose i of F at i / (F - 1) * max(t)
    F = 6
    poses = _orbit(np.linspace(0, 1, F))
    K = np.array([[18.0, 0, 10.0, 0], [0, 18.5, 7.0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    rng = np.random.default_rng(5)
    imgs = rng.integers(0, 256, (2, H, W, 3)).astype(np.uint8)
    _write_eventnerf(tmp_path / "lego", x, y, t, p, poses, K, chunks=3, gt_images=imgs, gt_poses=poses[[1, 3]])
    assert detect_format(tmp_path / "lego") == "eventnerf"
    assert detect_format(tmp_path / "lego" / "train") == "eventnerf"
    rec = read_recording(tmp_path / "lego")
    assert (rec.events.width, rec.events.height) == (W, H)  # from the rgb images
    np.testing.assert_array_equal(rec.events.t, t)
    np.testing.assert_array_equal(rec.events.x, x)
    assert (rec.camera.cx, rec.camera.cy) == (9.5, 6.5) and rec.camera.fx == 18.0 and not rec.camera.distorted
    np.testing.assert_allclose(rec.trajectory.timestamps, np.linspace(0, 1, F))
    np.testing.assert_allclose(rec.trajectory.poses, poses)
    assert rec.gt is not None and len(rec.gt) == 2 and rec.extra["eventnerf_gt_split"] == "test"
    np.testing.assert_allclose(rec.gt.intensity, imgs / 255.0, atol=1e-6)  # display values, as EventNeRF's metric
    np.testing.assert_allclose(rec.gt.poses, poses[[1, 3]])
    assert rec.name == "lego"


def test_eventnerf_read_errors(tmp_path):
    x, y, t, p = _raw_events()
    poses = _orbit(np.linspace(0, 1, 4))
    K = np.array([[18.0, 0, 10.0, 0], [0, 18.5, 7.0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    _write_eventnerf(tmp_path / "a", x, y, t, p, poses, K)
    bad = poses[2].copy()
    bad[:3, :3] *= 1.2
    np.savetxt(tmp_path / "a" / "train" / "pose" / "r_00002.txt", bad)
    e = _err(read_recording, tmp_path / "a")
    assert e.where.endswith("r_00002.txt") and e.field == "poses[0]"
    _write_eventnerf(tmp_path / "b", x, y, t, p, poses, K)
    K2 = K.copy()
    K2[0, 0] = 20
    np.savetxt(tmp_path / "b" / "train" / "intrinsics" / "r_00003.txt", K2)
    e = _err(read_recording, tmp_path / "b")
    assert e.where.endswith("r_00003.txt") and e.field == "intrinsics"
    _write_eventnerf(tmp_path / "c", x, y, t, p, poses, K)
    np.savez(tmp_path / "c" / "train" / "events" / "chunk_0000.npz", x=x, y=y, t=t)
    e = _err(read_recording, tmp_path / "c")
    assert e.where.endswith("chunk_0000.npz") and e.field == "p"
    _write_eventnerf(tmp_path / "d", x, y, t, p, poses, K)
    np.savez(tmp_path / "d" / "train" / "events" / "chunk_0000.npz", x=x + W, y=y, t=t, p=p)
    e = _err(read_recording, tmp_path / "d")
    assert e.where.endswith("chunk_0000.npz") and e.field == "x"


def test_eventnerf_distortion_mapping():
    k1, k2 = -0.25, 0.08
    rows = np.zeros((5, 4))
    rows[:4] = [[200.0, 0, 173.0, 0], [0, 201.0, 130.0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    rows[4, :2] = k1, k2
    cam = eventnerf.parse_intrinsics(rows, 346, 260, "k.txt")
    # EventNeRF's ray through pixel (u, v): x_d = (u + 0.5 - cx) / fx, divided by 1 + k1 r^2 + k2 r^4
    v, u = (a.ravel().astype(np.float64) for a in np.mgrid[0:260:13, 0:346:17])
    xd, yd = (u + 0.5 - rows[0, 2]) / rows[0, 0], (v + 0.5 - rows[1, 2]) / rows[1, 1]
    s = 1 + k1 * (xd**2 + yd**2) + k2 * (xd**2 + yd**2) ** 2
    xu, yu = cam.undistort_points(u, v, iterations=100)
    # a strong distortion over a wide field (corner radius 1.08): the fit stays within a third of a pixel
    assert np.abs((xu - xd / s) * cam.fx).max() < 0.3 and np.abs((yu - yd / s) * cam.fy).max() < 0.3
    back, err = eventnerf.intrinsics_rows(cam)
    assert err < 0.3
    np.testing.assert_allclose(back[:4], rows[:4])
    np.testing.assert_allclose(back[4, :2], [k1, k2], rtol=0.01)


def test_eventnerf_write_and_read_back(tmp_path):
    sc = _scene(gt=True)
    with pytest.warns(UserWarning, match="346 x 260"):
        report = write_scene(sc, tmp_path / "en", "eventnerf", n_poses=11)
    assert report["poses"] == 11 and report["gt_views"] == 3
    root = tmp_path / "en"
    assert sorted(p.name for p in root.iterdir()) == ["test", "train", "validation"]
    for split, n in (("train", 11), ("validation", 3), ("test", 3)):
        for sub in ("pose", "intrinsics", "rgb"):
            assert len(list((root / split / sub).iterdir())) == n, (split, sub)
        assert [f.name for f in (root / split / "events").iterdir()] == ["events.npz"]
    K = np.loadtxt(root / "train" / "intrinsics" / "000000.txt")
    assert K.shape == (5, 4) and K[0, 2] == pytest.approx(sc.camera.cx + 0.5) and K[4, 0] == 0
    ev = np.load(root / "train" / "events" / "events.npz")
    assert ev["t"][0] == 0.0 and ev["t"][-1] == pytest.approx(sc.events.duration)
    np.testing.assert_allclose(
        np.loadtxt(root / "train" / "pose" / "000010.txt"),
        sc.trajectory.interpolate(np.array([sc.events.t_end]))[0],
        atol=1e-12,
    )
    img = cv2.imread(str(root / "test" / "rgb" / "000001.png"), cv2.IMREAD_UNCHANGED)
    assert img.shape == (H, W, 3)

    rec = read_recording(root)
    np.testing.assert_allclose(rec.events.t, sc.events.t - sc.events.t_start, atol=1e-12)
    np.testing.assert_array_equal(rec.events.p, sc.events.p)
    assert rec.camera.K.tolist() == sc.camera.K.tolist()
    times = np.linspace(sc.events.t_start, sc.events.t_end, 11)
    np.testing.assert_allclose(rec.trajectory.poses, sc.trajectory.interpolate(times), atol=1e-12)
    np.testing.assert_allclose(rec.gt.intensity, sc.gt.intensity, atol=1e-6)  # 8-bit PNGs round-trip exactly
    np.testing.assert_allclose(rec.gt.poses, sc.gt.poses, atol=1e-12)


def test_eventnerf_write_without_gt_and_refusals(tmp_path):
    sc = _scene(gt=False, width=346, height=260)
    write_scene(sc, tmp_path / "en", "eventnerf", n_poses=31)  # 346 x 260: no warning
    assert sorted(p.name for p in (tmp_path / "en").iterdir()) == ["train", "validation"]
    assert len(list((tmp_path / "en" / "validation" / "pose").iterdir())) == eventnerf.VALIDATION_VIEWS_WITHOUT_GT
    back = read_recording(tmp_path / "en")
    assert back.gt is None and len(back.trajectory) == 31  # black stand-in frames are no ground truth
    with pytest.raises(FileExistsError):
        write_scene(sc, tmp_path / "en", "eventnerf")
    only = Scene(sc.events, sc.camera, None, SceneMeta())
    e = _err(write_scene, only, tmp_path / "x", "eventnerf")
    assert e.field == "trajectory"
    assert not (tmp_path / "x").exists()
    tangential = PinholeCamera(300.0, 300.0, 172.5, 129.5, 346, 260, (0.0, 0.0, 0.02, 0.02, 0.0))
    e = _err(write_scene, Scene(sc.events, tangential, sc.trajectory, SceneMeta()), tmp_path / "y", "eventnerf")
    assert e.field == "distortion"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["en"]  # nothing half-written


# ---------------------------------------------------------------------------------------------- fastev scene
def test_fastev_scene_reader(tmp_path):
    sc = _scene(gt=True)
    sc.meta.extra["time_origin_s"] = 12.5
    sc.save(tmp_path / "s")
    assert detect_format(tmp_path / "s") == "fastev"
    rec = read_recording(tmp_path / "s")
    assert rec.time_origin_s == 12.5 and rec.aabb == sc.meta.aabb and len(rec.gt) == 3
    np.testing.assert_array_equal(rec.trajectory.poses, sc.trajectory.poses)


# ---------------------------------------------------------------------------------------------- aedat4
def test_aedat4_sample_recording():
    if not AEDAT.is_file():
        pytest.skip(f"{AEDAT.name} {NO_DATA}")
    pytest.importorskip("dv_processing")
    assert detect_format(AEDAT) == "aedat4"
    rec = read_recording(AEDAT)
    ev = rec.events
    assert len(ev) == 111_954 and (ev.width, ev.height) == (320, 240)
    assert ev.t_start == 0.0 and 0.58 < ev.duration < 0.60
    assert rec.time_origin_s == pytest.approx(1605537493.718345)
    assert 0.4 < ev.polarity_balance() < 0.6
    assert rec.camera is None and rec.trajectory is None


def _write_aedat4(path, width, height, t_us, x, y, on, packets=1):
    """A tiny events-only aedat4 recording written with dv-processing (the reader's own library), in
    ``packets`` packets."""
    dv = pytest.importorskip("dv_processing")
    writer = dv.io.MonoCameraWriter(
        str(path), dv.io.MonoCameraWriter.EventOnlyConfig("DVXplorer_test", (width, height))
    )
    for part in np.array_split(np.arange(len(t_us)), packets):
        store = dv.EventStore()
        for i in part.tolist():
            store.push_back(int(t_us[i]), int(x[i]), int(y[i]), bool(on[i]))
        writer.writeEvents(store)
    del writer  # closes the file


def test_aedat4_written_recording_reads_back(tmp_path):
    """The decode path on CI too (the real recording lives in ../shared): every event's x, y,
    polarity and time in seconds from the first event, the sensor size and the Unix-epoch origin."""
    g = np.random.default_rng(0)
    n = 500
    t_us = 1_605_537_493_000_000 + np.cumsum(g.integers(0, 300, n))
    x, y, on = g.integers(0, 40, n), g.integers(0, 30, n), g.random(n) < 0.5
    path = tmp_path / "syn.aedat4"
    _write_aedat4(path, 40, 30, t_us, x, y, on)
    assert detect_format(path) == "aedat4"
    rec = read_recording(path)
    ev = rec.events
    assert (ev.width, ev.height) == (40, 30) and len(ev) == n
    np.testing.assert_array_equal(ev.x, x)
    np.testing.assert_array_equal(ev.y, y)
    np.testing.assert_array_equal(ev.p, np.where(on, 1, -1))
    np.testing.assert_allclose(ev.t, (t_us - t_us[0]) * 1e-6, atol=1e-9)
    assert rec.time_origin_s == pytest.approx(t_us[0] * 1e-6)
    assert rec.extra["camera_model"] == "DVXplorer_test"
    (tmp_path / "trunc.aedat4").write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    e = _err(read_recording, tmp_path / "trunc.aedat4")
    assert e.where.endswith("trunc.aedat4") and e.field == "file"


def test_aedat4_corrupt_packet_is_reported_not_hung(tmp_path, monkeypatch):
    """dv-processing loops for ever on this corruption (bytes flipped mid-file): the decoder runs in a
    child process, stopped once it sends nothing for STALL_S seconds, and the file is named as corrupt."""
    from fastev.scene.formats import aedat4

    g = np.random.default_rng(1)
    n = 20_000
    t_us = 1_600_000_000_000_000 + np.cumsum(g.integers(1, 20, n))
    path = tmp_path / "rec.aedat4"
    _write_aedat4(path, 40, 30, t_us, g.integers(0, 40, n), g.integers(0, 30, n), g.random(n) < 0.5, packets=40)
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 2000] = bytes(b ^ 0x5A for b in data[mid : mid + 2000])
    path.write_bytes(bytes(data))
    monkeypatch.setattr(aedat4, "STALL_S", 2.0)
    e = _err(read_recording, path)
    assert e.where.endswith("rec.aedat4") and e.field == "file" and "no progress for 2 s" in e.got
    # a recording cut inside its header names the reason, not the last line of a native stack trace
    (tmp_path / "head.aedat4").write_bytes(b"#!AER-DV4\r\n")
    e = _err(read_recording, tmp_path / "head.aedat4")
    assert "End-Of-File" in e.got and "Stacktrace" not in e.got and "_start" not in e.got


def test_aedat4_corrupt(tmp_path):
    pytest.importorskip("dv_processing")
    (tmp_path / "bad.aedat4").write_bytes(b"#!AER-DV4\r\n" + b"\x00" * 40)
    e = _err(read_recording, tmp_path / "bad.aedat4")
    assert e.where.endswith("bad.aedat4") and e.field == "file"
    if AEDAT.is_file():
        (tmp_path / "trunc.aedat4").write_bytes(AEDAT.read_bytes()[:300_000])
        e = _err(read_recording, tmp_path / "trunc.aedat4")
        assert e.where.endswith("trunc.aedat4") and e.field == "file"


def test_aedat4_without_dv_processing(tmp_path, monkeypatch):
    import importlib

    real = importlib.import_module

    def fake(name, *a, **kw):
        if name == "dv_processing":
            raise ModuleNotFoundError(name)
        return real(name, *a, **kw)

    monkeypatch.setattr(importlib, "import_module", fake)
    (tmp_path / "x.aedat4").write_bytes(b"")
    with pytest.raises(MissingDependencyError, match="dv-processing"):
        read_recording(tmp_path / "x.aedat4")


# ---------------------------------------------------------------------------------------------- detection
def test_detection_and_registry(tmp_path):
    assert set(FORMATS) == {
        "fastev",
        "eventnerf",
        "robust_enerf",
        "ecd",
        "dsec",
        "paev3d",
        "aedat4",
        "prophesee",
        "npz",
    }
    (tmp_path / "notes.txt").write_text("hello\n")
    e = _err(detect_format, tmp_path / "notes.txt")
    assert e.field == "format" and "--format" in e.expected
    e = _err(detect_format, tmp_path / "missing")
    assert e.field == "path"
    assert _err(read_recording, tmp_path / "notes.txt", "nonsense").field == "format"
    assert _err(write_scene, _scene(), tmp_path / "o", "dsec").field == "to"
