"""``convert`` / ``fastev convert`` and ``inspect_scene`` / ``fastev inspect``."""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import NO_DATA
from conftest import SHARED_DATA as SHARED
from error_support import input_error
from fastev.cli import main
from fastev.errors import InputError
from fastev.scene import Scene, look_at
from fastev.scene.convert import convert, read_scene
from fastev.scene.inspect import event_image, format_summary, inspect_scene
from fastev.scene.trajectory import rotation_to_quaternion

AEDAT = SHARED / "events" / "dvxplorer_sample.aedat4"
W, H = 24, 18
RADIUS = 2.0


def _events_npz(path: Path, t0: float = 0.1, t1: float = 0.9, n: int = 500, integer_us: bool = False) -> dict:
    rng = np.random.default_rng(0)
    t = np.sort(rng.uniform(t0, t1, n))
    ev = {
        "x": rng.integers(0, W, n),
        "y": rng.integers(0, H, n),
        "p": rng.choice([0, 1], n, p=[0.3, 0.7]),
        "t": np.round(t * 1e6).astype(np.int64) if integer_us else t,
    }
    np.savez(path, **ev, width=W, height=H)
    return ev


def _orbit_text(path: Path, t0: float, t1: float, n: int = 41) -> np.ndarray:
    """Poses on a quarter circle of radius RADIUS, written as 't px py pz qx qy qz qw' lines."""
    t = np.linspace(t0, t1, n)
    a = np.linspace(0, np.pi / 2, n)
    P = np.stack([look_at([RADIUS * np.cos(s), RADIUS * np.sin(s), 0.0], [0, 0, 0]) for s in a])
    q = rotation_to_quaternion(P[:, :3, :3])
    np.savetxt(path, np.concatenate([t[:, None], P[:, :3, 3], q], 1), fmt="%.12f")
    return P


def _no_temp_left(d: Path) -> bool:
    return not any(p.name.startswith(".") for p in d.iterdir())


def test_convert_with_poses_and_intrinsics(tmp_path):
    ev = _events_npz(tmp_path / "ev.npz")
    P = _orbit_text(tmp_path / "poses.txt", 0.0, 1.0)
    (tmp_path / "calib.txt").write_text("30 31 11.5 8.5 -0.05 0 0 0 0\n")
    sc = convert(
        tmp_path / "ev.npz",
        tmp_path / "scene",
        poses=tmp_path / "poses.txt",
        intrinsics=tmp_path / "calib.txt",
        contrast_threshold=0.2,
        aabb=(-1, -1, -0.5, 1, 1, 0.5),
        name="orbit",
        progress=False,
    )
    back = Scene.load(tmp_path / "scene")
    np.testing.assert_array_equal(back.events.t, ev["t"])
    np.testing.assert_array_equal(back.events.p, np.where(ev["p"] > 0, 1, -1))
    np.testing.assert_allclose(back.trajectory.poses, P, atol=1e-9)
    assert back.camera.fx == 30 and back.camera.distortion[0] == -0.05
    assert back.meta.contrast_threshold == 0.2 and back.meta.aabb == (-1, -1, -0.5, 1, 1, 0.5)
    assert back.meta.name == "orbit" and back.meta.source.startswith("npz:")
    assert back.meta.extra["intrinsics"].startswith("file") and back.meta.extra["format"] == "npz"
    assert back.require_poses() is not None and sc.root == tmp_path / "scene"


def test_convert_events_only_is_valid_but_not_trainable(tmp_path):
    _events_npz(tmp_path / "ev.npz")
    convert(tmp_path / "ev.npz", tmp_path / "scene", progress=False)
    sc = Scene.load(tmp_path / "scene")
    assert sc.trajectory is None and sc.meta.extra["intrinsics"] == "nominal"
    with pytest.raises(InputError) as e:
        sc.require_poses()
    assert e.value.field == "trajectory"


