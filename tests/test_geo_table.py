"""The geometry loss's table of the de-rotated inverse distance (fastev.losses.inverse_distance_table): what a
step gathers equals flow_inverse_distance on the same rays, up to a scale per window and float16 rounding."""

from __future__ import annotations

import math

import pytest
import torch

from conftest import TINY_TRAIN
from fastev.losses import flow_inverse_distance, inverse_distance_table

FX, FY = 40.0, 36.0
H, WD = 5, 7  # the centre pixel (2, 3) looks straight ahead


def _turn(angle: float, axis: int) -> torch.Tensor:
    """[3, 3] rotation by ``angle`` (radians) about camera axis ``axis``."""
    i, j = [k for k in range(3) if k != axis]
    R = torch.eye(3)
    R[i, i] = R[j, j] = math.cos(angle)
    R[i, j], R[j, i] = -math.sin(angle), math.sin(angle)
    return R


def _pose(R: torch.Tensor, c) -> torch.Tensor:  # [3, 3] rotation, camera centre (metres)
    """[4, 4] camera-to-world."""
    P = torch.eye(4)
    P[:3, :3], P[:3, 3] = R, torch.tensor(c, dtype=torch.float32)
    return P


def _case():
    """Four windows: a turn with a sideways step; a step straight ahead (the centre pixel is its epipole); a
    pure turn (nothing said about depth anywhere); a step 5000 times shorter than the first window's.
    Returns (flow [4, H, WD, 2] float16, dirs [H, WD, 3], start poses [4, 4, 4], end poses [4, 4, 4])."""
    g = torch.Generator().manual_seed(0)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(WD, dtype=torch.float32), indexing="ij")
    dirs = torch.nn.functional.normalize(torch.stack([(u - 3) / FX, (v - 2) / FY, torch.ones_like(u)], -1), dim=-1)
    start = torch.stack([_pose(_turn(0.1 * k, 1), [0.1 * k, 0.0, 0.0]) for k in range(4)])
    moves = [(_turn(0.03, 1), [0.05, 0.01, 0.0]), (torch.eye(3), [0.0, 0.0, 0.1])]
    moves += [(_turn(0.02, 0), [0.0, 0.0, 0.0]), (torch.eye(3), [1e-5, 0.0, 0.0])]
    end = torch.stack([s @ _pose(R, c) for s, (R, c) in zip(start, moves)])
    flow = (torch.randn(4, H, WD, 2, generator=g) * 2).half()
    return flow, dirs, start, end


def _by_window(flow, dirs, start, end) -> torch.Tensor:
    """[W, H, WD] flow_inverse_distance of each window's pixels as one batch (the batch's rule, one window)."""
    P = H * WD
    rows = [
        flow_inverse_distance(f.reshape(P, 2).float(), dirs.reshape(P, 3), s.expand(P, 4, 4), e.expand(P, 4, 4), FX, FY)
        for f, s, e in zip(flow, start, end)
    ]
    return torch.stack(rows).reshape(-1, H, WD)


def test_the_table_is_the_functions_value_per_window_scaled_with_its_nans():
    flow, dirs, start, end = _case()
    table = inverse_distance_table(flow, dirs, start, end, FX, FY)
    assert table.shape == (4, H, WD) and table.dtype == torch.float16
    want = _by_window(flow, dirs, start, end)
    assert bool(want[1, 2, 3].isnan()) and int(want[1].isnan().sum()) == 1  # the epipole ray only
    assert bool(want[2].isnan().all())  # a pure turn
    assert torch.equal(table.isnan(), want.isnan())
    got = table.float()
    for w in (0, 1, 3):
        top = want[w].nan_to_num(0.0).max()
        assert float(top) > 0 and float(got[w].nan_to_num(0.0).max()) == 1.0
        torch.testing.assert_close(got[w], want[w] / top, rtol=2**-10, atol=2**-24, equal_nan=True)
    # the step's lookup: one gather at window * H * WD + pixel, as the objective does
    win, y, x = torch.tensor([0, 1, 1, 3, 2]), torch.tensor([0, 2, 4, 1, 3]), torch.tensor([6, 3, 0, 5, 2])
    cell = (y * WD + x).add(win, alpha=H * WD)
    gathered = table.reshape(-1).index_select(0, cell).float()
    torch.testing.assert_close(gathered, got[win, y, x], rtol=0, atol=0, equal_nan=True)


