"""End to end on the CPU: train both archs with all losses, resume, roll back a NaN, eval, render."""

from __future__ import annotations

import json
import math

import pytest
import torch

from conftest import TINY_TRAIN
from error_support import input_error
from fastev.config import load_config
from fastev.errors import TrainingError
from fastev.evaluation.novel import render_run
from fastev.evaluation.run import evaluate_run
from fastev.scene import Scene
from fastev.train.checkpoint import latest_checkpoint, load_checkpoint
from fastev.train.trainer import Trainer
from kernel_support import refused


def _cfg(*extra, presets=()):
    return load_config(list(presets), [*TINY_TRAIN, *extra])


@pytest.mark.parametrize("arch", ["hashgrid", "mlp"])
def test_two_steps_then_eval_and_render(tiny_scene, tmp_path, arch):
    # mlp runs here with all losses on too (the gradient loss on patches), not just its preset
    cfg = _cfg(f"train.arch={arch}")
    run = tmp_path / arch
    summary = Trainer(tiny_scene, cfg, run).run()
    assert summary["steps"] == 2 and summary["rollbacks"] == 0
    # set-up outside the training time, by part (so a report can say where the start-up time goes)
    assert set(summary["setup_s"]) == {"scene", "model", "prior (load or compute)", "geometry prior table"}
    assert all(v >= 0 for v in summary["setup_s"].values())
    rows = [json.loads(l) for l in (run / "log.jsonl").read_text().splitlines()]
    last = [r for r in rows if r.get("step") == 2][-1]
    for key in ("event", "grad", "geo", "total"):
        assert key in last and math.isfinite(last[key])
    # a new field's grid is not empty: every step marched samples (on CUDA it once had none)
    assert all(r["samples"] > 0 and "empty" not in r for r in rows if "samples" in r)
    assert list((run / "val").glob("*.png")) and (run / "loss.png").is_file()
    metrics = evaluate_run(run, cfg["eval"], progress=False)
    assert math.isfinite(metrics["eventnerf"]["psnr_db"]) and metrics["views"] == 1
    assert (run / "eval" / "metrics.json").is_file() and (run / "eval" / "view_000.png").is_file()
    written = render_run(run, cfg["render"], progress=False)
    assert len(written["images"]) == 2 and len(written["depth"]) == 2


@pytest.mark.parametrize("extra", [(), ("train.event.pixel_thresholds=true",)], ids=["one C", "per-pixel C"])
def test_resume_reproduces_the_next_steps(tiny_scene, tmp_path, extra):
    straight = tmp_path / "straight"
    Trainer(tiny_scene, _cfg("train.steps=4", "train.checkpoint_every=2", *extra), straight).run()
    split = tmp_path / "split"
    Trainer(tiny_scene, _cfg("train.steps=2", *extra), split).run()
    Trainer(tiny_scene, _cfg("train.steps=4", "train.checkpoint_every=2", *extra), split, resume=True).run()
    a = load_checkpoint(latest_checkpoint(straight))["model"]
    b = load_checkpoint(latest_checkpoint(split))["model"]
    assert load_checkpoint(latest_checkpoint(split))["step"] == 4
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5, msg=f"state {k} differs after resume")


def test_a_run_stopped_at_a_wall_clock_time_resumes_to_the_same_weights(tiny_scene, tmp_path, monkeypatch):
    # a time-limited job: stop_at ends the call with a checkpoint and no summary.json; --resume finishes it
    import time

    straight = tmp_path / "straight"
    Trainer(tiny_scene, _cfg("train.steps=4", "train.checkpoint_every=2"), straight).run()
    clock = [1000.0]
    monkeypatch.setattr(time, "time", lambda: clock[0])

    def tick(t: Trainer) -> None:  # the wall clock passes stop_at during step 3's callback
        if t.step == 3:
            clock[0] += 100.0

    split = tmp_path / "split"
    tr = Trainer(tiny_scene, _cfg("train.steps=4", "train.checkpoint_every=2"), split)
    summary = tr.run(callback=tick, callback_every=1, stop_at=1050.0)
    assert summary["finished"] is False and summary["steps"] == 3 and not tr.finished()
    assert not (split / "summary.json").exists() and load_checkpoint(latest_checkpoint(split))["step"] == 3
    again = Trainer(tiny_scene, _cfg("train.steps=4", "train.checkpoint_every=2"), split, resume=True)
    assert again.run()["finished"] is True and (split / "summary.json").is_file()
    a, b = (load_checkpoint(latest_checkpoint(r))["model"] for r in (straight, split))
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-4, atol=1e-5, msg=f"state {k} differs after the stop")
    # a deadline already past trains nothing and keeps the step-0 checkpoint to resume from
    none = Trainer(tiny_scene, _cfg("train.steps=4"), tmp_path / "none").run(stop_at=clock[0] - 1.0)
    assert none["steps"] == 0 and none["finished"] is False


