"""The pixel samplers: patch probabilities (chi-square on many draws), layouts, strategies."""

import numpy as np
import pytest
import torch

from error_support import input_error
from fastev.config import load_defaults
from fastev.sampling import PixelSampler, patch_probabilities, patch_weights
from fastev.settings.core import build
from fastev.settings.train import SamplingSettings

SAMPLING = load_defaults()["train"]["sampling"]


def _settings(**over) -> SamplingSettings:
    return build(SamplingSettings, {**SAMPLING, **over}, "train.sampling")


def _sampler(ev_map: torch.Tensor, **over) -> PixelSampler:
    cfg = _settings(**over)
    cum = torch.stack([torch.zeros_like(ev_map), ev_map]).to(torch.int16)  # one window: frame 0 -> 1
    return PixelSampler(cum, torch.tensor([0]), torch.tensor([1]), cfg, torch.Generator().manual_seed(0))


def _density_sampler(cum: torch.Tensor, start: list[int], end: list[int]) -> PixelSampler:
    """density_patches over the windows ``start[i] -> end[i]`` of a [F, H, W] cumulative stream."""
    return PixelSampler(
        cum,
        torch.tensor(start),
        torch.tensor(end),
        _settings(strategy="density_patches"),
        torch.Generator().manual_seed(0),
    )


def _chi2_ok(observed: np.ndarray, expected: np.ndarray) -> bool:
    from scipy.stats import chi2

    keep = expected > 0
    stat = float((((observed - expected) ** 2)[keep] / expected[keep]).sum())
    return stat < chi2.ppf(0.999, keep.sum() - 1)


def test_linear_rule_probabilities():
    n_e = torch.tensor([0, 1, 4, 2])
    p = patch_probabilities(n_e, "linear", 1.0, [5, 25, 25, 25, 176], 2)
    torch.testing.assert_close(p, torch.tensor([1, 2, 5, 3], dtype=torch.float64) / 11)


def test_quota_rule_gives_each_class_its_share():
    n_e = torch.tensor([0, 0, 4, 4, 4, 1])
    p = patch_probabilities(n_e, "quotas", 1.0, [5, 25, 25, 25, 176], 2)
    # classes present: 0 (quota 5), 1 (25), 4 (176): shares 5/206, 25/206, 176/206 split among members
    share = {0: 5 / 206, 1: 25 / 206, 4: 176 / 206}
    for c, s in share.items():
        assert float(p[n_e == c].sum()) == pytest.approx(s)


