"""EventNeRF's colour layout (is_colored = True in its configs): a Bayer event stream and RGB PNGs,
written here as EventNeRF's datasets hold them, converted with --color bayer_rggb, trained a few CPU
steps and evaluated per channel."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import TINY_SIM, TINY_TRAIN
from fastev.cli import main
from fastev.config import load_config
from fastev.evaluation.run import evaluate_run
from fastev.scene import Scene
from fastev.train.trainer import Trainer


def _write_split(
    d: Path,
    poses: np.ndarray,
    K_rows: np.ndarray,
    images: np.ndarray,  # [V, H, W, 3] uint8 RGB
    events: dict[str, np.ndarray],
) -> None:
    for sub in ("intrinsics", "pose", "events", "rgb"):
        (d / sub).mkdir(parents=True)
    for i, (P, img) in enumerate(zip(poses, images)):
        np.savetxt(d / "pose" / f"r_{i:05d}.txt", P)
        np.savetxt(d / "intrinsics" / f"r_{i:05d}.txt", K_rows)
        assert cv2.imwrite(str(d / "rgb" / f"r_{i:05d}.png"), img[..., ::-1])  # OpenCV writes BGR
    np.savez(d / "events" / "events.npz", **events)


@pytest.fixture(scope="module")
def eventnerf_colour(tmp_path_factory) -> tuple[Path, np.ndarray]:
    """An EventNeRF colour dataset folder made from a simulated Bayer scene, and its test PNGs (RGB)."""
    from fastev.sim.simulate import simulate

    tmp = tmp_path_factory.mktemp("eventnerf")
    cfg = load_config([], [f"simulate.{o}" for o in [*TINY_SIM, "color=bayer_rggb"]])
    sim = simulate(cfg["simulate"], tmp / "sim", progress=False)
    ev, cam, gt = sim.events, sim.camera, sim.gt
    # EventNeRF: poses evenly spaced over [0, max t]; p in {-1, +1}; K with the pixel centre at +0.5
    F = 31
    poses = sim.trajectory.interpolate(np.linspace(0.0, ev.t.max(), F))
    K = np.eye(4)
    K[0, 0], K[1, 1], K[0, 2], K[1, 2] = cam.fx, cam.fy, cam.cx + 0.5, cam.cy + 0.5
    events = {
        "x": ev.x.astype(np.int16),
        "y": ev.y.astype(np.int16),
        "t": ev.t.astype(np.float64),
        "p": np.where(ev.p > 0, 1, -1).astype(np.int8),
    }
    root = tmp / "lego"
    _write_split(root / "train", poses, K, np.zeros((F, cam.height, cam.width, 3), np.uint8), events)
    png = np.round(np.clip(gt.intensity, 0, 1) * 255).astype(np.uint8)  # [V, H, W, 3] RGB
    for split in ("validation", "test"):
        _write_split(root / split, gt.poses, K, png, events)
    return root, png


def test_eventnerf_colour_dataset_converts_trains_and_evaluates_per_channel(eventnerf_colour, tmp_path):
    src, png = eventnerf_colour
    with warnings.catch_warnings(record=True) as caught:  # read as mono, its colour ground truth is flagged
        warnings.simplefilter("always")
        assert main(["convert", str(src), str(tmp_path / "mono"), "--format", "eventnerf", "--quiet"]) == 0
    assert any("--color bayer_rggb" in str(w.message) for w in caught)
    assert Scene.load(tmp_path / "mono").meta.color == "mono"

    scene_dir = tmp_path / "colour"
    with warnings.catch_warnings(record=True) as caught:  # none once the layout is given
        warnings.simplefilter("always")
        assert (
            main(["convert", str(src), str(scene_dir), "--format", "eventnerf", "--color", "bayer_rggb", "--quiet"])
            == 0
        )
    assert not any("--color" in str(w.message) for w in caught)
    scene = Scene.load(scene_dir)
    assert scene.meta.color == "bayer_rggb"
    gi = scene.gt.intensity
    assert gi.shape == png.shape
    # channel order kept (R, G, B as the PNGs hold them, whatever the tone curve): at pixels whose three
    # values differ, the ground truth's channels rank as the image's
    distinct = (np.diff(np.sort(png.astype(int), -1), axis=-1) > 0).all(-1)
    assert distinct.sum() > 100
    np.testing.assert_array_equal(np.argsort(gi[distinct], -1), np.argsort(png[distinct], -1))

    cfg = load_config([], TINY_TRAIN)
    run = tmp_path / "run"
    summary = Trainer(scene_dir, cfg, run).run()
    assert summary["steps"] == 2 and math.isfinite(summary["last"]["event"])
    m = evaluate_run(run, cfg["eval"], progress=False)
    per = m["eventnerf"]["psnr_db_channels"]
    assert list(per) == ["R", "G", "B"] and all(math.isfinite(v) and v > 0 for v in per.values())
    assert len(m["eventnerf"]["fit"]["A"]) == 3 and math.isfinite(m["eventnerf"]["psnr_db"])
