"""Data made elsewhere, end to end: each test writes a small recording the way another tool writes it,
with its own numpy code (never through fastev's writers), then runs the user's command lines
`fastev convert` -> `fastev train` -> `fastev eval` -> `fastev render` on it.

The recordings' content (events, poses, images) is a tiny simulated scene; only the files are
written here, in EventNeRF's layout (1001 poses; t in seconds, microseconds or frame units; p in
{-1, +1} or {0, 1}; a distortion row; zero-byte placeholder images), Event Camera Dataset text,
a plain npz, PAEv3d's event.h5, DSEC's h5 and Robust e-NeRF's npz trio, with pose and intrinsics files as
users write them.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import TINY_TRAIN
from fastev.cli import main
from fastev.scene import Scene

F = 1001  # EventNeRF's pose count
# the tiny CPU settings, with a prior that fits fast on 1000 windows of a 32 x 24 sensor
TRAIN = [o for o in TINY_TRAIN if not o.startswith(("eval.", "render."))]
EVAL = ["eval.max_views=1"]
RENDER = ["render.views=2", "render.video=false"]


@pytest.fixture(scope="module")
def content(tiny_scene):
    """The tiny scene as plain arrays: events re-based to start at 0 s, 1001 poses evenly spaced from
    the first to the last event (EventNeRF's rule), and the ground-truth views."""
    s = Scene.load(tiny_scene)
    ev = s.events
    t = ev.t - ev.t_start
    pose_times = np.array([i / (F - 1) * t[-1] for i in range(F)])
    poses = s.trajectory.interpolate(ev.t_start + pose_times)
    gt_poses = s.gt.poses
    gt_times = s.gt.times - ev.t_start
    keep = (gt_times >= 0) & (gt_times <= t[-1])
    cam = s.camera
    return {
        "x": ev.x.astype(np.int16),
        "y": ev.y.astype(np.int16),
        "t": t,
        "p": ev.p.astype(np.int8),
        "width": ev.width,
        "height": ev.height,
        "poses": poses,
        "pose_times": pose_times,
        "gt_poses": gt_poses[keep],
        "gt_times": gt_times[keep],
        "gt_images": s.gt.intensity[keep],
        "fx": cam.fx,
        "fy": cam.fy,
        "cx": cam.cx,
        "cy": cam.cy,
    }


def _run(*argv: str) -> int:
    return main([str(a) for a in argv])


def _pipeline(src: Path, tmp: Path, convert_args: tuple[str, ...] = (), evaluates: bool = True) -> dict:
    """convert -> train -> eval -> render through the command line; returns what it found."""
    scene, run = tmp / "scene", tmp / "run"
    assert _run("convert", src, scene, *convert_args) == 0
    assert _run("train", scene, "--out", run, *TRAIN) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["steps"] == 2 and math.isfinite(summary["last"]["total"])
    assert "grad" in summary["last"] and "geo" in summary["last"]  # the priors were computed and used
    rc = _run("eval", run, *EVAL)
    if evaluates:
        assert rc == 0
        metrics = json.loads((run / "eval" / "metrics.json").read_text())
        assert math.isfinite(metrics["eventnerf"]["psnr_db"])
    else:
        assert rc != 0 and not (run / "eval" / "metrics.json").exists()
    assert _run("render", run, *RENDER) == 0
    images = sorted((run / "render").glob("view_*.png")) or sorted((run / "render").rglob("*.png"))
    assert images
    return {"scene": Scene.load(scene), "summary": summary}


# ------------------------------------------------------------------------------------------- EventNeRF
def _write_eventnerf(
    root: Path,
    c: dict,
    *,
    t_raw: np.ndarray,
    p: np.ndarray,
    k12: tuple[float, float] | None,
    train_images: str,
    val_images: str,
) -> None:
    """EventNeRF's <scene>/<split>/{intrinsics,pose,events,rgb} as its datasets hold them.

    train_images / val_images: "png" (gamma-encoded 8-bit RGB frames), "empty" (zero-byte placeholders,
    as datasets without frames hold) or "none" (no validation split)."""
    K = np.eye(4)
    K[0, 0], K[1, 1] = c["fx"], c["fy"]
    K[0, 2], K[1, 2] = c["cx"] + 0.5, c["cy"] + 0.5  # EventNeRF's rays pass through pixel centres (u + 0.5)
    rows = K if k12 is None else np.vstack([K, [k12[0], k12[1], 0.0, 0.0]])
    splits = {"train": (c["poses"], train_images, None)}
    if val_images != "none":
        splits["validation"] = (c["gt_poses"], val_images, c["gt_images"])
    for split, (poses, kind, images) in splits.items():
        d = root / split
        for sub in ("intrinsics", "pose", "events", "rgb"):
            (d / sub).mkdir(parents=True)
        for i, P in enumerate(poses):
            np.savetxt(d / "intrinsics" / f"{i:06d}.txt", rows)
            np.savetxt(d / "pose" / f"{i:06d}.txt", P)
            f = d / "rgb" / f"{i:06d}.png"
            if kind == "empty":
                f.write_bytes(b"")
            else:
                im = images[i] if images is not None else np.zeros((c["height"], c["width"]))
                im8 = np.round(np.clip(im, 0, 1) * 255).astype(np.uint8)  # display values, as EventNeRF's PNGs
                cv2.imwrite(str(f), np.repeat(im8[..., None], 3, -1))
        np.savez(d / "events" / "events.npz", x=c["x"], y=c["y"], t=t_raw, p=p)


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["seconds_signed", "microseconds_binary_distorted", "frames_placeholders"])
def test_eventnerf_layout(content, tmp_path, variant):
    c = content
    src = tmp_path / "eventnerf_scene"
    convert_args: tuple[str, ...] = ("--format", "eventnerf")
    if variant == "seconds_signed":
        _write_eventnerf(src, c, t_raw=c["t"], p=c["p"], k12=None, train_images="png", val_images="png")
    elif variant == "microseconds_binary_distorted":
        t_us = np.round(c["t"] * 1e6).astype(np.int64)
        _write_eventnerf(
            src,
            c,
            t_raw=t_us,
            p=(c["p"] > 0).astype(np.uint8),
            k12=(-0.05, 0.01),
            train_images="empty",
            val_images="png",
        )
    else:  # frame units, the last event just before the last pose; no frames at all
        t_frames = (c["t"] / c["t"][-1] * (F - 1) * (1 - 1e-7)).astype(np.float32)
        _write_eventnerf(src, c, t_raw=t_frames, p=c["p"], k12=None, train_images="empty", val_images="empty")
        convert_args += ("--width", str(c["width"]), "--height", str(c["height"]))
    found = _pipeline(src, tmp_path, convert_args, evaluates=variant != "frames_placeholders")
    scene = found["scene"]
    assert len(scene.events) == len(c["t"]) and len(scene.trajectory) == F
    assert (scene.camera.width, scene.camera.height) == (c["width"], c["height"])
    assert scene.camera.cx == pytest.approx(c["cx"]) and scene.camera.fx == pytest.approx(c["fx"])
    assert set(np.unique(scene.events.p)) <= {-1, 1}
    np.testing.assert_array_equal(scene.events.p > 0, c["p"] > 0)
    if variant == "microseconds_binary_distorted":
        assert scene.camera.distorted and scene.meta.extra["time_unit"] == "us"
        assert scene.events.duration == pytest.approx(c["t"][-1], abs=1e-6)
    if variant == "seconds_signed":
        assert scene.gt is not None and len(scene.gt) == len(c["gt_poses"])
        np.testing.assert_allclose(scene.trajectory.timestamps[-1], scene.events.t_end, rtol=0, atol=1e-12)
    if variant == "frames_placeholders":
        assert scene.gt is None