def test_per_pixel_thresholds_learn_where_events_are_and_are_reported(tiny_scene, tmp_path):
    run = tmp_path / "pix"
    trainer = Trainer(tiny_scene, _cfg("train.event.pixel_thresholds=true", "train.event.pixel_threshold_lr=0.05"), run)
    assert trainer.true_thresholds is not None and trainer.true_thresholds.shape == (2, 24, 32)
    summary = trainer.run()
    offsets = load_checkpoint(latest_checkpoint(run))["model"]["pixel_log_c"]
    assert offsets.shape == (2, 24, 32) and torch.isfinite(offsets).all()
    seen = load_checkpoint(latest_checkpoint(run))["model"]["pixel_seen"]
    assert 0 < seen.float().mean() < 1  # only pixel-polarities some sampled window's events spoke for
    assert torch.count_nonzero(offsets[~seen]) == 0 and torch.count_nonzero(offsets[seen]) > 0
    # centred: the offsets are relative to C, which keeps the scale (their mean over the seen ones is 0)
    assert abs(float(offsets[seen].mean())) < 1e-5
    rep = summary["pixel_thresholds"]
    assert rep["seen_fraction"] == pytest.approx(float(seen.float().mean()))
    assert {"log_correlation", "rms_log_error_global", "rms_log_error_learned"} <= set(rep)
    assert (run / "thresholds.png").is_file()
    rows = [json.loads(l) for l in (run / "log.jsonl").read_text().splitlines()]
    assert all(math.isfinite(r["threshold_reg"]) for r in rows if r.get("step") in (1, 2))
    assert math.isfinite(evaluate_run(run, _cfg()["eval"], progress=False)["eventnerf"]["psnr_db"])


def test_per_pixel_thresholds_wait_for_their_start_step(tiny_scene, tmp_path):
    run = tmp_path / "later"
    Trainer(tiny_scene, _cfg("train.event.pixel_thresholds=true", "train.event.pixel_threshold_after=5"), run).run()
    offsets = load_checkpoint(latest_checkpoint(run))["model"]["pixel_log_c"]
    assert torch.count_nonzero(offsets) == 0
    rows = [json.loads(l) for l in (run / "log.jsonl").read_text().splitlines()]
    assert not any("threshold_reg" in r for r in rows)
    # a run with the per-pixel map does not resume without it (the model it builds differs)
    with input_error("model", where_has=str(run)) as e:
        Trainer(tiny_scene, _cfg("train.steps=3"), run, resume=True)
    assert "pixel_log_c" in e.value.got  # the map's weights, which the model built without it lacks


def test_a_bad_sensor_thresholds_file_fails_before_training(tiny_scene, tmp_path):
    import shutil

    import numpy as np

    scene = tmp_path / "scene"
    shutil.copytree(tiny_scene, scene)
    np.savez(scene / "sensor_thresholds.npz", threshold_pos=np.full((24, 32), 0.2), threshold_neg=np.zeros((3, 3)))
    with input_error("threshold_neg", where_ends="sensor_thresholds.npz") as e:
        Trainer(scene, _cfg("train.event.pixel_thresholds=true"), tmp_path / "run")
    assert "(3, 3)" in e.value.got  # its shape, not its values
    assert not (tmp_path / "run").exists()


def test_existing_run_needs_resume(tiny_scene, tmp_path):
    Trainer(tiny_scene, _cfg(), tmp_path / "r").run()
    with pytest.raises(FileExistsError, match="--resume"):
        Trainer(tiny_scene, _cfg(), tmp_path / "r")


