"""`fastev bench --quick`: every suite runs end to end on the CPU and writes its report."""

import json
from pathlib import Path

import cv2
import pytest

from error_support import input_error
from fastev.bench import run_suite
from fastev.config import load_config
from fastev.scene import Scene
from fastev.sim.simulate import simulate


@pytest.fixture(scope="module")
def bench_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("bench")


@pytest.fixture(scope="module")
def scene(bench_dir):
    """The quick suites' built-in scene, as run_suite simulates it into its out folder (shared by the
    module's tests, so any one of them also runs alone or in another order)."""
    path = bench_dir / "scene"
    if not (path / "scene.yaml").is_file():
        simulate(load_config(["bench_quick"], [])["simulate"], path, progress=False)
    return path


def test_speed_suite_quick(bench_dir):
    report = run_suite("speed", None, bench_dir, quick=True, progress=False, extra=["bench.start_budget_s=2"])
    text = report.read_text()
    assert "ms per step" in text and "hashgrid" in text and "Command:" in text
    res = json.loads((bench_dir / "speed.json").read_text())
    h, m = res["runs"]["hashgrid (all priors)"], res["runs"]["mlp (EventNeRF)"]
    e = res["runs"]["hashgrid (event loss only)"]
    assert h["steps"] > 0 and m["steps"] > 0 and e["steps"] > 0 and h["curve"] and m["curve"] and e["curve"]
    assert "hashgrid (event loss only)" in text
    assert json.loads((bench_dir / "speed.partial.json").read_text())["runs"].keys() == res["runs"].keys()
    assert res["prior_s"] > 0 and "marching" in h["phases_ms"] and "backward" in m["phases_ms"]
    assert (bench_dir / "speed_psnr_vs_time.png").is_file()
    # a user's first and second `fastev train`: new processes timed from their launch
    start = res["start"]
    for mode in ("cold", "warm"):
        run = start[mode]
        assert run["ready_s"] > 0 and run["curve"] and "prior (load or compute)" in run["setup_parts_s"]
        assert all(p["start_s"] > run["ready_s"] for p in run["curve"])
    assert (
        start["cold"]["setup_parts_s"]["prior (load or compute)"]
        > start["warm"]["setup_parts_s"]["prior (load or compute)"]
    )
    assert "Command start to 30 dB" in text and "| launch to 30 dB, s |" in text
    assert "| PSNR dB at 5 min (priors included) |" in text and set(res["psnr_at_s"]) == set(res["runs"])


def test_psnr_at_equal_time_is_the_last_point_by_then_and_none_past_the_run():
    from fastev.bench import _duration, _psnr_at

    curve = [{"time_s": 10.0, "psnr_db": 20.0}, {"time_s": 40.0, "psnr_db": 25.0}, {"time_s": 70.0, "psnr_db": 27.0}]
    assert _psnr_at(curve, 30.0) == 20.0 and _psnr_at(curve, 40.0) == 25.0 and _psnr_at(curve, 70.0) == 27.0
    assert _psnr_at(curve, 71.0) is None and _psnr_at([], 1.0) is None
    assert _psnr_at(curve, 30.0, offset=25.0) is None and _psnr_at(curve, 66.0, offset=25.0) == 25.0  # priors' time
    assert [_duration(t) for t in (30, 90, 300, 3600, 5400)] == ["30 s", "90 s", "5 min", "1 h", "90 min"]


def test_speed_suite_split_over_calls(scene, tmp_path):
    # a GPU call too short for all three runs: one call trains hashgrid (and the prior), a second the
    # other two, taking the first's run over; the table appears only once all three are there
    first = tmp_path / "a"
    out = run_suite(
        "speed", scene, first, quick=True, progress=False, extra=["bench.runs=[hashgrid]", "bench.start_budget_s=2"]
    )
    assert out.name == "speed.partial.json" and not (first / "report.md").exists()
    part = json.loads(out.read_text())
    assert list(part["runs"]) == ["hashgrid (all priors)"] and part["prior_s"] > 0
    second = tmp_path / "b"
    report = run_suite(
        "speed",
        scene,
        second,
        quick=True,
        progress=False,
        extra=["bench.runs=[mlp, event_only]", f"bench.resume={out}"],
    )
    res = json.loads((second / "speed.json").read_text())
    assert set(res["runs"]) == {"hashgrid (all priors)", "mlp (EventNeRF)", "hashgrid (event loss only)"}
    assert res["runs"]["hashgrid (all priors)"] == part["runs"]["hashgrid (all priors)"]
    assert res["prior_s"] == part["prior_s"] and "ms per step" in report.read_text()
    assert res["start"] == part["start"] and res["start"]["cold"]["curve"]  # the first call's start runs
    # another machine (or scene, or budget) is not the same comparison: refused, naming the field
    other = tmp_path / "other.json"
    other.write_text(json.dumps({**part, "machine": {**part["machine"], "cpu": "another", "gpu": "another"}}))
    with input_error("machine", where=str(other)):
        run_suite(
            "speed",
            scene,
            tmp_path / "c",
            quick=True,
            progress=False,
            extra=["bench.runs=[mlp]", f"bench.resume={other}"],
        )
    with input_error("overrides", where=str(out)):  # other settings for the runs
        run_suite(
            "speed",
            scene,
            tmp_path / "e",
            quick=True,
            progress=False,
            extra=["bench.runs=[mlp]", f"bench.resume={out}", "train.seed=3"],
        )
    with input_error("runs", where="bench config"):
        run_suite("speed", scene, tmp_path / "d", quick=True, progress=False, extra=["bench.runs=[nerf]"])


