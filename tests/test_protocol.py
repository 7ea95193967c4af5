"""The evaluation protocol (EventNeRF metric/main.py) on synthetic images with known answers."""
import numpy as np
import pytest

from fastev.config import load_defaults
from fastev.evaluation.protocol import apply_affine, depth_errors, evaluate_images, fit_affine, psnr

EVAL = load_defaults()["eval"]
rng = np.random.default_rng(0)


def _f(v):
    return np.log(v ** 2.2 + 0.1)


def _g(y):
    return np.maximum(0, np.exp(y) - 0.1) ** (1 / 2.2)


def test_exact_affine_map_in_log_space_scores_perfectly():
    gt = rng.uniform(0.05, 1.0, (3, 16, 20))
    pred = _g((_f(gt) - 0.2) / 1.5)  # an exact affine map of the ground truth in log space
    m, mapped = evaluate_images(pred, gt, EVAL)
    assert m["eventnerf"]["psnr_db"] > 100
    assert m["eventnerf"]["fit"]["A"][0] == pytest.approx(1.5, rel=1e-6)
    assert m["eventnerf"]["fit"]["B"][0] == pytest.approx(0.2, abs=1e-6)
    assert m["eventnerf"]["ssim"] == pytest.approx(1.0, abs=1e-6)
    assert m["raw"]["psnr_db"] < 40  # the raw prediction really was off
    np.testing.assert_allclose(mapped["eventnerf"], gt, atol=1e-6)


def test_per_channel_fit_pools_views():
    gt = rng.uniform(0.05, 1.0, (2, 8, 8, 3))
    a, b = np.array([1.2, 1.0, 2.0]), np.array([-0.1, -0.2, 0.3])  # keeps g() invertible on [0, 1]
    pred = _g((_f(gt) - b) / a)
    fit = fit_affine(pred, gt)
    np.testing.assert_allclose(fit.A, a, rtol=1e-6)
    np.testing.assert_allclose(fit.B, b, atol=1e-6)
    np.testing.assert_allclose(apply_affine(pred, fit), gt, atol=1e-6)


def test_psnr_known_value():
    gt = np.zeros((4, 4))
    assert psnr(gt + 0.1, gt) == pytest.approx(20.0)


def test_lpips_never_invented():
    m, _ = evaluate_images(rng.uniform(0, 1, (1, 8, 8)), rng.uniform(0, 1, (1, 8, 8)), EVAL)
    v = m["eventnerf"]["lpips"]
    assert isinstance(v, float) or v.startswith("not available")


def test_depth_errors_inside_mask():
    gt = np.full((1, 2, 2), 2.0)
    gt[0, 0, 0] = 0  # background
    pred = np.array([[[9.0, 3.0], [2.0, 2.0]]])
    e = depth_errors(pred, gt)
    assert e["pixels"] == 3
    assert e["abs_rel"] == pytest.approx((0.5 + 0 + 0) / 3)
    assert e["rmse_m"] == pytest.approx(np.sqrt(1 / 3))