def test_planted_nan_rolls_back_to_last_good_checkpoint(tiny_scene, tmp_path, monkeypatch):
    run = tmp_path / "nan"
    trainer = Trainer(tiny_scene, _cfg("train.steps=5", "train.checkpoint_every=2"), run)
    original = trainer.compute_losses
    planted = {"done": False}

    def poisoned(batch, step):
        out = original(batch, step)
        if step == 3 and not planted["done"]:
            planted["done"] = True
            out["total"] = out["total"] * float("nan")
        return out

    monkeypatch.setattr(trainer, "compute_losses", poisoned)
    summary = trainer.run()
    assert planted["done"] and summary["rollbacks"] == 1 and summary["steps"] == 5
    rows = [json.loads(l) for l in (run / "log.jsonl").read_text().splitlines()]
    rb = [r for r in rows if r.get("event") == "rollback"]
    assert rb and rb[0]["bad_step"] == 3 and rb[0]["to_step"] == 2
    state = load_checkpoint(latest_checkpoint(run))["model"]
    assert all(torch.isfinite(v).all() for v in state.values() if v.is_floating_point())


def _empty_grid(trainer, monkeypatch):
    grid = trainer.model.renderer.grid
    grid.occupied.zero_()
    grid.bitfield.zero_()
    monkeypatch.setattr(trainer.model.renderer, "update_grid", lambda step: False)  # and it stays so


def test_a_step_that_marches_no_sample_changes_nothing_and_counts(tiny_scene, tmp_path, monkeypatch):
    # an empty occupancy grid (seen on CUDA with a new field): no optimiser step, no crash
    trainer = Trainer(tiny_scene, _cfg("train.steps=1", "train.event.learn_threshold=true"), tmp_path / "e")
    _empty_grid(trainer, monkeypatch)
    before = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    trainer.run()
    assert trainer.step == 1 and trainer.empty_steps == 1
    for k, v in trainer.model.state_dict().items():
        assert torch.equal(v, before[k]), f"{k} changed on a step without samples"
    rows = [json.loads(l) for l in (tmp_path / "e" / "log.jsonl").read_text().splitlines()]
    assert [r["empty"] for r in rows if r.get("step") == 1] == [1.0]


def test_a_grid_that_stays_empty_is_an_error(tiny_scene, tmp_path, monkeypatch):
    trainer = Trainer(tiny_scene, _cfg("train.steps=100", "train.hashgrid.grid_update_every=4"), tmp_path / "e")
    _empty_grid(trainer, monkeypatch)
    with pytest.raises(TrainingError, match="17 steps in a row marched no sample"):
        trainer.run()


def test_grid_reopen_brings_an_emptied_grid_back_on_event_rays(tiny_scene, tmp_path, monkeypatch):
    # the same stuck grid with train.hashgrid.grid_reopen_opacity: the first step's rays that saw events
    # (and rendered nothing) open their cells, and the next step marches samples and trains
    trainer = Trainer(tiny_scene, _cfg("train.steps=2", "train.hashgrid.grid_reopen_opacity=0.5"), tmp_path / "e")
    _empty_grid(trainer, monkeypatch)
    trainer.run()
    rows = [json.loads(l) for l in (tmp_path / "e" / "log.jsonl").read_text().splitlines() if '"samples"' in l]
    assert rows[0]["empty"] == 1.0 and rows[0]["grid_reopened"] > 0
    assert rows[1]["samples"] > 0 and "empty" not in rows[1]
    grid = trainer.model.renderer.grid
    assert 0.0 < grid.occupancy_fraction() < 1.0
    # and off (the default), the grid stays shut: no scalar, nothing opened
    off = Trainer(tiny_scene, _cfg("train.steps=1"), tmp_path / "off")
    _empty_grid(off, monkeypatch)
    off.run()
    assert off.model.renderer.grid.occupancy_fraction() == 0.0
    assert "grid_reopened" not in (tmp_path / "off" / "log.jsonl").read_text()