def test_convert_integer_clock_and_poses_in_the_source_clock(tmp_path):
    ev = _events_npz(tmp_path / "ev.npz", t0=1000.1, t1=1000.9, integer_us=True)
    _orbit_text(tmp_path / "poses.txt", 1000.0, 1001.0)  # same clock as the events, seconds
    sc = read_scene(tmp_path / "ev.npz", poses=tmp_path / "poses.txt", progress=False)
    origin = ev["t"][0] * 1e-6
    assert sc.events.t_start == 0.0 and sc.meta.extra["time_origin_s"] == pytest.approx(origin)
    assert sc.trajectory.t_start == pytest.approx(1000.0 - origin)
    assert sc.require_poses() is sc.trajectory


def test_convert_refuses_uncovered_events_unless_trimmed(tmp_path):
    _events_npz(tmp_path / "ev.npz", 0.1, 0.9)
    _orbit_text(tmp_path / "poses.txt", 0.3, 0.7)
    with pytest.raises(InputError) as e:
        convert(tmp_path / "ev.npz", tmp_path / "scene", poses=tmp_path / "poses.txt", progress=False)
    assert e.value.where.endswith("poses.txt") and e.value.field == "timestamps"
    assert "--trim-to-poses" in str(e.value)
    assert not (tmp_path / "scene").exists() and _no_temp_left(tmp_path)
    sc = convert(
        tmp_path / "ev.npz", tmp_path / "scene", poses=tmp_path / "poses.txt", trim_to_poses=True, progress=False
    )
    assert 0.3 <= sc.events.t_start and sc.events.t_end <= 0.7
    assert sc.meta.extra["trimmed_events"] == 500 - len(sc.events) > 0


def test_convert_nan_and_non_rigid_poses(tmp_path):
    _events_npz(tmp_path / "ev.npz")
    P = np.tile(np.eye(4), (3, 1, 1))
    P[1, :3, :3] *= 1.1
    np.savez(tmp_path / "poses.npz", timestamps=np.array([0.0, 0.5, 1.0]), poses=P)
    with pytest.raises(InputError) as e:
        convert(tmp_path / "ev.npz", tmp_path / "scene", poses=tmp_path / "poses.npz", progress=False)
    assert e.value.where.endswith("poses.npz") and e.value.field == "poses[1]"
    P[1] = np.eye(4)
    P[2, 0, 3] = np.nan
    np.savez(tmp_path / "poses.npz", timestamps=np.array([0.0, 0.5, 1.0]), poses=P)
    with pytest.raises(InputError) as e:
        convert(tmp_path / "ev.npz", tmp_path / "scene", poses=tmp_path / "poses.npz", progress=False)
    assert e.value.field == "poses[2]"
    assert not (tmp_path / "scene").exists()


def test_convert_overwrite_rules(tmp_path):
    _events_npz(tmp_path / "ev.npz")
    convert(tmp_path / "ev.npz", tmp_path / "scene", progress=False)
    before = (tmp_path / "scene" / "events.npz").read_bytes()
    with pytest.raises(FileExistsError):
        convert(tmp_path / "ev.npz", tmp_path / "scene", progress=False)
    (tmp_path / "bad.npz").write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(InputError):
        convert(tmp_path / "bad.npz", tmp_path / "scene", format="npz", overwrite=True, progress=False)
    assert (tmp_path / "scene" / "events.npz").read_bytes() == before  # untouched
    convert(tmp_path / "ev.npz", tmp_path / "scene", overwrite=True, name="again", progress=False)
    assert Scene.load(tmp_path / "scene").meta.name == "again" and _no_temp_left(tmp_path)