def test_speed_suite_mlp_own_budget(scene, tmp_path):
    # the slow baseline may train longer than the hash grid (so that it reaches the PSNR it is
    # compared at), with its own curve spacing; the report names both budgets
    # one call for the ratio alone: hashgrid and the MLP, no event-only column ("-" there)
    report = run_suite(
        "speed",
        scene,
        tmp_path / "b",
        quick=True,
        progress=False,
        extra=["bench.runs=[hashgrid, mlp]", "bench.budget_s=1", "bench.mlp_budget_s=3", "bench.mlp_curve_every=1"],
    )
    res = json.loads((tmp_path / "b" / "speed.json").read_text())
    m = res["runs"]["mlp (EventNeRF)"]
    assert m["budget"] == "3 s per run" and m["train_s"] >= 3 and len(m["curve"]) == m["steps"]
    assert res["runs"]["hashgrid (all priors)"]["budget"] == "1 s per run"
    assert "hashgrid (event loss only)" not in res["runs"] and res["step_speedup"] > 0
    text = report.read_text()
    assert "| training budget | 1 s | not run | 3 s |" in text and "mlp 3 s" in text
    assert "| steps | " in text and " | - | " in text
    for bad, field in (
        ("bench.mlp_budget_s=-2", "bench.mlp_budget_s"),
        ("bench.mlp_curve_every=0.5", "bench.mlp_curve_every"),
        ("bench.mlp_curve_every=true", "bench.mlp_curve_every"),
        ("bench.stop_after_s=0", "bench.stop_after_s"),
        ("bench.curve_growth=0.5", "bench.curve_growth"),
        ("bench.equal_times_s=30", "bench.equal_times_s"),
        ("bench.equal_times_s=[30, -1]", "bench.equal_times_s[1]"),
    ):
        with input_error(field, where="command line"):
            run_suite("speed", scene, tmp_path / "c", quick=True, progress=False, extra=["bench.runs=[mlp]", bad])
    with input_error("bench.mlp_budget_s") as e:
        run_suite(
            "speed",
            scene,
            tmp_path / "c",
            quick=True,
            progress=False,
            extra=["bench.runs=[mlp]", "bench.steps=2", "bench.mlp_budget_s=3"],
        )
    assert "bench.steps" in e.value.expected  # not with equal steps, rather than not a budget
    with input_error("bench.mlp_budget_s"):  # before the built-in scene is simulated
        run_suite("speed", None, tmp_path / "c", quick=True, progress=False, extra=["bench.mlp_budget_s=0"])
    assert not (tmp_path / "c").exists()  # refused before anything was written


def test_a_speed_run_stopped_by_the_call_limit_is_continued_by_the_next_call(scene, tmp_path, monkeypatch):
    # an hour-long baseline over calls of a few minutes: bench.stop_after_s stops it with a checkpoint,
    # bench.resume trains it on (in another call's folder), its curve continued, spaced by curve_growth
    import time

    from fastev.train.trainer import Trainer

    real_time, real_step, jump = time.time, Trainer.train_step, [0.0]

    def step_then_jump(self):  # the call's wall clock passes its limit after step 3
        out = real_step(self)
        if self.step == 3:
            jump[0] = 1e6
        return out

    monkeypatch.setattr(time, "time", lambda: real_time() + jump[0])
    monkeypatch.setattr(Trainer, "train_step", step_then_jump)
    common = ["bench.runs=[mlp]", "bench.steps=6", "bench.curve_every=1", "bench.curve_growth=1.5"]
    first = run_suite(
        "speed", scene, tmp_path / "a", quick=True, progress=False, extra=[*common, "bench.stop_after_s=900"]
    )
    part = json.loads(first.read_text())
    stopped = part["unfinished"]["mlp (EventNeRF)"]
    assert part["runs"] == {} and stopped["steps"] == 3 and [p["step"] for p in stopped["curve"]] == [1, 2, 3]
    run = tmp_path / "a" / "speed_mlp"
    assert (run / "checkpoints").is_dir() and not (run / "summary.json").exists()
    assert json.loads((run / "curve.json").read_text()) == stopped["curve"]
    monkeypatch.undo()
    second = run_suite(
        "speed", scene, tmp_path / "b", quick=True, progress=False, extra=[*common, f"bench.resume={first}"]
    )
    done = json.loads(second.read_text())
    m = done["runs"]["mlp (EventNeRF)"]
    assert done["unfinished"] == {} and m["steps"] == 6 and m["psnr_db"] is not None
    assert [p["step"] for p in m["curve"]] == [1, 2, 3, 5, 6] and m["curve"][:3] == stopped["curve"]
    assert not (run / "summary.json").exists()  # the first call's folder is left as it was
    assert (tmp_path / "b" / "speed_mlp" / "summary.json").is_file()


