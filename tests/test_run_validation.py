"""Bad run folders, checkpoints and resumes: one clear error naming the file, the field and what was
expected, and nothing half-written left behind (no NaN on disk, no stray run folder)."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import pytest
import torch
import yaml

from conftest import TINY_TRAIN
from error_support import input_error
from fastev.cli import main
from fastev.config import load_config
from fastev.errors import TrainingError
from fastev.evaluation.novel import render_run
from fastev.evaluation.run import evaluate_run
from fastev.train.checkpoint import latest_checkpoint, list_checkpoints, load_checkpoint, save_checkpoint
from fastev.train.scalar_log import ScalarLog
from fastev.train.trainer import Trainer

FAST = [*TINY_TRAIN, "train.val_every=0", "train.tensorboard=false"]  # 2 steps, checkpoints at 0 and 2


def _cfg(*extra):
    return load_config([], [*FAST, *extra])


@pytest.fixture(scope="module")
def base_run(tiny_scene, tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("runs") / "base"
    Trainer(tiny_scene, _cfg(), run).run()
    assert [p.name for p in list_checkpoints(run)] == ["step_0000000.pt", "step_0000002.pt"]
    return run


@pytest.fixture
def run(base_run, tmp_path) -> Path:
    out = tmp_path / "run"
    shutil.copytree(base_run, out)
    return out


def _snapshot(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` and a hash of its bytes (to show a refused call changed nothing)."""
    return {
        str(p.relative_to(folder)): hashlib.sha1(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _edit_config(run: Path, **train) -> None:
    """Set ``train.<dotted key>`` entries (``__`` for the dots) in a run's config.yaml."""
    doc = yaml.safe_load((run / "config.yaml").read_text())
    for key, value in train.items():
        d = doc["config"]["train"]
        *parents, leaf = key.split("__")
        for p in parents:
            d = d[p]
        d[leaf] = value
    (run / "config.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))


def _eval_and_render_refuse(run: Path, field: str, where: Path | None = None, got_has: tuple[str, ...] = ()) -> None:
    """evaluate_run and render_run both raise an InputError naming ``field`` of ``where`` (the run's
    config.yaml unless given), whose got holds each of ``got_has`` (what differs, for the user to act
    on), and write no output folder."""
    cfg = _cfg()
    for call, out in (
        (lambda: evaluate_run(run, cfg["eval"], progress=False), "eval"),
        (lambda: render_run(run, cfg["render"], progress=False), "render"),
    ):
        with input_error(field, where=str(where or run / "config.yaml")) as e:
            call()
        for needle in got_has:
            assert needle in e.value.got, (needle, str(e.value))
        assert not (run / out).exists()


def _strict_json_lines(path: Path) -> list[dict]:
    def no_constant(name):
        raise AssertionError(f"{path} holds {name}, which is not JSON")

    return [json.loads(line, parse_constant=no_constant) for line in path.read_text().splitlines() if line.strip()]


# ---------------------------------------------------------------- 1. a checkpoint that does not fit the config
def test_a_checkpoint_of_another_arch_or_size_is_refused_naming_it(run):
    ck = latest_checkpoint(run)
    _edit_config(run, arch="mlp")
    _eval_and_render_refuse(
        run, "model", ck, ("missing key(s)", "unexpected key(s)", "train.arch hashgrid (config mlp)")
    )
    _edit_config(run, arch="hashgrid", hashgrid__log2_table_size=13)
    _eval_and_render_refuse(
        run,
        "model",
        ck,
        ("renderer.field.encoding.table [4, 4096, 2]", "[4, 8192, 2]", "train.hashgrid.log2_table_size 12 (config 13)"),
    )


def test_a_config_edit_of_a_size_kept_in_a_buffer_is_refused(run):
    """finest_resolution changes no tensor shape, only the levels' resolutions buffer: the checkpoint's
    values would load over the config's without a word."""
    ck = latest_checkpoint(run)
    finest = yaml.safe_load((run / "config.yaml").read_text())["config"]["train"]["hashgrid"]["finest_resolution"]
    _edit_config(run, hashgrid__finest_resolution=2 * finest)
    _eval_and_render_refuse(
        run,
        "model",
        ck,
        ("renderer.field.encoding.resolutions", f"train.hashgrid.finest_resolution {finest} (config {2 * finest})"),
    )


def test_a_checkpoint_with_an_edited_tensor_shape_is_refused(run):
    ck = latest_checkpoint(run)
    state = torch.load(ck, weights_only=False)
    state["model"]["renderer.field.density_net.0.weight"] = torch.zeros(3, 5)
    torch.save(state, ck)
    _eval_and_render_refuse(run, "model", ck, ("renderer.field.density_net.0.weight [3, 5]", "[64, 8]"))


def test_resume_with_other_model_settings_is_refused_and_changes_nothing(tiny_scene, run, capsys):
    before = _snapshot(run)
    with input_error("model", where_ends="step_0000002.pt") as e:
        Trainer(tiny_scene, _cfg("train.steps=4", "train.hashgrid.log2_table_size=13"), run, resume=True)
    assert "train.hashgrid.log2_table_size 12 (config 13)" in e.value.got
    assert (
        main(
            [
                "train",
                str(tiny_scene),
                *FAST,
                "train.steps=4",
                "--out",
                str(run),
                "--resume",
                "--arch",
                "mlp",
                "--quiet",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err
    assert "step_0000002.pt: field model:" in err and "train.arch hashgrid (config mlp)" in err
    assert "Traceback" not in err
    assert _snapshot(run) == before


# ---------------------------------------------------------------- 2. non-finite weights
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_checkpoint_with_non_finite_weights_is_refused(tiny_scene, run, bad):
    ck = latest_checkpoint(run)
    state = torch.load(ck, weights_only=False)
    state["model"]["renderer.field.density_net.0.weight"][0, 0] = bad
    torch.save(state, ck)
    _eval_and_render_refuse(run, "model.renderer.field.density_net.0.weight", ck)
    before = _snapshot(run)
    with input_error("model.renderer.field.density_net.0.weight", where=str(ck)):
        Trainer(tiny_scene, _cfg("train.steps=4"), run, resume=True)
    assert _snapshot(run) == before


def test_the_trainer_never_writes_non_finite_weights(tiny_scene, run, tmp_path):
    state = load_checkpoint(latest_checkpoint(run))
    state["model"]["log_c"] = torch.tensor(float("nan"))
    with pytest.raises(TrainingError, match="refusing to write .*step_0000007.pt: weight log_c is not finite"):
        save_checkpoint(tmp_path / "other", 7, state, keep=2)
    assert not list_checkpoints(tmp_path / "other")
    # weights that turn NaN in an optimiser step (a finite loss) are rolled back before a checkpoint is written
    trainer = Trainer(tiny_scene, _cfg("train.steps=2"), tmp_path / "poisoned")
    original, planted = trainer.train_step, []

    def poisoning_step():
        out = original()
        if trainer.step == 2 and not planted:
            planted.append(1)
            with torch.no_grad():
                trainer.model.field.density_net[0].weight.fill_(float("nan"))
        return out

    trainer.train_step = poisoning_step
    summary = trainer.run()
    assert planted and summary["rollbacks"] == 1 and summary["steps"] == 2
    for ck in list_checkpoints(tmp_path / "poisoned"):
        load_checkpoint(ck)  # each one finite (refused otherwise)
    rows = _strict_json_lines(tmp_path / "poisoned" / "log.jsonl")
    assert any(r.get("event") == "rollback" and "density_net.0.weight not finite" in r.get("reason", "") for r in rows)


# ---------------------------------------------------------------- 3. invalid YAML in config.yaml
def test_invalid_yaml_in_the_run_config_is_named_by_eval_render_and_resume(tiny_scene, run, capsys):
    (run / "config.yaml").write_text("scene: [unclosed\n")
    _eval_and_render_refuse(run, "yaml", got_has=("line 2, column 1",))
    before = _snapshot(run)
    for argv in (
        ["eval", str(run), "--quiet"],
        ["render", str(run), "--quiet"],
        ["train", str(tiny_scene), *FAST, "train.steps=4", "--out", str(run), "--resume", "--quiet"],
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "config.yaml: field yaml: expected valid YAML" in err and "Traceback" not in err, err
    assert _snapshot(run) == before and (run / "config.yaml").read_text() == "scene: [unclosed\n"


# ---------------------------------------------------------------- 4. divergence: no NaN on disk, no stray folder
def test_the_scalar_log_writes_non_finite_numbers_as_null(tmp_path):
    written = []

    class Writer:
        def add_scalar(self, tag, value, step):
            written.append(tag)

        def flush(self):
            pass

        def close(self):
            pass

    log = ScalarLog(tmp_path, writer=Writer())
    log.write({"step": 1, "total": float("nan"), "event": float("inf"), "geo": -float("inf"), "grad": 0.5})
    log.write({"event": "rollback", "bad_step": 1, "loss": float("nan"), "to_step": 0})
    rows = _strict_json_lines(tmp_path / "log.jsonl")
    assert rows[0] == {"step": 1, "total": None, "event": None, "geo": None, "grad": 0.5}
    assert rows[1]["loss"] is None
    assert written == ["train/grad", "event/bad_step", "event/to_step"]  # TensorBoard skips them


def _diverging(monkeypatch):
    """Every step's loss is NaN from now on."""
    original = Trainer.compute_losses

    def nan_losses(self, batch, step):
        out = original(self, batch, step)
        out["total"] = out["total"] * float("nan")
        return out

    monkeypatch.setattr(Trainer, "compute_losses", nan_losses)


def test_a_new_run_that_diverges_at_once_leaves_no_run_folder(tiny_scene, tmp_path, monkeypatch, capsys):
    _diverging(monkeypatch)
    out = tmp_path / "new"
    assert main(["train", str(tiny_scene), *FAST, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "training diverged at step 0" in err and f"removed the run folder {out}" in err and "Traceback" not in err
    assert not out.exists()
    # a folder that was there before keeps what it held, and only that
    out.mkdir()
    (out / "notes.txt").write_text("mine\n")
    with pytest.raises(TrainingError, match=f"removed what this call wrote in {out}"):
        Trainer(tiny_scene, _cfg(), out).run()
    assert [p.name for p in out.iterdir()] == ["notes.txt"]


def test_a_resumed_run_that_diverges_keeps_its_folder_and_checkpoints(tiny_scene, run, monkeypatch):
    before = [p.name for p in list_checkpoints(run)]
    _diverging(monkeypatch)
    with pytest.raises(TrainingError) as e:
        Trainer(tiny_scene, _cfg("train.steps=4"), run, resume=True).run()
    assert "training diverged at step 2" in str(e.value) and "removed" not in str(e.value)
    assert [p.name for p in list_checkpoints(run)] == before
    rows = _strict_json_lines(run / "log.jsonl")  # valid JSON: the NaN losses are null
    assert [r["loss"] for r in rows if r.get("event") == "rollback"] == [None] * 3


# ---------------------------------------------------------------- 5. --resume never falls back silently
def test_resume_needs_a_checkpoint(tiny_scene, run, tmp_path):
    missing = tmp_path / "missing"
    for target in (missing, run):
        if target == run:
            shutil.rmtree(run / "checkpoints")
        before = _snapshot(target) if target.exists() else None
        with input_error("--resume", where=str(target)) as e:
            Trainer(tiny_scene, _cfg("train.steps=4"), target, resume=True)
        assert str(target / "checkpoints") in e.value.got  # where it looked
        assert (_snapshot(target) if target.exists() else None) == before
    assert not missing.exists()


def test_resume_on_another_scene_is_refused_naming_both(tiny_scene, run, tmp_path):
    other = tmp_path / "other_scene"
    shutil.copytree(tiny_scene, other)
    before = _snapshot(run)
    with input_error("scene", where=str(run / "config.yaml")) as e:
        Trainer(other, _cfg("train.steps=4"), run, resume=True)
    assert str(Path(tiny_scene).resolve()) in e.value.expected and str(other.resolve()) in e.value.got
    assert _snapshot(run) == before


@pytest.mark.parametrize("steps", [1, 2])
def test_resume_with_no_steps_left_says_so(tiny_scene, run, steps):
    before = _snapshot(run)
    with input_error("train.steps", where_ends="step_0000002.pt") as e:
        Trainer(tiny_scene, _cfg(f"train.steps={steps}"), run, resume=True)
    assert " 2 steps" in e.value.expected and f"train.steps={steps}" in e.value.got  # done, and asked for
    assert _snapshot(run) == before


def test_resume_with_the_time_budget_spent_says_so(tiny_scene, run):
    before = _snapshot(run)
    with input_error("train.time_budget_s", where_ends="step_0000002.pt"):
        Trainer(tiny_scene, _cfg("train.steps=50", "train.time_budget_s=0.000001"), run, resume=True)
    assert _snapshot(run) == before


# ---------------------------------------------------------------- 6. a run config gets the train command's range checks
def test_a_run_config_out_of_range_is_refused_by_eval_and_render(run):
    _edit_config(run, steps=-5)
    _eval_and_render_refuse(run, "train.steps")
    _edit_config(run, steps=2, event__background=5.0)
    _eval_and_render_refuse(run, "train.event.background")
    _edit_config(run, event__background=0.5, sampling__patch_size=1)
    _eval_and_render_refuse(run, "train.sampling.patch_size")


@pytest.mark.parametrize("value", ["5", "-0.1"])
def test_train_refuses_a_background_outside_0_1(tiny_scene, tmp_path, value):
    with input_error("train.event.background", where="command line"):
        Trainer(tiny_scene, _cfg(f"train.event.background={value}"), tmp_path / "r")
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("key", ["contrast_threshold", "log_eps", "gamma"])
def test_train_refuses_event_model_settings_that_are_not_positive(tiny_scene, tmp_path, key):
    with input_error(f"train.event.{key}", where="command line"):
        Trainer(tiny_scene, _cfg(f"train.event.{key}=-1"), tmp_path / "r")
    assert not (tmp_path / "r").exists()


# ---------------------------------------------------------------- 7. --out checked before any work
def test_an_out_path_that_is_a_file_is_refused_before_loading(run, tmp_path, monkeypatch, capsys):
    import fastev.evaluation.novel as novel
    import fastev.evaluation.run as evalrun

    def never(*a, **k):
        raise AssertionError("the run was loaded before --out was checked")

    monkeypatch.setattr(evalrun, "load_run", never)
    monkeypatch.setattr(novel, "load_run", never)
    afile = tmp_path / "afile"
    afile.write_text("keep\n")
    for command, out in (("eval", afile), ("render", afile), ("render", afile / "sub")):
        assert main([command, str(run), "--out", str(out), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert f"{out}: field --out: expected a folder to write into" in err and "Traceback" not in err, err
    assert afile.read_text() == "keep\n"
    with input_error("--out", where=str(afile)):
        Trainer(Path("unused"), _cfg(), afile)
    assert afile.read_text() == "keep\n"