@pytest.mark.parametrize("value", ["0.0", "1.5", "yes"])
def test_grid_reopen_opacity_out_of_range_is_refused(tiny_scene, tmp_path, value):
    with input_error("train.hashgrid.grid_reopen_opacity"):
        Trainer(tiny_scene, _cfg(f"train.hashgrid.grid_reopen_opacity={value}"), tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_events_only_scene_is_refused(tiny_scene, tmp_path):
    s = Scene.load(tiny_scene)
    s.trajectory, s.gt = None, None
    s.save(tmp_path / "events_only")
    with input_error("trajectory", where=str(tmp_path / "events_only")):
        Trainer(tmp_path / "events_only", _cfg(), tmp_path / "run")


def test_gradient_loss_needs_patches(tiny_scene, tmp_path):
    with input_error("train.losses.grad.weight"):
        Trainer(tiny_scene, _cfg("train.sampling.strategy=eventnerf_pixels"), tmp_path / "run")


@pytest.mark.parametrize("cap", ["0", "-1", "true", "four"])
def test_a_bad_gradient_loss_cap_fails_before_training(tiny_scene, tmp_path, cap):
    with input_error("train.losses.grad.max_flow_px"):
        Trainer(tiny_scene, _cfg(f"train.losses.grad.max_flow_px={cap}"), tmp_path / "run")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("low", ["-1", "true", "one", "4.0"])
def test_a_bad_gradient_loss_lower_bound_fails_before_training(tiny_scene, tmp_path, low):
    # 4.0: not below the default max_flow_px (4 px), so no pixel could count
    with input_error("train.losses.grad.min_flow_px"):
        Trainer(tiny_scene, _cfg(f"train.losses.grad.min_flow_px={low}"), tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_a_bad_geometry_flow_setting_fails_before_training(tiny_scene, tmp_path):
    with input_error("train.losses.geo.flow"):
        Trainer(tiny_scene, _cfg("train.losses.geo.flow=raw"), tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_a_bad_tensorboard_setting_fails_before_training(tiny_scene, tmp_path):
    with input_error("train.tensorboard", where="command line"):
        Trainer(tiny_scene, _cfg("train.tensorboard=sometimes"), tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_sample_cap_trims_the_batch_to_whole_patches(tiny_scene, tmp_path):
    # an occupancy grid that opens up under an adapted ray count must not blow up one step's samples
    free = Trainer(tiny_scene, _cfg("train.sampling.max_samples_per_step=null"), tmp_path / "free")
    full = free.train_step()
    cap = full["samples"] // 3
    capped = Trainer(tiny_scene, _cfg(f"train.sampling.max_samples_per_step={cap}"), tmp_path / "capped")
    cut = capped.train_step()
    n = capped.tcfg.sampling.patch_size
    assert 0 < cut["samples"] <= cap < full["samples"]
    assert cut["rays"] < full["rays"] and (cut["rays"] // 2) % (n * n) == 0
    assert math.isfinite(cut["total"])


def test_an_mlp_network_that_starts_empty_is_reported_with_the_seed(tiny_scene, tmp_path, monkeypatch, capsys):
    from fastev.field.mlp import MLPField

    monkeypatch.setattr(MLPField, "initial_optical_depth", lambda self: {"coarse": 0.7, "fine": 3e-7})
    trainer = Trainer(tiny_scene, _cfg("train.arch=mlp", "train.seed=4"), tmp_path / "dead")
    err = capsys.readouterr().err
    assert "train.seed=4" in err and "fine network starts with no density" in err and "coarse network" not in err
    assert trainer.init_report == {"coarse": 0.7, "fine": 3e-7}
    monkeypatch.setattr(MLPField, "initial_optical_depth", lambda self: {"coarse": 0.7, "fine": 0.5})
    Trainer(tiny_scene, _cfg("train.arch=mlp"), tmp_path / "alive")
    assert "no density" not in capsys.readouterr().err
    hashgrid = Trainer(tiny_scene, _cfg(), tmp_path / "hashgrid")
    assert hashgrid.init_report is None


def test_mlp_init_scan_reports_what_the_trainer_starts_from(tiny_scene, tmp_path):
    from tool_loader import load_tool

    mlp = [o for o in TINY_TRAIN if o.startswith("train.mlp.")]
    rows = load_tool("mlp_init_scan").scan(tiny_scene, [0, 5], mlp)
    assert [r[0] for r in rows] == [0, 5]
    for seed, coarse, fine in rows:
        trainer = Trainer(tiny_scene, load_config(["mlp"], [*TINY_TRAIN, f"train.seed={seed}"]), tmp_path / str(seed))
        assert trainer.init_report == pytest.approx({"coarse": coarse, "fine": fine}, rel=1e-6)


@pytest.mark.parametrize("value", ["0", "-1", "x", "2.5", "true"])
def test_a_bad_value_checks_every_fails_before_training(tiny_scene, tmp_path, value):
    with input_error("train.value_checks_every"):
        Trainer(tiny_scene, _cfg(f"train.value_checks_every={value}"), tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_value_checks_run_every_nth_step_and_a_nan_between_them_still_diverges(tiny_scene, tmp_path, monkeypatch):
    from fastev_kernels import value_checks_enabled
    from fastev_kernels.hash_encoding import hash_encode

    trainer = Trainer(tiny_scene, _cfg("train.steps=5", "train.value_checks_every=3"), tmp_path / "vc")
    original = trainer.compute_losses
    forward, backward = [], []

    def recorded(batch, step):
        forward.append(value_checks_enabled())
        out = original(batch, step)
        out["total"].register_hook(lambda g: backward.append(value_checks_enabled()) or g)
        return out

    monkeypatch.setattr(trainer, "compute_losses", recorded)
    summary = trainer.run()
    assert summary["steps"] == 5
    assert forward == [True, False, False, True, False] and backward == forward  # steps 0 and 3 checked

    # a NaN position on an unchecked step: the kernel's NaN features reach the loss, and the divergence
    # check sees it; on a checked step the hash encoding refuses it
    trainer = Trainer(tiny_scene, _cfg("train.steps=5", "train.value_checks_every=3"), tmp_path / "nan")
    encoding = trainer.model.field.encoding
    plant = {"on": False}

    def poisoned(positions):
        if plant["on"]:
            positions = positions.clone()
            positions[0, 0] = float("nan")
        return hash_encode(positions, encoding.table, encoding.resolutions)

    def planted(batch, step):
        plant["on"] = True
        try:
            return original_nan(batch, step)
        finally:
            plant["on"] = False

    original_nan = trainer.compute_losses
    monkeypatch.setattr(encoding, "forward", poisoned)
    monkeypatch.setattr(trainer, "compute_losses", planted)
    trainer.step = 1
    result = trainer.train_step()
    assert result["diverged"] == 1.0 and math.isnan(result["total"]) and trainer.step == 1
    trainer.step = 3
    with refused("positions"):
        trainer.train_step()


def test_a_step_reads_the_device_once_and_its_losses_not_at_all(tiny_scene, tmp_path):
    """A host read stalls a GPU step: the step's scalars come back in one copy, and the losses (event,
    gradient, geometry) wait for no value; counted on the CPU, as the GPU's run of the same code pays."""
    from fastev.timing import PHASES

    cfg = _cfg("train.steps=4", "train.val_every=0", "train.value_checks_every=1000")
    trainer = Trainer(tiny_scene, cfg, tmp_path / "run", progress=False)
    trainer.train_step()  # step 0: the kernels' value checks
    PHASES.enable(cuda=False, count=True)
    try:
        scalars = trainer.train_step()
        counts = PHASES.counts()
    finally:
        PHASES.disable()
    assert {"event", "grad", "geo", "total"} <= set(scalars) and scalars["samples"] > 0
    losses = counts["losses"]["syncs"]
    assert losses["read"] == 0 and losses["value shape"] == 0, dict(losses)
    assert losses["to device"] <= 1  # the batch's event counts


def test_the_loop_waits_for_the_device_only_before_what_reads_the_model():
    # on a GPU the loop synchronises only on these steps (and at the end): elsewhere the next step's host
    # work overlaps this step's device work
    from types import SimpleNamespace

    trainer = SimpleNamespace(tcfg=SimpleNamespace(log_every=50, val_every=0, checkpoint_every=1000))
    due = [s for s in range(1, 2001) if Trainer._reads_model(trainer, s, callback_every=300)]
    assert due == sorted({*range(50, 2001, 50), *range(300, 2001, 300), 1000, 2000})
    assert not Trainer._reads_model(trainer, 7, callback_every=0)