# ------------------------------------------------------------------------------------------- pose files
def _write_tum_poses(path: Path, times: np.ndarray, poses: np.ndarray) -> None:
    """`t px py pz qx qy qz qw` per line (the TUM / ECD ground-truth layout), quaternions by scipy."""
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat()  # x y z w
    rows = np.column_stack([times, poses[:, :3, 3], q])
    np.savetxt(path, rows, fmt="%.9f", header="timestamp tx ty tz qx qy qz qw")


def _posed_args(tmp: Path, c: dict, intrinsics: str, sensor: bool = True) -> tuple:
    """convert's options for a recording without poses or intrinsics: the files written beside it."""
    size = ("--width", str(c["width"]), "--height", str(c["height"])) if sensor else ()
    return ("--poses", tmp / "poses.txt", "--intrinsics", tmp / intrinsics, *size)


def _calib_line(c: dict) -> str:
    return f"{c['fx']} {c['fy']} {c['cx']} {c['cy']} 0 0 0 0 0\n"


@pytest.mark.slow
def test_event_camera_dataset_text(content, tmp_path):
    c = content
    src = tmp_path / "ecd"
    src.mkdir()
    with open(src / "events.txt", "w") as f:  # t x y p, p in {0, 1}, seconds with 9 decimals
        for t, x, y, p in zip(c["t"] + 1403636579.0, c["x"], c["y"], c["p"]):
            f.write(f"{t:.9f} {x} {y} {int(p > 0)}\n")
    (src / "calib.txt").write_text(_calib_line(c))
    _write_tum_poses(src / "groundtruth.txt", c["pose_times"] + 1403636579.0, c["poses"])
    found = _pipeline(src, tmp_path, ("--width", str(c["width"]), "--height", str(c["height"])), evaluates=False)
    scene = found["scene"]
    assert len(scene.events) == len(c["t"]) and len(scene.trajectory) == F
    assert scene.events.duration == pytest.approx(c["t"][-1], abs=2e-6)