def test_a_window_with_a_short_step_is_not_left_out_by_another_windows_larger_one():
    # the epipole's rule is the window's own: pooled with window 0, window 3's |g| is below 1e-3 of the largest
    flow, dirs, start, end = _case()
    table = inverse_distance_table(flow, dirs, start, end, FX, FY)
    assert not bool(table[3].isnan().any())
    P = H * WD
    pooled = flow_inverse_distance(
        flow[[0, 3]].reshape(2 * P, 2).float(),
        dirs.reshape(1, P, 3).expand(2, P, 3).reshape(2 * P, 3),
        start[[0, 3]].repeat_interleave(P, 0),
        end[[0, 3]].repeat_interleave(P, 0),
        FX,
        FY,
    )
    assert bool(pooled[P:].isnan().all())  # the batch's rule


@pytest.mark.parametrize("windows_per_chunk", [1, 3])
def test_chunks_give_the_table_of_one_chunk(windows_per_chunk):
    flow, dirs, start, end = _case()
    whole = inverse_distance_table(flow, dirs, start, end, FX, FY)
    chunked = inverse_distance_table(flow, dirs, start, end, FX, FY, chunk_rays=windows_per_chunk * H * WD)
    assert torch.equal(whole.nan_to_num(-1.0), chunked.nan_to_num(-1.0))


def _data(tiny_scene, *overrides):
    from fastev.config import Config, load_config
    from fastev.train.data import build_training_data, open_training_scene

    cfg = Config.from_dict(load_config([], [*TINY_TRAIN, *overrides]))
    scene = open_training_scene(tiny_scene, cfg.train)
    return scene, build_training_data(scene, tiny_scene, cfg, torch.device("cpu"), progress=False)


def test_the_training_data_has_the_table_only_for_the_derotated_geometry_loss(tiny_scene):
    scene, data = _data(tiny_scene)  # the defaults: geo.flow derotated, geo.weight > 0
    W = len(data.start_frames)
    assert data.geo_table.shape == (W, scene.camera.height, scene.camera.width)
    poses = data.poses
    want = inverse_distance_table(
        data.flow, data.dirs_cam, poses[data.start_frames], poses[data.end_frames], scene.camera.fx, scene.camera.fy
    )
    assert torch.equal(data.geo_table.nan_to_num(-1.0), want.nan_to_num(-1.0))
    assert float(data.geo_table.nan_to_num(0.0).max()) == 1.0
    assert data.setup_s["geometry prior table"] >= 0
    for off in ("train.losses.geo.weight=0", "train.losses.geo.flow=magnitude"):
        _, other = _data(tiny_scene, off)
        assert other.flow is not None and other.geo_table is None, off


def test_a_step_gathers_the_table_or_takes_the_flows_norm(tiny_scene, tmp_path):
    from fastev.config import load_config
    from fastev.train.trainer import Trainer

    for mode in ("derotated", "magnitude"):
        cfg = load_config([], [*TINY_TRAIN, "train.val_every=0", f"train.losses.geo.flow={mode}"])
        objective = Trainer(tiny_scene, cfg, tmp_path / mode, progress=False).objective
        data = objective.data
        win, pixel = torch.tensor([0, 2, 1]), torch.tensor([5, 100, 700])
        cell = pixel + win * data.dirs_cam.shape[0] * data.dirs_cam.shape[1]
        flow = objective._flow_at(cell)
        torch.testing.assert_close(flow, data.flow.reshape(len(data.start_frames), -1, 2)[win, pixel].float())
        got = objective._geo_signal(flow, cell)
        if mode == "magnitude":
            assert torch.equal(got, flow.norm(dim=-1))
        else:
            want = data.geo_table.reshape(len(data.start_frames), -1)[win, pixel].float()
            assert torch.equal(got.nan_to_num(-1.0), want.nan_to_num(-1.0))
