"""Colour (RGGB Bayer) pieces on their own: the mosaic, the gradient loss per channel, PSNR per
channel, ground truth shaped like colour renders, and colour images in OpenCV's BGR order."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from error_support import input_error
from fastev.config import load_defaults
from fastev.evaluation.protocol import evaluate_images, psnr, psnr_channels
from fastev.evaluation.run import reference_views
from fastev.losses import gradient_loss
from fastev.plots import save_panel, to_uint8
from fastev.scene.bayer import bayer_channel, layout_channels
from fastev.sim.esim import bayer_channels


def test_mosaic_is_eventnerfs_for_numpy_and_torch():
    # EventNeRF's color_mask: r [0::2, 0::2], g [0::2, 1::2] and [1::2, 0::2], b [1::2, 1::2]
    want = np.zeros((5, 7), np.int64)
    want[0::2, 1::2] = want[1::2, 0::2] = 1
    want[1::2, 1::2] = 2
    y, x = np.mgrid[0:5, 0:7]
    np.testing.assert_array_equal(bayer_channel(y, x), want)
    np.testing.assert_array_equal(bayer_channels(5, 7), want)  # the simulator's
    t = bayer_channel(torch.from_numpy(y), torch.from_numpy(x))
    assert t.dtype == torch.int64 and t.tolist() == want.tolist()
    assert layout_channels("bayer_rggb") == 3 and layout_channels("mono") == 1


def test_colour_gradient_loss_takes_each_pixels_channel_gradient():
    # one 2 x 2 patch: R = x, G = 2 x, B = 5 y (log units); moved by (1, 1) px, the linear model
    # predicts -1 (R), -2 (G), -2 (G), -5 (B) at the mosaic's pixels
    yy, xx = torch.meshgrid(torch.arange(2.0), torch.arange(2.0), indexing="ij")
    L = torch.stack([xx, 2 * xx, 5 * yy], -1)[None]  # [1, 2, 2, 3]
    flow = torch.ones(1, 2, 2, 2)
    target = torch.tensor([[[-1.0, -2.0], [-2.0, -5.0]]])
    ch = bayer_channel(*torch.meshgrid(torch.arange(2), torch.arange(2), indexing="ij"))[None]
    assert float(gradient_loss(L, flow, target, channel=ch)) == pytest.approx(0.0, abs=1e-6)
    shifted = ch.roll(1, dims=2)  # the mosaic one column off
    assert float(gradient_loss(L, flow, target, channel=shifted)) == pytest.approx((1 + 1 + 3 + 3) / 4)
    # the mosaic's own values as one image mix channels: their differences are no gradient
    own = L.gather(-1, ch[..., None])[..., 0]
    assert float(gradient_loss(own, flow, target)) > 1.0
    Lg = L.clone().requires_grad_(True)
    gradient_loss(Lg, flow, target + 1.0, channel=ch).backward()
    assert Lg.grad[0, :, :, 0].abs().sum() > 0 and torch.isfinite(Lg.grad).all()


def test_psnr_per_channel_pools_each_channel_and_is_reported():
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.1, 0.9, (2, 8, 10, 3))
    pred = gt.copy()
    pred[..., 0] += 0.1  # R off by 0.1: 20 dB; G exact; B off by 0.01: 40 dB
    pred[..., 2] -= 0.01
    per = psnr_channels(pred, gt)
    assert list(per) == ["R", "G", "B"]
    assert per["R"] == pytest.approx(20.0) and per["G"] == float("inf") and per["B"] == pytest.approx(40.0)
    assert psnr_channels(gt[..., 0], gt[..., 0]) is None
    m, _ = evaluate_images(np.clip(pred, 0, 1), gt, {**load_defaults()["eval"], "lpips": "off"})
    assert m["raw"]["psnr_db_channels"]["R"] == pytest.approx(20.0)
    assert m["raw"]["psnr_db"] == pytest.approx(psnr(pred, gt))
    assert set(m["eventnerf"]["psnr_db_channels"]) == {"R", "G", "B"}
    mono, _ = evaluate_images(gt[..., 0], gt[..., 0], {**load_defaults()["eval"], "lpips": "off"})
    assert "psnr_db_channels" not in mono["eventnerf"]


def test_reference_views_shape_ground_truth_like_the_renders():
    grey = np.random.default_rng(1).uniform(0, 1, (2, 4, 5)).astype(np.float32)
    out = reference_views(grey, (2, 4, 5, 3), "gt.npz")  # a grey view of a colour scene
    assert out.shape == (2, 4, 5, 3) and all(np.array_equal(out[..., c], grey) for c in range(3))
    assert reference_views(grey, (2, 4, 5), "gt.npz") is grey
    with input_error("intensity", where="gt.npz") as e:
        reference_views(np.zeros((2, 4, 5, 3)), (2, 4, 5), "gt.npz")  # colour ground truth, mono renders
    assert "--color bayer_rggb" in e.value.expected  # the option that converts it in colour
    with input_error("intensity", where="gt.npz"):
        reference_views(grey, (2, 4, 6, 3), "gt.npz")


def test_colour_images_are_written_in_bgr(tmp_path):
    rgb = np.zeros((3, 4, 3), np.float32)
    rgb[..., 0] = 1.0  # pure red
    img = to_uint8(rgb)
    assert img[0, 0].tolist() == [0, 0, 255]
    path = save_panel(tmp_path / "p.png", [img])
    back = cv2.imread(str(path))
    assert back[0, 0].tolist() == [0, 0, 255]


def test_bench_table_names_each_channels_psnr_for_a_colour_scene():
    from fastev.bench import _table

    run = {"psnr_db": 24.0, "ssim": 0.9, "lpips": "off", "depth_abs_rel": 0.1, "steps": 10, "psnr_log_db": 23.0}
    colour = _table({"a": {**run, "psnr_db_channels": {"R": 23.5, "G": 24.25, "B": 22.0}}})
    assert colour[0].startswith("| run | PSNR dB | PSNR dB R / G / B |")
    assert "| 24.00 | 23.50 / 24.25 / 22.00 | 0.900 |" in colour[2]
    assert colour[0].count("|") == colour[1].count("|") == colour[2].count("|")
    mono = _table({"a": {**run, "psnr_db_channels": None}})
    assert "R / G / B" not in mono[0] and mono[0].count("|") == mono[2].count("|")
