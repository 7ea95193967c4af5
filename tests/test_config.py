"""Configuration: overrides parsed as numbers where YAML 1.1 leaves them as text, every stage's settings
typed and checked when the configuration loads, errors naming the setting and where its value came from."""

import pytest

from error_support import input_error
from fastev.bench import run_suite
from fastev.cli import main
from fastev.config import Config, load_config, load_settings
from fastev.evaluation.novel import render_run
from fastev.evaluation.run import evaluate_run


def test_exponent_numbers_are_numbers_and_ints_stay_ints():
    cfg = load_config(
        [],
        [
            "train.hashgrid.lr=1e-3",
            "train.steps=5e3",
            "priors.stop_tol=3E-3",
            "train.time_budget_s=1.5e2",
            "bench.budget_s=90.5",
        ],
    )
    assert cfg["train"]["hashgrid"]["lr"] == pytest.approx(1e-3)
    assert cfg["train"]["steps"] == 5000 and isinstance(cfg["train"]["steps"], int)
    assert cfg["priors"]["stop_tol"] == pytest.approx(3e-3)
    assert cfg["train"]["time_budget_s"] == 150.0  # a null default takes any kind
    assert cfg["bench"]["budget_s"] == 90.5  # seconds may be fractional where the default is whole
    # an int where the default is a float becomes a float; text stays text; true/false where text is the default
    assert load_config([], ["train.hashgrid.lr=1"])["train"]["hashgrid"]["lr"] == 1.0
    assert load_config([], ["train.arch=mlp"])["train"]["arch"] == "mlp"
    assert load_config([], ["train.tensorboard=false"])["train"]["tensorboard"] is False


@pytest.mark.parametrize(
    "override, field",
    [
        ("train.steps=abc", "train.steps"),
        ("train.steps=2.5", "train.steps"),
        ("train.steps=true", "train.steps"),
        ("train.hashgrid.lr=fast", "train.hashgrid.lr"),
        ("train.losses.grad.weight=nan", "train.losses.grad.weight"),
        ("train.time_budget_s=inf", "train.time_budget_s"),
        ("train.progress=1", "train.progress"),
        ("train.arch=3", "train.arch"),
        ("priors.grid_nodes=17", "priors.grid_nodes"),
        ("train.losses=3", "train.losses"),
        ("eval.lpips=sometimes", "eval.lpips"),
        ("render.video=3", "render.video"),
        ("bench.curve_every=0.5", "bench.curve_every"),
    ],
)
def test_a_value_of_the_wrong_kind_names_its_key_and_the_command_line(override, field):
    with input_error(field, where="command line"):
        load_config([], [override])


def test_the_defaults_build_every_stage_and_round_trip():
    settings = load_settings()
    assert settings.train.steps == 5000 and settings.priors.grid == (17, 17) and settings.eval.protocol == "eventnerf"
    assert Config.from_dict(settings.to_dict()) == settings
    assert load_config() == settings.to_dict()


def test_a_range_names_the_key_and_null_only_where_allowed():
    for bad, field in (
        ("train.steps=0", "train.steps"),
        ("train.steps=null", "train.steps"),
        ("train.hashgrid.lr=0", "train.hashgrid.lr"),
        ("train.hashgrid.grid_reopen_opacity=1.5", "train.hashgrid.grid_reopen_opacity"),
        ("eval.max_views=0", "eval.max_views"),
        ("render.views=0", "render.views"),
    ):
        with input_error(field, where="command line"):
            load_config([], [bad])
    assert (
        load_config([], ["train.sampling.max_samples_per_step=null"])["train"]["sampling"]["max_samples_per_step"]
        is None
    )


def test_a_check_between_settings_names_the_setting_and_its_source(tmp_path):
    f = tmp_path / "mine.yaml"
    f.write_text("train:\n  window: {min_frames: 99}\n")
    with input_error("train.window.min_frames", where=str(f)):
        load_config([f])
    with input_error("train.losses.grad.weight"):  # its value is the default's
        load_config([], ["train.sampling.strategy=eventnerf_pixels"])


def test_train_with_zero_steps_or_inverted_windows_fails_before_writing(tiny_scene, tmp_path, capsys):
    for bad, field in (
        ("train.steps=0", "train.steps"),
        ("train.window.min_frames=99", "train.window.min_frames"),
        ("train.sampling.rays_per_step=-4", "train.sampling.rays_per_step"),
    ):
        run = tmp_path / "run"
        assert main(["train", str(tiny_scene), "--out", str(run), "--quiet", bad]) == 2
        assert f"field {field}:" in capsys.readouterr().err
        assert not run.exists()  # no untrained checkpoint, no half-made run folder


def test_eval_render_and_bench_check_their_ranges_first(tmp_path):
    # the ranges fail before the run (which does not exist here) is even opened
    with input_error("eval.max_views"):
        evaluate_run(tmp_path / "no_run", {**load_config()["eval"], "max_views": 0})
    with input_error("render.views"):
        render_run(tmp_path / "no_run", {**load_config()["render"], "views": 0})
    with input_error("bench.window_sizes[0]", where="command line"):
        run_suite("windows", None, tmp_path / "bench", quick=True, extra=["bench.window_sizes=[0, 10]"])
    assert not (tmp_path / "bench").exists()


def test_a_yaml_file_may_write_exponents_too(tmp_path):
    f = tmp_path / "mine.yaml"
    f.write_text("train:\n  hashgrid: {lr: 1e-3}\n  steps: 2e3\n  time_budget_s: 1.5e2\n")
    cfg = load_config([f])
    assert cfg["train"]["hashgrid"]["lr"] == pytest.approx(1e-3) and cfg["train"]["steps"] == 2000
    assert cfg["train"]["time_budget_s"] == 150.0  # a null default, in a file too
    f.write_text("train:\n  steps: lots\n")
    with input_error("train.steps", where=str(f)) as e:
        load_config([f])
    assert e.value.got == "'lots'"


def test_every_preset_loads_and_passes_the_train_checks():
    from fastev.config import preset_names
    from fastev.train.run_folder import check_train_config

    names = preset_names()
    assert {"event_only", "ablation_no_geo", "grid_reopen", "mlp"} <= set(names)
    for name in names:
        check_train_config(load_config([name])["train"], where=name)
    # the grid remedy for runs without the geometry loss stacks on their presets
    cfg = load_config(["event_only", "grid_reopen"])["train"]
    assert cfg["hashgrid"]["grid_reopen_opacity"] == 0.5 and cfg["losses"]["geo"]["weight"] == 0.0
