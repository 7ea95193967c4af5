"""The evaluation protocol (EventNeRF metric/main.py) on synthetic images with known answers."""

import numpy as np
import pytest

from fastev.config import load_defaults
from fastev.evaluation.protocol import apply_affine, depth_errors, evaluate_images, fit_affine, lpips_status, psnr

EVAL = load_defaults()["eval"]
rng = np.random.default_rng(0)


def _f(v):
    return np.log(v**2.2 + 0.1)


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
    if lpips_status() is None:  # the package and its weights are there: a real distance
        assert isinstance(v, float) and 0.0 < v < 2.0
    else:  # never a number without the network
        assert isinstance(v, str) and v.startswith("not available")


def test_depth_errors_inside_mask():
    gt = np.full((1, 2, 2), 2.0)
    gt[0, 0, 0] = 0  # background
    pred = np.array([[[9.0, 3.0], [2.0, 2.0]]])
    e = depth_errors(pred, gt)
    assert e["pixels"] == 3
    assert e["abs_rel"] == pytest.approx((0.5 + 0 + 0) / 3)
    assert e["rmse_m"] == pytest.approx(np.sqrt(1 / 3))


@pytest.mark.parametrize("shape", [(24, 32), (31, 17, 3), (7, 9, 1)])
def test_ssim_matches_skimage(shape):
    skm = pytest.importorskip("skimage.metrics")
    from fastev.evaluation.protocol import ssim_image

    rng = np.random.default_rng(len(shape))
    gt = rng.random(shape)
    pred = np.clip(gt * 0.7 + 0.2 * rng.random(shape), 0, 1)
    kw = {"channel_axis": -1} if len(shape) == 3 else {}
    want = skm.structural_similarity(gt, pred, data_range=1.0, **kw)
    assert ssim_image(pred, gt) == pytest.approx(want, abs=1e-10)
    assert ssim_image(gt, gt) == pytest.approx(1.0, abs=1e-12)


def test_ssim_refuses_tiny_or_mismatched_images():
    from fastev.evaluation.protocol import ssim_image

    with pytest.raises(ValueError, match="at least 7"):
        ssim_image(np.zeros((5, 9)), np.zeros((5, 9)))
    with pytest.raises(ValueError, match="differ"):
        ssim_image(np.zeros((8, 9)), np.zeros((9, 8)))
