"""Configuration: overrides parsed as numbers where YAML 1.1 leaves them as text, each value checked
against its default's kind, and the stages' numeric ranges checked before anything is written."""

import pytest

from fastev.bench import _BENCH_RANGES, run_suite
from fastev.cli import main
from fastev.config import check_ranges, load_config
from fastev.errors import InputError
from fastev.evaluation.novel import _RENDER_RANGES, render_run
from fastev.evaluation.run import _EVAL_RANGES, evaluate_run
from fastev.train.trainer import _RANGES as TRAIN_RANGES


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
    "override, field, expected",
    [
        ("train.steps=abc", "train.steps", "an integer"),
        ("train.steps=2.5", "train.steps", "an integer"),
        ("train.steps=true", "train.steps", "an integer"),
        ("train.hashgrid.lr=fast", "train.hashgrid.lr", "a number"),
        ("train.losses.grad.weight=nan", "train.losses.grad.weight", "a finite number"),
        ("train.time_budget_s=inf", "train.time_budget_s", "a finite number"),
        ("train.progress=1", "train.progress", "true or false"),
        ("train.arch=3", "train.arch", "text"),
        ("priors.grid_nodes=17", "priors.grid_nodes", "a list"),
        ("train.losses=3", "train.losses", "a mapping of settings"),
    ],
)
def test_a_value_of_the_wrong_kind_names_its_key(override, field, expected):
    with pytest.raises(InputError) as e:
        load_config([], [override])
    assert f"field {field}:" in str(e.value) and expected in str(e.value) and "command line" in str(e.value)


def test_the_defaults_pass_every_stage_range():
    cfg = load_config()
    for stage, table in (
        ("train", TRAIN_RANGES),
        ("eval", _EVAL_RANGES),
        ("render", _RENDER_RANGES),
        ("bench", _BENCH_RANGES),
    ):
        check_ranges(cfg[stage], stage, table)


def test_a_range_names_the_key_and_null_only_where_allowed():
    t = load_config([], ["train.steps=0"])["train"]
    with pytest.raises(InputError, match=r"field train\.steps: expected a number >= 1; got 0"):
        check_ranges(t, "train", TRAIN_RANGES)
    t = load_config([], ["train.steps=null"])["train"]
    with pytest.raises(InputError, match=r"train\.steps: expected a number >= 1; got None"):
        check_ranges(t, "train", TRAIN_RANGES)
    t = load_config([], ["train.sampling.max_samples_per_step=null"])["train"]
    check_ranges(t, "train", TRAIN_RANGES)  # null: no cap
    with pytest.raises(InputError, match=r"train\.hashgrid\.lr: expected a number > 0"):
        check_ranges(load_config([], ["train.hashgrid.lr=0"])["train"], "train", TRAIN_RANGES)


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
    with pytest.raises(InputError, match=r"eval\.max_views: expected a number >= 1 or null; got 0"):
        evaluate_run(tmp_path / "no_run", load_config([], ["eval.max_views=0"])["eval"])
    with pytest.raises(InputError, match=r"render\.views: expected a number >= 1; got 0"):
        render_run(tmp_path / "no_run", load_config([], ["render.views=0"])["render"])
    with pytest.raises(InputError, match=r"bench\.window_sizes: expected a list of window sizes"):
        run_suite("windows", None, tmp_path / "bench", quick=True, extra=["bench.window_sizes=[0, 10]"])
    assert not (tmp_path / "bench").exists()


def test_a_yaml_file_may_write_exponents_too(tmp_path):
    f = tmp_path / "mine.yaml"
    f.write_text("train:\n  hashgrid: {lr: 1e-3}\n  steps: 2e3\n  time_budget_s: 1.5e2\n")
    cfg = load_config([f])
    assert cfg["train"]["hashgrid"]["lr"] == pytest.approx(1e-3) and cfg["train"]["steps"] == 2000
    assert cfg["train"]["time_budget_s"] == 150.0  # a null default, in a file too
    f.write_text("train:\n  steps: lots\n")
    with pytest.raises(InputError, match=r"mine\.yaml: field train\.steps: expected an integer; got 'lots'"):
        load_config([f])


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
