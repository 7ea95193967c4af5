"""The per-pixel thresholds' ground truth (simulator) and the figures and image of a learned map."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from error_support import input_error
from fastev.train.pixel_thresholds import (
    THRESHOLDS_FILE,
    read_sensor_thresholds,
    save_threshold_image,
    threshold_summary,
)


def test_the_simulator_writes_the_thresholds_its_events_were_made_with(tiny_scene):
    truth = read_sensor_thresholds(tiny_scene, (24, 32))
    gen = yaml.safe_load((tiny_scene / "scene.yaml").read_text())["extra"]["generator"]
    assert truth.shape == (2, 24, 32) and truth.min() >= gen["threshold_min"]
    # drawn per pixel around the nominal C+ / C- with the configured spread
    for k, key in enumerate(("threshold_pos", "threshold_neg")):
        assert abs(truth[k].mean() - gen[key]) < 4 * gen["threshold_sigma"] / np.sqrt(truth[k].size) + 1e-9
        assert truth[k].std() == pytest.approx(gen["threshold_sigma"], rel=0.2)


def test_a_scene_without_the_file_has_no_truth(tmp_path):
    assert read_sensor_thresholds(tmp_path, (3, 4)) is None


@pytest.mark.parametrize(
    "arrays, field",
    [
        ({"threshold_pos": np.full((3, 4), 0.2)}, "threshold_neg"),  # missing
        ({"threshold_pos": np.full((3, 4), 0.2), "threshold_neg": np.full((4, 3), 0.2)}, "threshold_neg"),  # shape
        ({"threshold_pos": np.zeros((3, 4)), "threshold_neg": np.full((3, 4), 0.2)}, "threshold_pos"),  # not > 0
    ],
)
def test_a_bad_thresholds_file_names_the_field(tmp_path, arrays, field):
    np.savez(tmp_path / THRESHOLDS_FILE, **arrays)
    with input_error(field, where_ends=THRESHOLDS_FILE):
        read_sensor_thresholds(tmp_path, (3, 4))


def test_an_unreadable_thresholds_file_is_an_error(tmp_path):
    (tmp_path / THRESHOLDS_FILE).write_bytes(b"not a zip")
    with input_error("file", where_ends=THRESHOLDS_FILE):
        read_sensor_thresholds(tmp_path, (3, 4))


def test_summary_of_a_perfect_and_of_an_untrained_map(tmp_path):
    rng = np.random.default_rng(0)
    C = 0.25
    truth = np.clip(C + 0.05 * rng.standard_normal((2, 6, 8)), 0.05, None)
    seen = np.zeros((2, 6, 8), bool)
    seen[:, 1:5, 2:7] = True
    perfect = np.where(seen, np.log(truth / C), 0.0)
    rep = threshold_summary(perfect, seen, C, truth)
    assert rep["seen_fraction"] == pytest.approx(seen.mean())
    assert rep["log_correlation"] == pytest.approx(1.0) and rep["rms_log_error_learned"] == pytest.approx(
        0.0, abs=1e-12
    )
    assert rep["rms_log_error_global"] == pytest.approx(np.sqrt(np.mean(np.log(truth[seen] / C) ** 2)))
    flat = threshold_summary(np.zeros_like(perfect), seen, C, truth)
    assert (
        flat["rms_log_error_learned"] == pytest.approx(rep["rms_log_error_global"]) and flat["log_correlation"] == 0.0
    )
    assert threshold_summary(perfect, np.zeros_like(seen), C) == {"seen_fraction": 0.0, "C": C}
    path = save_threshold_image(tmp_path / "t.png", perfect, seen, C, truth)
    import cv2

    img = cv2.imread(str(path))
    # four tiles of 16 x 12 (drawn twice the size), 4 px apart, under a 16 px label strip
    assert img.shape == (16 + 12, 4 * (16 + 4), 3)


def test_the_true_threshold_tool_trains_with_the_file_fixed(tiny_scene, tmp_path):
    import shutil

    import torch

    from conftest import TINY_TRAIN
    from fastev.train.checkpoint import latest_checkpoint, load_checkpoint
    from tool_loader import load_tool

    tool = load_tool("train_true_thresholds")
    assert tool.main([str(tiny_scene), "--out", str(tmp_path / "run"), *TINY_TRAIN]) == 0
    state = load_checkpoint(latest_checkpoint(tmp_path / "run"))["model"]
    truth = read_sensor_thresholds(tiny_scene, (24, 32))
    C = yaml.safe_load((tiny_scene / "scene.yaml").read_text())["contrast_threshold"]
    torch.testing.assert_close(state["pixel_log_c"], torch.from_numpy(np.log(truth / C)).float())
    # a scene without the file is refused, and no run folder is left
    bare = tmp_path / "bare"
    shutil.copytree(tiny_scene, bare)
    (bare / THRESHOLDS_FILE).unlink()
    assert tool.main([str(bare), "--out", str(tmp_path / "none"), *TINY_TRAIN]) == 2
    assert not (tmp_path / "none").exists()


def _model_with_offsets(offsets, local_px):
    """A trainer Model holding ``offsets`` [2, H, W] as its per-pixel thresholds (no field needed)."""
    import torch

    from fastev.model import Model

    model = Model(torch.nn.Identity(), 0.25, False, tuple(offsets.shape[1:]), local_px)
    with torch.no_grad():
        model.pixel_log_c.copy_(torch.as_tensor(offsets, dtype=torch.float32))
    return model


def _centre(model, seen):
    """One centring with the pixel-polarities ``seen`` [2, H, W] (bool) as the step's event pixels."""
    import torch

    k, y, x = np.nonzero(seen)
    counts = torch.as_tensor(np.where(k == 0, 1.0, -1.0), dtype=torch.float32)
    model.centre_thresholds(counts, torch.as_tensor(y), torch.as_tensor(x))
    return model.pixel_log_c.detach().numpy().astype(np.float64)


