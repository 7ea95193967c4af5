"""The refractory-aware event loss: which events are rate-limited, the windows they mark, the bound."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from conftest import TINY_SIM, TINY_TRAIN
from error_support import input_error
from fastev.config import load_config, load_settings
from fastev.losses import event_loss
from fastev.sampling import PixelSampler
from fastev.scene.events import EventStream
from fastev.scene.refractory import pixel_gap_facts, rate_limited_events, scene_refractory_s
from fastev.train.trainer import Trainer


def _stream(x, y, t, p):
    return EventStream.from_arrays(x, y, t, p, width=4, height=3, sort=True)


def test_close_pairs_of_one_pixel_are_marked_both_ends():
    # pixel (0, 0): events at 0, 0.6 ms (close with tau 0.5 ms, slack 2), then 5 ms (far);
    # pixel (1, 0): one event at 0.3 ms, close in time to pixel (0, 0)'s but another pixel
    ev = _stream([0, 1, 0, 0], [0, 0, 0, 0], [0.0, 0.0003, 0.0006, 0.005], [1, 1, -1, 1])
    flags = rate_limited_events(ev, 0.0005, 2.0)
    by_time = dict(zip(ev.t.tolist(), flags.tolist()))
    assert by_time == {0.0: True, 0.0003: False, 0.0006: True, 0.005: False}
    # slack 1: 0.6 ms is not closer than 0.5 ms, nothing is marked
    assert not rate_limited_events(ev, 0.0005, 1.0).any()
    with pytest.raises(ValueError):
        rate_limited_events(ev, 0.0, 2.0)
    with pytest.raises(ValueError):
        rate_limited_events(ev, 0.0005, 0.5)


def test_marked_events_count_per_window_through_the_weighted_cumulative_sum():
    ev = _stream([2, 2, 2, 3], [1, 1, 1, 2], [0.1, 0.2, 0.2004, 0.3], [1, 1, 1, -1])
    flags = rate_limited_events(ev, 0.001, 1.0)
    assert flags.tolist() == [False, True, True, False]
    cum = ev.cumulative_at(np.array([0.0, 0.15, 0.25, 0.35]), weights=flags)
    assert cum[:, 1, 2].tolist() == [0, 0, 2, 2] and cum[:, 2, 3].tolist() == [0, 0, 0, 0]
    # without weights: the signed polarity sum, as before
    assert ev.cumulative_at(np.array([0.35]))[0, 1, 2] == 3
    with pytest.raises(ValueError, match="weights"):
        ev.cumulative_at(np.array([0.35]), weights=flags[:2])


def test_the_sampler_says_which_pixel_windows_hold_a_marked_event():
    F, H, W = 3, 4, 4
    cum = torch.zeros(F, H, W, dtype=torch.int16)
    cum[1:, 1, 2] = 2  # two events at (1, 2) between frames 0 and 1
    lim = torch.zeros_like(cum)
    lim[1:, 1, 2] = 1  # one of them rate-limited
    cfg = load_settings([], ["train.sampling.strategy=random_patches"]).train.sampling
    s = PixelSampler(
        cum,
        torch.tensor([0, 1]),
        torch.tensor([1, 2]),
        cfg,
        torch.Generator().manual_seed(0),
        limited_cumulative=lim,
    )
    batch = s.sample(64, 2)
    expect = (batch.window == 0) & (batch.y == 1) & (batch.x == 2)
    assert torch.equal(batch.limited, expect)
    assert batch.head(5).limited.tolist() == batch.limited[:5].tolist()
    # without the cumulative count of marked events the batches carry none
    plain = PixelSampler(
        cum,
        torch.tensor([0, 1]),
        torch.tensor([1, 2]),
        cfg,
        torch.Generator().manual_seed(0),
    )
    assert plain.sample(64, 2).limited is None


def test_a_bounded_window_is_penalised_only_for_falling_short():
    log_start = torch.zeros(5)
    log_end = torch.tensor([0.9, 0.3, -0.9, -0.3, 0.4], requires_grad=True)
    target = torch.tensor([0.5, 0.5, -0.5, -0.5, 0.0])
    bound = torch.tensor([True, True, True, True, True])
    loss = event_loss(log_start, log_end, target, bound)
    # rows 0 and 2 overshoot in the target's direction (lost crossings could explain it): no penalty;
    # rows 1 and 3 fall short by 0.2; row 4 (no net polarity) keeps the full loss
    assert float(loss.detach()) == pytest.approx((0.04 + 0.04 + 0.16) / 5)
    loss.backward()
    assert log_end.grad[0] == 0 and log_end.grad[2] == 0 and log_end.grad[1] < 0 < log_end.grad[3]
    # unbounded rows: EventNeRF's MSE, as without the mask
    free = torch.zeros(5, dtype=torch.bool)
    assert float(event_loss(log_start, log_end, target, free)) == pytest.approx(
        float(event_loss(log_start, log_end, target))
    )


def test_the_period_comes_from_the_setting_or_the_scene():
    assert scene_refractory_s(None, {}, "s") is None
    assert scene_refractory_s(0.001, {}, "s") == 0.001
    assert scene_refractory_s("scene", {"refractory_period_s": 2e-4}, "s") == 2e-4
    assert scene_refractory_s("scene", {"generator": {"refractory": 5e-4}}, "s") == 5e-4
    assert scene_refractory_s("scene", {"generator": {"refractory": 0.0}}, "s") is None
    with input_error("extra.refractory_period_s", where="/x/scene.yaml"):
        scene_refractory_s("scene", {}, "/x/scene.yaml")


@pytest.fixture(scope="module")
def refractory_scene(tmp_path_factory):
    from fastev.sim.simulate import simulate

    out = tmp_path_factory.mktemp("scenes") / "refractory"
    cfg = load_config([], [f"simulate.{o}" for o in TINY_SIM] + ["simulate.events.refractory=0.002"])
    simulate(cfg["simulate"], out, progress=False)
    return out


def test_training_with_the_scene_period_reports_what_it_marked(refractory_scene, tmp_path):
    run = tmp_path / "run"
    summary = Trainer(refractory_scene, load_config([], [*TINY_TRAIN, "train.event.refractory_s=scene"]), run).run()
    rep = summary["refractory"]
    assert rep["refractory_s"] == 0.002 and rep["slack"] == 2.0
    assert 0 < rep["rate_limited_event_share"] < 1
    assert json.loads((run / "summary.json").read_text())["refractory"] == rep


@pytest.mark.parametrize("value", ["0", "-1", "true", "fast"])
def test_a_bad_refractory_setting_fails_before_training(tiny_scene, tmp_path, value):
    with input_error("train.event.refractory_s", where="command line"):
        Trainer(tiny_scene, load_config([], [*TINY_TRAIN, f"train.event.refractory_s={value}"]), tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_the_scene_period_of_a_scene_that_records_none_fails_before_training(tiny_scene, tmp_path):
    import shutil

    import yaml

    scene = tmp_path / "scene"
    shutil.copytree(tiny_scene, scene)
    doc = yaml.safe_load((scene / "scene.yaml").read_text())
    doc["extra"].pop("generator", None)
    (scene / "scene.yaml").write_text(yaml.safe_dump(doc))
    with input_error("extra.refractory_period_s", where=str(scene / "scene.yaml")):
        Trainer(scene, load_config([], [*TINY_TRAIN, "train.event.refractory_s=scene"]), tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_pixel_gaps_are_between_successive_events_of_one_pixel():
    ev = _stream([0, 1, 0, 0], [0, 0, 0, 0], [0.0, 0.0003, 0.0006, 0.005], [1, 1, -1, 1])
    g = pixel_gap_facts(ev)
    assert g["pairs"] == 2 and g["min_s"] == pytest.approx(0.0006)
    assert pixel_gap_facts(_stream([0, 1], [0, 0], [0.0, 0.1], [1, 1])) is None  # no pixel fires twice


def test_inspect_shows_the_floor_a_refractory_period_puts_under_the_gaps(refractory_scene):
    from fastev.scene.inspect import format_summary, inspect_scene

    info = inspect_scene(refractory_scene, image=False)
    assert info["pixel_gaps"]["min_s"] >= 0.002 - 1e-9 and info["refractory_period_s"] == 0.002
    assert "refractory period recorded: 2 ms" in format_summary(info)
    # a period that is no number is shown as such, not a crash of the summary
    assert "not a number of seconds" in format_summary({**info, "refractory_period_s": "fast"})


def test_a_recorded_period_that_is_no_number_is_named():
    with input_error("extra.generator.refractory", where="/x/scene.yaml"):
        scene_refractory_s("scene", {"generator": {"refractory": "fast"}}, "/x/scene.yaml")
    with input_error("extra.refractory_period_s", where="/x/scene.yaml"):
        scene_refractory_s("scene", {"refractory_period_s": -1.0}, "/x/scene.yaml")