def test_convert_to_eventnerf_and_back(tmp_path):
    _events_npz(tmp_path / "ev.npz")
    _orbit_text(tmp_path / "poses.txt", 0.0, 1.0)
    (tmp_path / "calib.txt").write_text("30 31 11.5 8.5\n")
    with pytest.warns(UserWarning, match="346 x 260"):
        convert(
            tmp_path / "ev.npz",
            tmp_path / "en",
            to="eventnerf",
            n_poses=21,
            poses=tmp_path / "poses.txt",
            intrinsics=tmp_path / "calib.txt",
            progress=False,
        )
    assert len(list((tmp_path / "en" / "train" / "pose").iterdir())) == 21
    sc = convert(tmp_path / "en", tmp_path / "scene", progress=False)
    assert sc.meta.extra["format"] == "eventnerf" and len(sc.trajectory) == 21
    assert sc.camera.cx == 11.5 and (sc.events.width, sc.events.height) == (W, H)
    with pytest.raises(InputError) as e:
        convert(tmp_path / "ev.npz", tmp_path / "x", n_poses=5, progress=False)
    assert e.value.field == "n_poses"


def test_inspect_facts_and_image(tmp_path):
    ev = _events_npz(tmp_path / "ev.npz")
    _orbit_text(tmp_path / "poses.txt", 0.0, 1.0)
    convert(tmp_path / "ev.npz", tmp_path / "scene", poses=tmp_path / "poses.txt", progress=False)
    info = inspect_scene(tmp_path / "scene")
    t = ev["t"]
    assert info["events"] == 500 and info["resolution"] == [W, H]
    assert info["duration_s"] == pytest.approx(t[-1] - t[0])
    assert info["event_rate_hz"] == pytest.approx(500 / (t[-1] - t[0]))
    assert info["positive_fraction"] == pytest.approx(np.mean(ev["p"] > 0))
    p = info["poses"]
    assert p["count"] == 41 and p["span_s"] == pytest.approx(1.0) and p["covers_events"]
    assert p["path_length_m"] == pytest.approx(RADIUS * np.pi / 2, rel=1e-3)  # chords of a quarter circle
    np.testing.assert_allclose(p["centre_min_m"], [0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(p["centre_max_m"], [RADIUS, RADIUS, 0], atol=1e-9)
    assert info["ground_truth"] is None and info["intrinsics"] == "nominal"
    json.dumps(info)
    img = cv2.imread(str(tmp_path / "scene" / "inspect.png"))
    assert img.shape == (H, W, 3) and info["image"].endswith("inspect.png")
    text = format_summary(info)
    for word in ("events", "500", "poses", "41", "camera path", "polarity", f"{W} x {H}"):
        assert word in text


def test_event_image_colours():
    from fastev.scene import EventStream

    ev = EventStream.from_arrays([0, 1, 2, 2], [0, 0, 1, 1], [0.1, 0.2, 0.3, 0.4], [1, -1, 1, -1], width=3, height=2)
    img = event_image(ev)  # BGR
    assert img[0, 0].tolist() == [0, 0, 255]  # positive: red
    assert img[0, 1].tolist() == [255, 0, 0]  # negative: blue
    assert img[1, 2].tolist() == [255, 0, 255]  # both
    assert img[1, 0].tolist() == [0, 0, 0]  # none
    # one hot pixel (1000 events) among 150 pixels with 2 each: the others still show at full red
    x = np.concatenate([np.full(1000, 0), np.repeat(np.arange(1, 151) % 20, 2)])
    y = np.concatenate([np.full(1000, 0), np.repeat(np.arange(1, 151) // 20, 2)])
    hot = EventStream.from_arrays(x, y, np.linspace(0, 1, len(x)), np.ones(len(x)), width=20, height=10)
    img = event_image(hot)
    assert img[0, 0, 2] == 255 and img[0, 1, 2] == 255 and img[7, 10, 2] == 255 and img[9, 19, 2] == 0


def test_cli_convert_and_inspect(tmp_path, capsys):
    _events_npz(tmp_path / "ev.npz")
    assert main(["convert", str(tmp_path / "ev.npz"), str(tmp_path / "scene"), "--quiet"]) == 0
    out = capsys.readouterr()
    assert "500 events" in out.out and "no poses" in out.out and out.err == ""
    assert main(["inspect", str(tmp_path / "scene"), "--image", str(tmp_path / "ev.png")]) == 0
    out = capsys.readouterr().out
    assert "events" in out and "none (events-only" in out and (tmp_path / "ev.png").is_file()
    assert not (tmp_path / "scene" / "inspect.png").exists()
    assert main(["inspect", str(tmp_path / "scene"), "--json", "--no-image"]) == 0
    assert json.loads(capsys.readouterr().out)["events"] == 500
    # bad input: exit code 2 and a message naming the file and the field
    np.savez(tmp_path / "bad.npz", x=[0, 1], y=[0, 1], t=[0.5, 0.1], p=[1, 0], width=W, height=H)
    assert main(["convert", str(tmp_path / "bad.npz"), str(tmp_path / "bad"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "bad.npz" in err and "field t" in err and not (tmp_path / "bad").exists()
    assert main(["convert", str(tmp_path / "ev.npz"), str(tmp_path / "scene"), "--quiet"]) == 2
    assert "--overwrite" in capsys.readouterr().err


def test_aedat4_recording_converts_to_events_only_scene(tmp_path):
    if not AEDAT.is_file():
        pytest.skip(f"{AEDAT.name} {NO_DATA}")
    pytest.importorskip("dv_processing")
    t0 = time.perf_counter()
    convert(AEDAT, tmp_path / "dvx", progress=False)
    info = inspect_scene(tmp_path / "dvx")
    assert time.perf_counter() - t0 < 30
    assert info["events"] == 111_954 and info["resolution"] == [320, 240]
    assert 0.58 < info["duration_s"] < 0.60 and info["poses"] is None
    assert 0.4 < info["positive_fraction"] < 0.6
    assert info["hot_pixels"]["pixels"] == 56 and 0.08 < info["hot_pixels"]["event_share"] < 0.09
    assert (tmp_path / "dvx" / "inspect.png").is_file()
    sc = Scene.load(tmp_path / "dvx")
    assert sc.meta.extra["time_origin_s"] == pytest.approx(1605537493.718345)
    # poses given in the camera's own (Unix-epoch) clock line up with the events
    origin = sc.meta.extra["time_origin_s"]
    _orbit_text(tmp_path / "poses.txt", origin - 0.01, origin + 0.6)
    with_poses = read_scene(AEDAT, poses=tmp_path / "poses.txt", progress=False)
    assert with_poses.require_poses().t_start == pytest.approx(-0.01, abs=1e-6)


def test_convert_options_are_checked_by_name_before_reading(tmp_path, capsys):
    src = tmp_path / "ev.npz"
    _events_npz(src)
    dst = tmp_path / "out"
    for opts, said in (
        (["--contrast-threshold", "-1"], "argument --contrast-threshold: expected a finite number > 0"),
        (["--width", "0"], "argument --width: expected an integer >= 1"),
        (["--contrast-threshold", "nan"], "argument --contrast-threshold: expected a finite number"),
    ):
        with pytest.raises(SystemExit):
            main(["convert", str(src), str(dst), *opts])
        assert said in capsys.readouterr().err
    assert main(["convert", str(src), str(dst), "--aabb", "1", "1", "1", "-1", "-1", "-1"]) == 2
    assert (
        "field --aabb: expected XMIN YMIN ZMIN XMAX YMAX ZMAX, finite, each min below its max"
        in capsys.readouterr().err
    )
    assert not dst.exists()


def test_a_text_file_named_npz_is_not_called_pickled(tmp_path):
    bad = tmp_path / "events.npz"
    bad.write_text("0.1 3 4 1\n")
    with input_error("file", where=str(bad)) as e:
        convert(bad, tmp_path / "out", format="npz", width=8, height=8, progress=False)
    assert "not a zip archive" in e.value.got  # what it is, and no word of allow_pickle to mislead the user
    assert "allow_pickle" not in str(e.value) and not (tmp_path / "out").exists()