@pytest.mark.slow
def test_plain_npz_with_pose_and_intrinsics_files(content, tmp_path):
    c = content
    src = tmp_path / "rec.npz"
    t_us = np.round(c["t"] * 1e6).astype(np.int64) + 1_000_000  # a microsecond clock that starts at 1 s
    np.savez(src, x=c["x"], y=c["y"], t=t_us, p=(c["p"] > 0).astype(np.uint8), width=c["width"], height=c["height"])
    _write_tum_poses(tmp_path / "poses.txt", c["pose_times"] + 1.0, c["poses"])
    (tmp_path / "calib.txt").write_text(_calib_line(c))
    found = _pipeline(src, tmp_path, _posed_args(tmp_path, c, "calib.txt", sensor=False), evaluates=False)
    assert len(found["scene"].events) == len(c["t"]) and found["scene"].camera.fx == pytest.approx(c["fx"])


@pytest.mark.slow
def test_paev3d_h5(content, tmp_path):
    h5py = pytest.importorskip("h5py")
    c = content
    src = tmp_path / "event.h5"
    with h5py.File(src, "w") as f:  # N x 4 [t, x, y, p], p in {0, 1}, t in seconds
        f.create_dataset("events", data=np.column_stack([c["t"], c["x"], c["y"], c["p"] > 0]).astype(np.float64))
    _write_tum_poses(tmp_path / "poses.txt", c["pose_times"], c["poses"])
    (tmp_path / "K.txt").write_text(f"{c['fx']} 0 {c['cx']}\n0 {c['fy']} {c['cy']}\n0 0 1\n")
    found = _pipeline(src, tmp_path, _posed_args(tmp_path, c, "K.txt"), evaluates=False)
    assert len(found["scene"].events) == len(c["t"])


@pytest.mark.slow
def test_dsec_h5(content, tmp_path):
    h5py = pytest.importorskip("h5py")
    c = content
    src = tmp_path / "events.h5"
    t_us = np.round(c["t"] * 1e6).astype(np.int64)
    offset = 57_000_000
    with h5py.File(src, "w") as f:  # DSEC: events/{x,y,t,p}, t in us since t_offset, ms_to_idx
        g = f.create_group("events")
        g.create_dataset("x", data=c["x"].astype(np.uint16))
        g.create_dataset("y", data=c["y"].astype(np.uint16))
        g.create_dataset("t", data=t_us.astype(np.uint32))
        g.create_dataset("p", data=(c["p"] > 0).astype(np.uint8))
        f.create_dataset(
            "ms_to_idx",
            data=np.searchsorted(t_us, np.arange(int(t_us[-1] // 1000) + 1) * 1000, side="left").astype(np.uint64),
        )
        f.create_dataset("t_offset", data=np.int64(offset))
    _write_tum_poses(tmp_path / "poses.txt", c["pose_times"] + offset * 1e-6, c["poses"])
    (tmp_path / "calib.txt").write_text(_calib_line(c))
    found = _pipeline(src, tmp_path, _posed_args(tmp_path, c, "calib.txt"), evaluates=False)
    assert len(found["scene"].events) == len(c["t"])


@pytest.mark.slow
def test_robust_enerf_npz_trio(content, tmp_path):
    """Robust e-NeRF's preprocessing output: events in nanoseconds, poses with quaternions, a calibration."""
    c = content
    src = tmp_path / "robust"
    src.mkdir()
    t_ns = np.round(c["t"] * 1e9).astype(np.int64) + 1_700_000_000_000_000_000  # an absolute ns clock
    np.savez(
        src / "raw_events.npz",
        position=np.column_stack([c["x"], c["y"]]).astype(np.uint16),
        timestamp=t_ns,
        polarity=c["p"] > 0,
    )
    q = Rotation.from_matrix(c["poses"][:, :3, :3]).as_quat()
    np.savez(
        src / "camera_poses.npz",
        T_wc_position=c["poses"][:, :3, 3],
        T_wc_orientation=q,
        T_wc_timestamp=np.round(c["pose_times"] * 1e9).astype(np.int64) + 1_700_000_000_000_000_000,
    )
    K = np.array([[c["fx"], 0, c["cx"]], [0, c["fy"], c["cy"]], [0, 0, 1.0]])
    np.savez(
        src / "camera_calibration.npz",
        intrinsics=K,
        distortion_model="plumb_bob",
        distortion_params=np.zeros((0, 5)),
        img_height=c["height"],
        img_width=c["width"],
        pos_contrast_threshold=0.25,
        neg_contrast_threshold=0.25,
        refractory_period=0,
        bayer_pattern="",
    )
    found = _pipeline(src, tmp_path, evaluates=False)
    scene = found["scene"]
    assert len(scene.events) == len(c["t"]) and len(scene.trajectory) == F
    assert scene.meta.contrast_threshold == pytest.approx(0.25)
    np.testing.assert_allclose(scene.trajectory.poses[-1], c["poses"][-1], atol=1e-6)
