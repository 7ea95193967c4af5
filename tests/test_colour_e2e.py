"""A colour (RGGB Bayer) event camera end to end on the CPU: the mosaic the event loss reads,
simulate -> priors -> train -> eval (PSNR per channel) -> render (colour PNGs in OpenCV's BGR order)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
import torch

from conftest import TINY_SIM, TINY_TRAIN
from fastev.config import load_config
from fastev.evaluation.novel import render_run
from fastev.evaluation.run import evaluate_run, load_run, render_views
from fastev.plots import LABEL_BAND
from fastev.sampling import PixelBatch
from fastev.scene import Scene
from fastev.train.trainer import Trainer


def eventnerf_color_mask(h: int, w: int) -> np.ndarray:
    """[H, W, 3] EventNeRF's colour mask (nerf_sample_ray_split.py), written out here on its own."""
    m = np.zeros((h, w, 3))
    m[0::2, 0::2, 0] = 1  # r
    m[0::2, 1::2, 1] = 1  # g
    m[1::2, 0::2, 1] = 1  # g
    m[1::2, 1::2, 2] = 1  # b
    return m


@pytest.fixture(scope="module")
def colour_scene(tmp_path_factory):
    """A 32 x 24 built-in scene seen through an RGGB mosaic, 30 views, 3 ground-truth views."""
    from fastev.sim.simulate import simulate

    out = tmp_path_factory.mktemp("colour") / "scene"
    cfg = load_config([], [f"simulate.{o}" for o in [*TINY_SIM, "color=bayer_rggb"]])
    simulate(cfg["simulate"], out, progress=False)
    return out


def test_simulated_events_follow_eventnerfs_mosaic():
    """Red brightens and blue darkens by 1.5 thresholds, green stays: the simulator's events fire exactly
    where EventNeRF's mask puts R (positive) and B (negative)."""
    from test_sim_esim import settings

    from fastev.sim.esim import EventGenerator, log_intensity, sensor_image

    s = settings(max_subdivisions=1)
    h, w = 6, 8
    L = lambda v: np.log(0.1 + v**2.2)  # noqa: E731
    up = (np.exp(L(0.5) + 1.5 * 0.25) - 0.1) ** (1 / 2.2)
    down = (np.exp(L(0.5) - 1.5 * 0.25) - 0.1) ** (1 / 2.2)
    before = np.full((h, w, 3), 0.5)
    after = np.stack([np.full((h, w), up), np.full((h, w), 0.5), np.full((h, w), down)], -1)
    gen = EventGenerator(log_intensity(sensor_image(before, "bayer_rggb"), 0.1, 2.2), 0.0, s, np.random.default_rng(0))
    x, y, _, p = gen.advance(1.0, log_intensity(sensor_image(after, "bayer_rggb"), 0.1, 2.2))
    net = np.zeros((h, w))
    np.add.at(net, (y, x), p)
    mask = eventnerf_color_mask(h, w)
    np.testing.assert_array_equal(net, mask[..., 0] - mask[..., 2])


def test_event_loss_compares_each_pixels_channel_as_eventnerf(colour_scene, tmp_path):
    """Renders where R rose by one threshold, G stayed and B fell by one, against the events such a
    change makes through EventNeRF's mask: the trainer's event loss is 0 there, and not 0 against
    the events of a mosaic shifted by one pixel."""
    cfg = load_config([], [*TINY_TRAIN, "train.losses.grad.weight=0", "train.losses.geo.weight=0"])
    trainer = Trainer(colour_scene, cfg, tmp_path / "run")
    assert trainer.model.field.channels == 3
    h, w = 4, 6
    y, x = (torch.from_numpy(a.ravel()) for a in np.mgrid[0:h, 0:w])
    C, eps, gamma = trainer.C, trainer.log_eps, trainer.gamma
    lv = lambda L: (math.exp(L) - eps) ** (1 / gamma)  # noqa: E731  inverse of log(v^gamma + eps)
    L0 = math.log(0.5**gamma + eps)
    start = torch.full((h * w, 3), 0.5)
    end = torch.tensor([[lv(L0 + C), 0.5, lv(L0 - C)]]).expand(h * w, 3)
    out = {"color": torch.cat([start, end]), "n_samples": torch.tensor(1)}

    def loss(mask: np.ndarray) -> float:
        counts = torch.from_numpy((mask[..., 0] - mask[..., 2]).ravel()).float()
        batch = PixelBatch(torch.zeros(h * w, dtype=torch.int64), y, x, counts, 0)
        objective = trainer.objective
        return float(
            objective._losses(out, batch, batch.window, objective._channel(y, x), None, None, 0).losses["event"]
        )

    mask = eventnerf_color_mask(h + 1, w + 1)
    assert loss(mask[:h, :w]) < 1e-10
    assert loss(mask[1:, :w]) > 0.1 * C**2 and loss(mask[:h, 1:]) > 0.1 * C**2


def test_colour_scene_trains_evaluates_per_channel_and_renders_colour(colour_scene, tmp_path):
    scene = Scene.load(colour_scene)
    assert scene.meta.color == "bayer_rggb" and scene.gt.intensity.shape == (3, 24, 32, 3)
    assert np.abs(scene.gt.intensity[..., 0] - scene.gt.intensity[..., 2]).max() > 0.2
    cfg = load_config([], TINY_TRAIN)  # every loss on: the motion prior is computed on the Bayer events
    run = tmp_path / "run"
    summary = Trainer(colour_scene, cfg, run).run()
    assert summary["steps"] == 2 and math.isfinite(summary["last"]["grad"]) and math.isfinite(summary["last"]["geo"])
    assert (colour_scene / "priors").is_dir()

    metrics = evaluate_run(run, cfg["eval"], progress=False)
    for space in ("eventnerf", "log", "raw"):
        per = metrics[space]["psnr_db_channels"]
        assert list(per) == ["R", "G", "B"] and all(math.isfinite(v) for v in per.values())
    e = metrics["eventnerf"]
    assert len(e["fit"]["A"]) == 3  # one affine fit per channel
    # pooled over the three channels, the overall MSE is the mean of the channels' MSEs
    mse = np.mean([10 ** (-v / 10) for v in e["psnr_db_channels"].values()])
    assert e["psnr_db"] == pytest.approx(-10 * np.log10(mse), rel=1e-9)

    # the panels are colour, in OpenCV's BGR order: the ground-truth tile is the scene's RGB reversed
    panel = cv2.imread(str(run / "eval" / "view_000.png"))
    tile = panel[LABEL_BAND : LABEL_BAND + 24, :32]
    expect = (np.clip(scene.gt.intensity[0], 0, 1) * 255 + 0.5).astype(np.uint8)
    np.testing.assert_array_equal(tile[..., ::-1], expect)

    poses = tmp_path / "poses.npz"
    np.savez(poses, timestamps=np.array([0.0, 1.0]), poses=scene.gt.poses[:2])
    written = render_run(run, {**cfg["render"], "trajectory": "file"}, poses_file=poses, progress=False)
    frame = cv2.imread(written["images"][0], cv2.IMREAD_UNCHANGED)
    assert frame.shape == (24, 32, 3)
    _, _, model, _ = load_run(run, "cpu")
    rgb = render_views(model, scene, scene.gt.poses[:1], 4096, progress=False)["color"][0]
    assert rgb.shape == (24, 32, 3)
    np.testing.assert_allclose(frame[..., ::-1].astype(float), np.clip(rgb, 0, 1) * 255, atol=0.51)
    assert np.any(frame[..., 0] != frame[..., 1]) and np.any(frame[..., 1] != frame[..., 2])