def test_local_centring_keeps_the_pixel_to_pixel_part_and_drops_smooth_variation():
    """A ramp across the image (smooth, like a field's error) plus one pixel's own offset: centred on
    the local mean (R = 1: a 3 x 3 box applied twice, a 5 x 5 tent), the ramp is gone inside the image
    and the pixel keeps all but the tent's centre weight 9/81 of its own; centred globally (the
    default) the ramp stays. Pixel-polarities never seen stay as they are and count in no mean."""
    H, W = 11, 14
    ramp = np.broadcast_to(0.05 * np.arange(W, dtype=np.float64), (2, H, W)).copy()
    spike = np.zeros((2, H, W))
    spike[0, 5, 7] = 0.45
    offsets = ramp + spike
    seen = np.ones((2, H, W), dtype=bool)
    seen[1, 0, 0] = False
    offsets[1, 0, 0] = 5.0  # never seen: must not move nor leak into its neighbours
    local = _centre(_model_with_offsets(offsets, 1), seen)
    tent = np.outer([1, 2, 3, 2, 1], [1, 2, 3, 2, 1]) / 81.0
    expect = spike.copy()
    expect[0, 3:8, 5:10] -= 0.45 * tent  # each neighbour's local mean holds its tent weight of the spike
    check = np.zeros((2, H, W), dtype=bool)
    check[:, 2:-2, 2:-2] = True  # the tent's whole support inside the image
    check[1, :4, :4] = False  # the unseen pixel's neighbours: their mean lacks it
    np.testing.assert_allclose(local[check], expect[check], atol=1e-6)
    assert local[0, 5, 7] == pytest.approx(0.45 * (1 - 9 / 81), abs=1e-6)
    assert local[1, 0, 0] == 5.0 and np.isfinite(local).all()
    globally = _centre(_model_with_offsets(offsets, None), seen)
    assert np.ptp(globally[0, 5, :5]) == pytest.approx(0.05 * 4, abs=1e-6)  # the ramp is still there
    assert abs(globally[seen].mean()) < 1e-6 and globally[1, 0, 0] == 5.0


def test_repeated_local_centring_never_grows_a_pattern():
    """Centring after every step must not amplify anything: a checkerboard (the pattern that one box's
    negative lobes grew 1.2x a step until training diverged) and random offsets shrink or stay."""
    rng = np.random.default_rng(0)
    H, W = 16, 20
    checker = np.where((np.arange(H)[:, None] + np.arange(W)[None, :]) % 2 == 0, 0.1, -0.1)
    for offsets in (np.stack([checker, -checker]), rng.normal(0.0, 0.1, (2, H, W))):
        model = _model_with_offsets(offsets, 3)
        seen = np.ones((2, H, W), dtype=bool)
        rms = [np.sqrt(np.mean(offsets**2))]
        for _ in range(30):
            rms.append(np.sqrt(np.mean(_centre(model, seen) ** 2)))
        assert max(rms[1:]) <= rms[0] * 1.0001, rms  # (one 7 x 7 box instead: 2.5x in 30 centrings)


def test_local_centring_setting_is_checked():
    from fastev.config import load_config
    from fastev.train.run_folder import check_train_config

    for bad in ("0", "1.5", "true"):
        with input_error("train.event.pixel_threshold_local_px"):
            check_train_config(load_config([], [f"train.event.pixel_threshold_local_px={bad}"])["train"])
    check_train_config(load_config([], ["train.event.pixel_threshold_local_px=4"])["train"])