def test_density_patches_follow_the_linear_rule_chi_square():
    pytest.importorskip("scipy")
    ev = torch.zeros(4, 4, dtype=torch.int32)
    ev[0, 0] = 1  # patch 0: 1 event pixel
    ev[0:2, 2:4] = -1  # patch 1: 4 event pixels
    ev[2, 0] = 2  # patch 2: 1
    s = _sampler(ev, strategy="density_patches", density_rule="linear", linear_offset=1.0)
    b = s.sample(4 * 20000, 1)
    corners = (b.y[::4] // 2) * 2 + b.x[::4] // 2
    observed = np.bincount(corners.numpy(), minlength=4)
    expected = np.array([2, 5, 2, 1]) / 10 * len(corners)
    assert _chi2_ok(observed, expected)


def test_patch_layout_is_patch_major_row_major():
    ev = torch.ones(6, 8, dtype=torch.int32)
    b = _sampler(ev, strategy="random_patches").sample(4 * 10, 1)
    y, x = b.y.reshape(-1, 2, 2), b.x.reshape(-1, 2, 2)
    assert torch.all(y[:, 1] == y[:, 0] + 1) and torch.all(x[:, :, 1] == x[:, :, 0] + 1)
    assert torch.all(y[:, 0, 0] % 2 == 0) and torch.all(x[:, 0, 0] % 2 == 0)
    assert b.patch_size == 2 and torch.all(b.target == 1)


def test_eventnerf_pixels_event_fraction():
    ev = torch.zeros(10, 10, dtype=torch.int32)
    ev[:, :1] = 3  # 10% of the pixels carry events
    b = _sampler(ev, strategy="eventnerf_pixels", event_fraction=0.9).sample(10000, 1)
    frac = float((b.target != 0).float().mean())
    # 90% drawn from event pixels + 10% uniform (of which 10% land on event pixels) = 0.91
    assert frac == pytest.approx(0.91, abs=0.02)
    assert b.patch_size == 0


def test_anchor_patches_contain_their_anchor_event():
    ev = torch.zeros(8, 8, dtype=torch.int32)
    ev[5, 3] = 1
    b = _sampler(ev, strategy="anchor_patches").sample(4 * 200, 1)
    hit = (b.target.reshape(-1, 4) != 0).any(dim=1)
    assert bool(hit.all())


def test_unknown_strategy_is_named():
    with input_error("train.sampling.strategy"):
        _sampler(torch.zeros(4, 4, dtype=torch.int32), strategy="nope")


def test_density_patch_table_matches_each_window_and_targets_are_its_counts():
    """The per-window table of event pixels per patch (counted once at set-up, odd image sizes
    cropped to whole patches) equals the count from each window's own frame difference, and the
    drawn pixels carry that window's net polarity."""
    g = torch.Generator().manual_seed(3)
    steps = torch.randint(-1, 2, (6, 7, 9), generator=g) * (torch.rand(6, 7, 9, generator=g) < 0.3)
    cum = torch.cumsum(steps, 0).to(torch.int16)
    start, end = torch.tensor([0, 1, 2, 0]), torch.tensor([5, 3, 4, 1])
    s = PixelSampler(cum, start, end, _settings(strategy="density_patches"), torch.Generator().manual_seed(0))
    for w in range(4):
        ev = s.window_events(w)
        direct = (ev[:6, :8] != 0).int().reshape(3, 2, 4, 2).sum(dim=(1, 3)).flatten()
        assert torch.equal(s._counts[w].int(), direct)
    b = s.sample(4 * 50, 4)
    for w in range(4):
        sel = b.window == w
        assert torch.equal(b.target[sel], s.window_events(w)[b.y[sel], b.x[sel]].float())


def test_density_patches_refuse_patches_too_large_for_the_count_table():
    ev = torch.zeros(32, 32, dtype=torch.int32)
    with input_error("train.sampling.patch_size"):
        _sampler(ev, strategy="density_patches", patch_size=16)  # 256 pixels: more than uint8 counts
    assert _sampler(ev, strategy="random_patches", patch_size=16).sample(256, 1).patch_size == 16


def test_the_ray_budget_rounds_to_whole_patches_and_adapts_only_where_the_model_marches_first():
    from fastev.config import load_settings
    from fastev.train.ray_budget import RayBudget

    sampling = load_settings(
        [], ["train.sampling.rays_per_step=1000", "train.sampling.patch_size=3", "train.sampling.target_samples=6000"]
    ).train.sampling
    budget = RayBudget(sampling, windows_per_step=2, adapts=True)
    assert budget.n_pixels() == 990  # whole 3 x 3 patches of 2 windows: 18 pixels a quantum
    budget.update(n_samples=60000, n_pixels=1000)  # 30 samples a ray: far above the target, down at once
    assert budget.rays_per_step == 256  # 6000 / 60 = 100 wanted, at least 256
    budget.update(n_samples=512, n_pixels=256)  # 1 sample a ray: 3000 wanted, approached by a tenth
    assert budget.rays_per_step == int(0.9 * 256 + 0.1 * 3000)
    fixed = RayBudget(sampling, windows_per_step=2, adapts=False)  # the MLP renders without marching first
    fixed.update(n_samples=60000, n_pixels=1000)
    assert fixed.rays_per_step == 1000


def test_batched_patch_weights_are_each_rows_own_probabilities():
    """patch_weights weighs a step's windows in one call; each row, normalised, is that window's
    patch_probabilities, for both rules, an all-empty window included (uniform under linear, offset 0)."""
    g = torch.Generator().manual_seed(0)
    rows = torch.randint(0, 5, (3, 12), generator=g).to(torch.uint8)
    rows[2] = 0
    for rule, offset in (("linear", 1.0), ("linear", 0.0), ("quotas", 1.0)):
        w = patch_weights(rows, rule, offset, [5, 25, 25, 25, 176], 2)
        for r in range(3):
            torch.testing.assert_close(
                w[r] / w[r].sum(), patch_probabilities(rows[r], rule, offset, [5, 25, 25, 25, 176], 2)
            )
    torch.testing.assert_close(patch_weights(rows, "linear", 0.0, [], 2)[2], torch.ones(12, dtype=torch.float64))


def test_density_patches_of_several_windows_follow_each_windows_rule_chi_square():
    """Drawn for all windows of a step at once, each window's patches still follow its own counts
    (chi-square per window), and each pixel's target is its own window's count."""
    pytest.importorskip("scipy")
    frames = torch.zeros(3, 4, 4, dtype=torch.int16)
    frames[1, 0, 0] = 1  # window 0 (frames 0 -> 1): patch 0 holds 1 event pixel
    frames[2] = frames[1]
    frames[2, 2:4, 2:4] = -1  # window 1 (frames 1 -> 2): patch 3 holds 4
    s = _density_sampler(frames, [0, 1], [1, 2])
    s.gen.manual_seed(1)
    wins, per = torch.tensor([0, 1, 1]), 4 * 6000
    win, y, x, target = s._density_batch(wins, per)
    assert len(win) == 3 * per and torch.equal(win[:per], torch.zeros(per, dtype=torch.long))
    expected = {0: np.array([2, 1, 1, 1]) / 5, 1: np.array([1, 1, 1, 5]) / 8}
    for w, share in expected.items():
        sel = win == w
        corners = ((y[sel][::4] // 2) * 2 + x[sel][::4] // 2).numpy()
        assert _chi2_ok(np.bincount(corners, minlength=4), share * len(corners))
        assert torch.equal(target[sel], (frames[w + 1].int() - frames[w].int())[y[sel], x[sel]])


def test_density_patches_of_a_non_contiguous_cumulative_stream():
    """A cumulative stream handed over as a strided view (e.g. cropped) is drawn from as its values say."""
    g = torch.Generator().manual_seed(5)
    full = torch.cumsum(torch.randint(-1, 2, (4, 6, 10), generator=g), 0).to(torch.int16)
    cum = full[:, :, 2:8]  # [4, 6, 6], not contiguous
    assert not cum.is_contiguous()
    s = _density_sampler(cum, [0, 1], [3, 2])
    b = s.sample(4 * 40, 2)
    for w in range(2):
        sel = b.window == w
        assert torch.equal(b.target[sel], s.window_events(w)[b.y[sel], b.x[sel]].float())