def test_a_stopped_run_is_continued_only_with_its_budget_and_its_folder(tmp_path):
    from fastev.bench import _continue_in, _SpeedPlan

    label = "mlp (EventNeRF)"
    old = {label: {"steps": 5, "budget": "3600 s per run"}}
    plan = _SpeedPlan([label], {}, old, None, None, tmp_path / "a")
    with input_error(f"unfinished.{label}.budget", where_ends="speed.partial.json"):
        _continue_in(plan, label, "speed_mlp", tmp_path / "b", "1800 s per run")
    with input_error(f"unfinished.{label}", where_ends="speed.partial.json"):
        _continue_in(plan, label, "speed_mlp", tmp_path / "b", "3600 s per run")
    (tmp_path / "a" / "speed_mlp" / "checkpoints").mkdir(parents=True)
    assert _continue_in(plan, label, "speed_mlp", tmp_path / "b", "3600 s per run")
    assert (tmp_path / "b" / "speed_mlp" / "checkpoints").is_dir()
    unstarted = _SpeedPlan([label], {}, {label: {"steps": 0}}, None, None, tmp_path / "a")
    assert not _continue_in(unstarted, label, "speed_mlp", tmp_path / "c", "3600 s per run")


def test_ablation_suite_quick(scene, bench_dir):
    # equal steps (bench.steps) rather than equal wall-clock: every row trains exactly that many
    run_suite("ablation", scene, bench_dir, quick=True, progress=False, extra=["bench.steps=3"])
    res = json.loads((bench_dir / "ablation.json").read_text())
    assert len(res["runs"]) == 7
    assert all(r["steps"] == 3 and r["psnr_db"] == r["psnr_db"] for r in res["runs"].values())
    assert (bench_dir / "ablation_row.png").is_file()
    text = (bench_dir / "report.md").read_text()
    assert "without geometry loss" in text and "3 steps per run" in text
    assert "![ablation_curves](ablation_curves.png)" in text
    curves = cv2.imread(str(bench_dir / "ablation_curves.png"))
    assert curves.shape == (400, 640, 3) and (curves[40:-50, 70:-20] < 250).any()  # lines inside the axes


@pytest.mark.parametrize("steps", ["0", "2.5", "true"])
def test_a_bad_step_count_is_refused_before_any_work(tmp_path, steps):
    with input_error("bench.steps", where="command line"):
        run_suite("ablation", None, tmp_path, quick=True, progress=False, extra=[f"bench.steps={steps}"])
    assert not (tmp_path / "scene").exists()


@pytest.mark.parametrize("suite", ["speed", "ablation", "windows", "noise"])
def test_a_bad_train_override_is_refused_before_the_scene_is_simulated(tmp_path, suite):
    with input_error("train.hashgrid.lr", where="command line"):
        run_suite(suite, None, tmp_path, quick=True, progress=False, extra=["train.hashgrid.lr=-1"])
    assert list(tmp_path.iterdir()) == []


