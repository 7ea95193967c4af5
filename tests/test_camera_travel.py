"""A camera that only rotates gives no depth: fastev train refuses it by name before it starts."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from conftest import TINY_TRAIN
from error_support import input_error
from fastev.cli import main
from fastev.scene.trajectory import Trajectory, look_at
from fastev.scene.travel import camera_travel, require_camera_travel

W, H = 24, 18
AABB = (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0)


def _panning(n: int = 11, degrees: float = 20.0, shift: float = 0.0) -> np.ndarray:
    """[n, 4, 4] camera-to-world: a camera at 3 m from the origin turning about its vertical axis (its
    centre moved ``shift`` metres along x over the sweep)."""
    poses = []
    for k, a in enumerate(np.radians(np.linspace(-degrees / 2, degrees / 2, n))):
        P = look_at([0.0, -3.0, 0.0], [3.0 * np.tan(a), 0.0, 0.0])
        P[0, 3] = shift * k / (n - 1)
        poses.append(P)
    return np.stack(poses)


def _write_scene(folder, poses: np.ndarray) -> None:
    """A scene folder written with numpy and yaml as docs/SCENE_FORMAT.md describes it."""
    folder.mkdir()
    rng = np.random.default_rng(0)
    n = 3000
    t = np.sort(rng.uniform(0.0, 1.0, n))
    np.savez(
        folder / "events.npz",
        x=rng.integers(0, W, n).astype(np.int16),
        y=rng.integers(0, H, n).astype(np.int16),
        t=t,
        p=rng.choice([-1, 1], n).astype(np.int8),
    )
    np.savez(folder / "trajectory.npz", timestamps=np.linspace(0.0, 1.0, len(poses)), poses=poses)
    doc = {
        "format": "fastev-scene",
        "format_version": 1,
        "name": "pan",
        "sensor": {"width": W, "height": H},
        "camera": {
            "fx": 20.0,
            "fy": 20.0,
            "cx": (W - 1) / 2,
            "cy": (H - 1) / 2,
            "width": W,
            "height": H,
            "distortion": [0.0] * 5,
        },
        "bounds": {"aabb": list(AABB)},
        "events": {"file": "events.npz", "count": n, "t_start": float(t[0]), "t_end": float(t[-1])},
        "trajectory": {"file": "trajectory.npz", "count": len(poses)},
    }
    (folder / "scene.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))


def test_travel_of_a_pan_an_orbit_and_a_still_camera():
    times = np.linspace(0.0, 1.0, 11)
    pan = camera_travel(Trajectory(times, _panning()), AABB)
    assert pan.span_m == pytest.approx(0.0, abs=1e-12) and pan.distance_m == pytest.approx(3.0)
    assert np.degrees(pan.turn_rad) == pytest.approx(20.0)
    # a quarter orbit at 3 m: the centres' box is 3 x 3 m, its diagonal 4.24 m, and the scene 3 m away
    orbit = np.stack([look_at([3 * np.cos(a), 3 * np.sin(a), 0.0], [0, 0, 0]) for a in np.linspace(0, np.pi / 2, 11)])
    moving = require_camera_travel(Trajectory(times, orbit), AABB, 0.01)
    assert moving.share == pytest.approx(3 * np.sqrt(2) / 3)
    # inside its box, a camera's distance is the box's half-diagonal (sqrt 3 for the unit box)
    inside = _panning(shift=0.01)
    inside[:, 1, 3] = 0.0  # centres at the box's centre
    assert camera_travel(Trajectory(times, inside), AABB).distance_m == pytest.approx(np.sqrt(3))
    still = np.repeat(_panning()[:1], 11, axis=0)
    with input_error("poses", where="scene/trajectory.npz") as e:
        require_camera_travel(Trajectory(times, still, source="scene/trajectory.npz"), AABB, 0.01)
    assert e.value.got.endswith("stands still")  # not "only rotates"
    require_camera_travel(Trajectory(times, still), AABB, 0.0)  # 0: never refused


def test_train_refuses_a_rotating_camera_by_name(tmp_path, capsys):
    _write_scene(tmp_path / "pan", _panning(shift=0.02))
    run = tmp_path / "run"
    assert main(["train", str(tmp_path / "pan"), "--out", str(run), *TINY_TRAIN]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert f"{tmp_path / 'pan' / 'trajectory.npz'}: field poses: expected camera translation of at least 0.01 x" in err
    assert (
        "got the camera centre moves 0.02 m over the recording (0.0067 x the distance), only rotates (20 degrees)"
        in err
    )
    assert "train.min_camera_travel=0 trains anyway" in err
    assert not run.exists()


def test_train_on_a_rotating_camera_when_told_to(tmp_path, capsys):
    _write_scene(tmp_path / "pan", _panning(shift=0.02))
    run = tmp_path / "run"
    assert (
        main(
            [
                "train",
                str(tmp_path / "pan"),
                "--out",
                str(run),
                *TINY_TRAIN,
                "--arch",
                "mlp",
                "train.losses.grad.weight=0",
                "train.losses.geo.weight=0",
                "train.min_camera_travel=0",
            ]
        )
        == 0
    )
    assert (run / "config.yaml").is_file() and yaml.safe_load((run / "config.yaml").read_text())
    capsys.readouterr()
    assert (
        main(
            ["train", str(tmp_path / "pan"), "--out", str(tmp_path / "bad"), *TINY_TRAIN, "train.min_camera_travel=-1"]
        )
        == 2
    )
    assert "train.min_camera_travel: expected a number >= 0" in capsys.readouterr().err