def test_window_and_noise_suites_quick(scene, bench_dir):
    run_suite(
        "windows", scene, bench_dir, quick=True, progress=False, extra=["bench.budget_s=1", "bench.window_sizes=[2, 4]"]
    )
    res = json.loads((bench_dir / "windows.json").read_text())
    assert len(res["runs"]) == 4 and set(res["psnr_spread_db"]) == {"priors", "event only"}
    assert (bench_dir / "windows_curves.png").is_file()
    done = json.loads((bench_dir / "runs_done.json").read_text())  # what a call cut short still returns
    assert [d["psnr_db"] for d in done] == [r["psnr_db"] for r in res["runs"].values()]
    assert [d["run_dir"] for d in done] == [Path(r["run"]).name for r in res["runs"].values()]
    run_suite("noise", scene, bench_dir, quick=True, progress=False, extra=["bench.budget_s=1"])
    res = json.loads((bench_dir / "noise.json").read_text())
    assert len(res["runs"]) == 8 and res["runs"]["noisy, full, per-pixel thresholds"]["pixel_thresholds"]
    assert len(json.loads((bench_dir / "runs_done.json").read_text())) == 8  # this suite's runs only
    bound = res["runs"]["noisy, full, refractory bound"]["refractory"]
    assert bound["refractory_s"] == res["noise"]["refractory"] and 0 < bound["rate_limited_event_share"] < 1
    both = res["runs"]["noisy, full, per-pixel thresholds + refractory bound"]
    assert both["refractory"] == bound and both["pixel_thresholds"]
    f = res["noise_filter"]
    assert 0 < f["dropped"] < f["events"] and f["dt_ms"] == 10.0
    filtered = Scene.load(bench_dir / "noisy_filtered_scene", load_gt=False)
    assert len(filtered.events) == f["events"] - f["dropped"]
    report = (bench_dir / "report.md").read_text()
    assert "noisy, full, noise filter" in report and "log correlation with the simulator's" in report
    assert "noisy, full, refractory bound" in report and "Refractory bound: " in report
    assert "![noise_curves](noise_curves.png)" in report and (bench_dir / "noise_curves.png").is_file()


def test_flat_learning_curves_are_named():
    # an MLP that renders only background has the same PSNR at every curve point. Such a run is named
    # (and the report says a time to a common PSNR then measures its first point, not convergence)
    from fastev.bench import _flat_runs

    curve = lambda *ps: {"curve": [{"step": i, "time_s": float(i), "psnr_db": p} for i, p in enumerate(ps)]}
    runs = {
        "dead": curve(19.84, 19.84, 19.84),
        "learns": curve(21.0, 26.5, 30.4),
        "one point": curve(20.0),
        "noisy but flat": curve(20.40, 20.35, 20.42),
    }
    assert _flat_runs(runs) == ["dead"]
    assert _flat_runs(runs, tol_db=0.1) == ["dead", "noisy but flat"]


def test_a_flat_run_that_started_empty_is_explained():
    from fastev.bench import _empty_start_note

    note = _empty_start_note({"seed": 0, "initial_optical_depth": {"coarse": 1.7, "fine": 6.3e-7}})
    assert "train.seed=0" in note and "fine network" in note and "coarse" not in note
    assert _empty_start_note({"seed": 5, "initial_optical_depth": {"coarse": 3.9, "fine": 3.1}}) == ""
    assert _empty_start_note({"seed": 0, "initial_optical_depth": None}) == ""  # hashgrid runs have none


def test_noise_suite_simulates_the_given_scene_again(tmp_path):
    # the noisy scene is the clean one (mesh, size, path, seed) with noisier events, not the defaults:
    # given Spot, the suite once simulated the built-in scene
    from fastev.bench import _resimulation_config
    from fastev.config import load_config
    from fastev.scene import Scene
    from fastev.sim.simulate import simulate

    cfg = load_config(
        ["bench_quick"],
        ["simulate.width=20", "simulate.height=14", "simulate.views=6", "simulate.orbit.radius=3.5", "simulate.seed=3"],
    )["simulate"]
    clean = tmp_path / "clean"
    simulate(cfg, clean, progress=False)
    again = _resimulation_config(clean, ["simulate.events.shot_noise_rate=2.0"])
    assert again["width"] == 20 and again["views"] == 6 and again["seed"] == 3 and again["orbit"]["radius"] == 3.5
    assert again["events"]["shot_noise_rate"] == 2.0 and cfg["events"]["shot_noise_rate"] == 0.0
    same = tmp_path / "same"
    simulate(_resimulation_config(clean, []), same, progress=False)
    a, b = Scene.load(clean), Scene.load(same)
    assert a.meta.aabb == b.meta.aabb and len(a.events.t) == len(b.events.t)
    # a scene without its simulate settings (converted, recorded) is refused by name
    text = (clean / "scene.yaml").read_text()
    (same / "scene.yaml").write_text(text.replace("  config:", "  was_config:"))
    with input_error("extra.config", where=str(same / "scene.yaml")):
        _resimulation_config(same, [])


def test_short_labels_keep_an_added_loss():
    from fastev.bench import _short

    assert _short("sampling: EventNeRF pixels (+ geo)") == "EventNeRF pixels + geo"
    assert _short("event loss only (EventNeRF pixels)") == "event loss only"
    assert _short("full (density patches, event + grad + geo)") == "full"
    assert _short("without gradient loss") == "no gradient loss"


def test_a_flat_run_whose_scaler_skipped_steps_says_so():
    from fastev.bench import _skipped_note

    note = _skipped_note({"amp_skipped_steps": 3456, "steps": 3456})
    assert "skipped 3456 of 3456 steps" in note
    assert _skipped_note({"amp_skipped_steps": 0, "steps": 10}) == _skipped_note({"steps": 10}) == ""
