"""Benchmark suites: speed against the MLP baseline, the paper's ablations, window sizes, noise.

Every run trains for the same wall-clock budget (or, with ``bench.steps``, the same steps; the speed
suite's MLP may have a longer budget of its own, ``bench.mlp_budget_s``), logs a PSNR-against-seconds curve (EventNeRF
protocol, fitted on a few ground-truth views at each point), then is evaluated on the test views.
Each suite appends a Markdown section (machine, date, commit, command, table, images) to
``OUT/report.md``; the figures are also written as ``OUT/<suite>.json``.

A suite's runs are run specs (``fastev.runner.RunSpec``): one after the other in this process (the
default), or all at once as tasks on a Ray cluster (``ray``: ``fastev bench SUITE --ray``), one GPU
each, so that a suite takes the time of its slowest run. A run whose worker died is re-run from
scratch (a run's times are what the suite measures).
"""

from __future__ import annotations

import copy
import json
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from .bench_start import report_lines, start_runs
from .config import load_config, merged_config
from .errors import InputError
from .evaluation.protocol import evaluate_images
from .evaluation.run import evaluate_run, reference_views, render_views
from .field.mlp import empty_networks
from .io_utils import write_json
from .machine import machine_info
from .plots import LABEL_BAND, PLOTS_EXTRA, plot_curves, plots_available, save_panel
from .runner import Outcome, RayOptions, RunSpec, gpus_per_task, ray_session, run_ray, run_serial
from .settings.core import build, to_dict
from .settings.stages import BenchSettings
from .timing import PHASES
from .train.trainer import Trainer

__all__ = ["SUITES", "run_suite"]

ABLATIONS = [  # (row label, presets)
    ("full (density patches, event + grad + geo)", []),
    ("without geometry loss", ["ablation_no_geo"]),
    ("without gradient loss", ["ablation_no_grad"]),
    ("event loss only (EventNeRF pixels)", ["event_only"]),
    ("sampling: random patches", ["sampling_random_patches"]),
    ("sampling: anchor patches", ["sampling_anchor_patches"]),
    ("sampling: EventNeRF pixels (+ geo)", ["sampling_eventnerf_pixels"]),
]
SUITES = ("speed", "ablation", "windows", "noise")
SPEED_RUNS = [  # (label, presets, run folder): the candidate, the same field without priors, the baseline
    ("hashgrid (all priors)", [], "speed_hashgrid"),
    ("mlp (EventNeRF)", ["mlp"], "speed_mlp"),
    ("hashgrid (event loss only)", ["event_only"], "speed_event_only"),
    # the baseline with fastev's earlier choices (float32, global near/far, ...): trained only when bench.runs names it
    ("mlp (fastev's set-up)", ["mlp", "mlp_fastev"], "speed_mlp_fastev"),
]
SPEED_RUN_NAMES = {folder.removeprefix("speed_"): label for label, _, folder in SPEED_RUNS}  # bench.runs
SPEED_DEFAULT_RUNS = ("hashgrid", "mlp", "event_only")  # bench.runs null


class _Curve:
    """Callback: PSNR (EventNeRF protocol, fitted on ``views`` ground-truth views) against train time.

    A point is taken once the step is ``growth`` times the last point's or more (1: at every call), so
    that an hour-long run's curve is a few dozen renders, dense where it rises fastest. With ``path``
    the points are also written there (JSON) after each one, for a run that is stopped and resumed."""

    def __init__(self, views: int, eval_cfg: dict, growth: float = 1.0, path: Path | None = None):
        self.views, self.eval_cfg, self.growth, self.path = views, eval_cfg, growth, path
        self.points: list[dict] = []

    def resume(self, step: int) -> None:
        """Continue the points written to ``path`` up to ``step`` (the checkpoint a resumed run starts
        from: points past it came from steps that are trained again)."""
        old = json.loads(self.path.read_text()) if self.path is not None and self.path.is_file() else []
        self.points = [p for p in old if p["step"] <= step]

    def __call__(self, trainer: Trainer, force: bool = False) -> None:
        gt = trainer.scene.gt
        if self.points and (
            self.points[-1]["step"] == trainer.step
            or (not force and trainer.step < self.growth * self.points[-1]["step"])
        ):
            return
        idx = np.linspace(0, len(gt) - 1, min(self.views, len(gt))).round().astype(int)
        trainer.model.eval()
        r = render_views(trainer.model, trainer.scene, gt.poses[idx], int(self.eval_cfg["chunk_rays"]), progress=False)
        trainer.model.train()
        pred = r["color"][..., 0] if r["color"].shape[-1] == 1 else r["color"]
        ref = reference_views(gt.intensity[idx], pred.shape, trainer.scene_path / "gt.npz")
        m, _ = evaluate_images(pred, ref, {**self.eval_cfg, "also_log_variant": False, "lpips": "off"})
        self.points.append({"step": trainer.step, "time_s": trainer.elapsed, "psnr_db": m["eventnerf"]["psnr_db"]})
        if self.path is not None:
            write_json(self.path, self.points)


def _length(bcfg: dict) -> list[str]:
    """The train overrides of a run's length: equal wall-clock (bench.budget_s) or, with bench.steps,
    equal steps."""
    steps = bcfg.get("steps")
    if steps is None:
        return [f"train.time_budget_s={bcfg['budget_s']}", "train.steps=100000000"]
    return ["train.time_budget_s=null", f"train.steps={steps}"]


def _run_length(bcfg: dict) -> str:
    """How long each run trains, for the report's titles."""
    return f"{bcfg['budget_s']:g} s per run" if bcfg.get("steps") is None else f"{bcfg['steps']} steps per run"


def _mlp_bcfg(bcfg: dict) -> dict:
    """The bench settings of the MLP baseline's speed run: ``mlp_budget_s`` and ``mlp_curve_every``
    in place of ``budget_s`` and ``curve_every`` where set (a longer budget lets the baseline reach
    the PSNR it is compared at; its curve renders cost seconds each). Only with equal wall-clock
    (``BenchSettings`` checks)."""
    out = dict(bcfg)
    if bcfg.get("mlp_budget_s") is not None:
        out["budget_s"] = bcfg["mlp_budget_s"]
    if bcfg.get("mlp_curve_every") is not None:
        out["curve_every"] = bcfg["mlp_curve_every"]
    return out


def _train_and_eval(
    scene: Path,
    presets: list[str],
    overrides: list[str],
    run_dir: Path,
    bcfg: dict,
    profile: bool = False,
    progress: bool = True,
    live: bool = False,
    resume: bool = False,
    stop_at: float | None = None,
) -> dict:
    """One benchmark run: train for the budget (with a curve), evaluate, optionally profile phases.
    ``bcfg["base_presets"]`` come before ``presets`` (the quick preset for CPU runs). ``live``: also
    keep ``RUN/progress.json`` (at each curve point) for the progress lines of a Ray run. ``resume``:
    continue the unfinished run in ``run_dir`` (its checkpoint and ``curve.json``). ``stop_at`` (a
    ``time.time()``): stop training then, leaving the run unfinished: the result is then only
    ``{"unfinished": True, "steps", "train_s", "setup_s", "curve"}``, with nothing evaluated."""
    cfg = load_config(
        [*bcfg["base_presets"], *presets],
        [*overrides, *_length(bcfg), "train.val_every=0", f"eval.max_views={bcfg['eval_views']}"],
    )
    if stop_at is not None and time.time() >= stop_at and not resume:  # no time left to start it
        return {"unfinished": True, "steps": 0, "train_s": 0.0, "setup_s": None, "curve": []}
    if run_dir.exists() and not resume:
        shutil.rmtree(run_dir)
    cuda = torch.cuda.is_available()
    if cuda:
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    trainer = Trainer(scene, cfg, run_dir, resume=resume, progress=progress)
    setup_s = time.perf_counter() - t0
    curve = _Curve(int(bcfg["curve_views"]), cfg["eval"], float(bcfg["curve_growth"]), run_dir / CURVE_FILE)
    if resume:
        curve.resume(trainer.step)
    live_file = None
    if live:
        from .progress import ProgressFile

        live_file = ProgressFile(run_dir, run_dir.name, min_interval_s=0.0)
        live_file.stage("train")

    def callback(t: Trainer) -> None:
        curve(t)
        if live_file is not None:
            live_file(t)

    summary = trainer.run(callback=callback, callback_every=int(bcfg["curve_every"]), stop_at=stop_at)
    curve(trainer, force=True)  # the last step's point, past the growth's spacing
    if not summary["finished"]:
        return {
            "unfinished": True,
            "steps": summary["steps"],
            "train_s": summary["train_time_s"],
            "setup_s": setup_s,
            "curve": curve.points,
        }
    peak = torch.cuda.max_memory_allocated() / 2**20 if cuda else None
    rows = [json.loads(l) for l in (run_dir / "log.jsonl").read_text().splitlines() if l.strip()]
    rps = [r["rays_per_s"] for r in rows if "rays_per_s" in r][1:]  # the first window includes compilation
    phases = None
    if profile:
        PHASES.enable(cuda=cuda)
        for _ in range(int(bcfg["profile_steps"])):
            trainer.train_step()
        phases = {k: v / int(bcfg["profile_steps"]) for k, v in PHASES.report().items()}
        PHASES.disable()
        trainer.save()
    metrics = evaluate_run(run_dir, cfg["eval"], progress=progress)
    result = {
        "presets": presets,
        "overrides": overrides,
        "steps": summary["steps"],
        "train_s": summary["train_time_s"],
        "setup_s": setup_s,
        "setup_parts_s": summary["setup_s"],
        "ms_per_step": 1e3 * summary["train_time_s"] / max(1, summary["steps"]),
        "rays_per_s": float(np.median(rps)) if rps else None,
        "peak_gpu_mib": peak,
        "phases_ms": phases,
        "curve": curve.points,
        "psnr_db": metrics["eventnerf"]["psnr_db"],
        "psnr_db_channels": metrics["eventnerf"].get("psnr_db_channels"),
        "ssim": metrics["eventnerf"]["ssim"],
        "lpips": metrics["eventnerf"]["lpips"],
        "psnr_log_db": metrics.get("log", {}).get("psnr_db"),
        "depth_abs_rel": metrics.get("depth", {}).get("abs_rel"),
        "run": str(run_dir),
        "seed": cfg["train"]["seed"],
        "initial_optical_depth": summary.get("initial_optical_depth"),
        "precision": summary.get("precision"),
        "amp_skipped_steps": summary.get("amp_skipped_steps"),
        "pixel_thresholds": summary.get("pixel_thresholds"),
        "refractory": summary.get("refractory"),
    }
    if live_file is not None:
        live_file.stage("done")
    return result


Execute = Callable[..., dict]  # execute(specs, on_done=None) -> {spec name: result}, see _executor


def _run_spec(
    label: str,
    scene: Path,
    presets: list[str],
    overrides: list[str],
    run_dir: Path,
    bcfg: dict,
    profile: bool,
    progress: bool,
    **more,
) -> RunSpec:
    """The spec of one benchmark run (``_train_and_eval``'s arguments, ``more`` its optional ones); its
    name is the row label."""
    return RunSpec(
        label,
        str(run_dir),
        _train_and_eval,
        {
            "scene": scene,
            "presets": presets,
            "overrides": overrides,
            "run_dir": run_dir,
            "bcfg": bcfg,
            "profile": profile,
            "progress": progress,
            **more,
        },
    )


def _executor(ray: RayOptions | None, progress: bool) -> Execute:
    """``execute(specs, on_done=None)``: the specs run serially here (``ray`` None) or as Ray tasks;
    each finished run is added to the suite folder's DONE_FILE (here, in the driver) before
    ``on_done(outcome)``; {name: result} in the specs' order. A failed run raises its error once
    every other run has ended (serially: at once, as it did before)."""

    def execute(specs: list[RunSpec], on_done: Callable[[Outcome], None] | None = None) -> dict:
        def done(o: Outcome) -> None:
            if o.status == "done" and o.spec.fn is _train_and_eval and not o.result.get("unfinished"):
                _record_done(Path(o.spec.run_dir), o.result)
            if on_done is not None:
                on_done(o)

        if ray is None:
            outcomes = run_serial(specs, done)
        else:  # the workers keep a progress file (their own output would interleave)
            specs = [
                RunSpec(
                    s.name,
                    s.run_dir,
                    s.fn,
                    {**s.kwargs, "progress": False, **({"live": True} if s.fn is _train_and_eval else {})},
                )
                for s in specs
            ]
            outcomes = run_ray(specs, ray, done, show_progress=progress)
        failed = [o for o in outcomes if o.status == "failed"]
        if failed:
            others = (
                f" ({len(failed) - 1} more run(s) failed: {', '.join(o.spec.name for o in failed[1:])})"
                if len(failed) > 1
                else ""
            )
            print(f"fastev bench: run {failed[0].spec.name!r} failed{others}", file=sys.stderr)
            raise failed[0].error
        return {o.spec.name: o.result for o in outcomes}

    return execute


DONE_FILE = "runs_done.json"  # a suite folder's finished runs so far (kept when a call is cut short)
CURVE_FILE = "curve.json"  # a run folder's curve points so far (a stopped run continues them)


def _record_done(run_dir: Path, result: dict) -> None:
    """Add ``result`` (one finished run) to ``DONE_FILE`` in the suite folder, rewritten atomically, so
    that a suite stopped by a time limit before its report still leaves the figures of its finished runs."""
    path = run_dir.parent / DONE_FILE
    done = json.loads(path.read_text()) if path.is_file() else []
    write_json(path, [*done, {"run_dir": run_dir.name, **result}])


def _empty_start_note(run: dict) -> str:
    """A sentence naming the MLP networks that started with no density (``empty_networks``), or ''."""
    dead = empty_networks(run.get("initial_optical_depth"))
    if not dead:
        return ""
    return (
        f" At train.seed={run.get('seed')} its {' and '.join(dead)} network started with no density (optical "
        f"depth across the box {', '.join(f'{k} {v:.2g}' for k, v in dead.items())}): another seed "
        "(`python tools/mlp_init_scan.py SCENE`) gives it a start."
    )


def _skipped_note(run: dict) -> str:
    """A sentence on the float16 steps the gradient scaler skipped, where it skipped any, or ''."""
    n = run.get("amp_skipped_steps")
    if not n:
        return ""
    return f" Its gradient scaler skipped {n} of {run.get('steps')} steps (a gradient overflowed float16)."


def _time_to(curve: list[dict], target: float) -> float | None:
    for p in curve:
        if p["psnr_db"] >= target:
            return p["time_s"]
    return None


def _psnr_at(curve: list[dict], t: float, offset: float = 0.0) -> float | None:
    """The PSNR of the last curve point at or before ``t`` seconds (a point's time plus ``offset``, the
    priors' seconds for a run that needs them); None where the run trained less than ``t`` or has no
    point by then."""
    if not curve or curve[-1]["time_s"] + offset < t:
        return None
    before = [p["psnr_db"] for p in curve if p["time_s"] + offset <= t]
    return before[-1] if before else None


def _duration(seconds: float) -> str:
    """30 -> "30 s", 300 -> "5 min", 3600 -> "1 h"."""
    if seconds >= 3600 and seconds % 3600 == 0:
        return f"{seconds / 3600:g} h"
    if seconds >= 60 and seconds % 60 == 0:
        return f"{seconds / 60:g} min"
    return f"{seconds:g} s"


def _flat_runs(runs: dict[str, dict], tol_db: float = 0.05) -> list[str]:
    """Labels of the runs whose learning curve has at least two points within ``tol_db`` of each
    other everywhere: a field that learned nothing in its budget (e.g. an MLP whose density died at
    the start), for which a time to a common PSNR measures its first curve point only."""
    flat = []
    for label, r in runs.items():
        ps = [p["psnr_db"] for p in r.get("curve") or []]
        if len(ps) >= 2 and max(ps) - min(ps) <= tol_db:
            flat.append(label)
    return flat


def _f(v, spec=".2f") -> str:
    if v is None:
        return "-"
    if isinstance(v, str):
        return "n/a"
    return format(v, spec)


def _section(title: str, info: dict, command: str, lines: list[str]) -> str:
    where = info.get("gpu", info["cpu"])
    head = (
        f"## {title}\n\n{info['date']}, commit {info['commit']}, {where} (torch {info['torch']}, taichi "
        f"{info['taichi']}, warp {info['warp']}"
        + (f", CUDA {info['cuda']}, driver {info['driver']}" if "gpu" in info else "")
        + f"). Command: `{command}`\n"
    )
    return "\n".join([head, *lines, ""])


def _append(out: Path, text: str) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "report.md", "a") as f:
        f.write(text + "\n")


def _clear_prior_cache(scene: Path) -> None:
    shutil.rmtree(scene / "priors", ignore_errors=True)


def _machine_name(info: dict) -> str:
    """The GPU's name, or the CPU's where there is none (what a speed ratio was measured on)."""
    return info.get("gpu", info["cpu"])


class _SpeedPlan(NamedTuple):
    """What a speed call trains and what it takes over from ``bench.resume``."""

    todo: list[str]  # labels of the runs this call trains (or continues)
    runs: dict[str, dict]  # finished runs taken over, by label
    unfinished: dict[str, dict]  # runs an earlier call stopped (bench.stop_after_s), by label
    prior_s: float | None  # the prior's seconds (None: not computed yet)
    start: dict | None  # the cold / warm start runs (None: none yet)
    old_dir: Path | None  # the folder of the earlier call's speed.partial.json (its run folders)


def _speed_plan(bcfg: dict, scene: Path, info: dict, extra: list[str]) -> _SpeedPlan:
    """The speed runs this call trains, and what it takes over from ``bench.resume`` (a
    speed.partial.json of an earlier call on the same kind of machine, scene, budget and run overrides):
    its finished runs, its unfinished ones (continued here), its prior time and start runs."""
    names = bcfg.get("runs") or list(SPEED_DEFAULT_RUNS)
    if not isinstance(names, list) or any(n not in SPEED_RUN_NAMES for n in names):
        raise InputError("bench config", "runs", f"null or a list of {list(SPEED_RUN_NAMES)}", repr(names))
    if not bcfg.get("resume"):
        return _SpeedPlan([SPEED_RUN_NAMES[n] for n in names], {}, {}, None, None, None)
    path = Path(bcfg["resume"])
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(path, "(file)", "a speed.partial.json written by fastev bench speed", str(e)) from None
    if not isinstance(old, dict) or not isinstance(old.get("runs"), dict) or not isinstance(old.get("machine"), dict):
        raise InputError(path, "runs", "a speed.partial.json written by fastev bench speed", "another JSON document")
    # a ratio is only a ratio on one kind of machine, scene, budget and configuration
    for key, want, got in (
        ("machine", _machine_name(info), _machine_name({"cpu": None, **old["machine"]})),
        ("scene", scene.name, old.get("scene")),
        ("budget", _run_length(bcfg), old.get("budget")),
        ("overrides", list(extra), old.get("overrides")),
    ):
        if got != want:
            raise InputError(path, key, f"{want!r} (this call's)", repr(got))
    done, unfinished = old["runs"], old.get("unfinished") or {}
    todo = [SPEED_RUN_NAMES[n] for n in names if SPEED_RUN_NAMES[n] not in done]
    return _SpeedPlan(todo, done, unfinished, old.get("prior_s"), old.get("start"), path.parent)


def _continue_in(plan: _SpeedPlan, label: str, folder: str, out: Path, budget: str) -> bool:
    """Whether run ``label`` continues an earlier call's unfinished run (copied into ``out / folder``
    first where that call wrote elsewhere, which keeps its folder as it was); refuses one whose budget
    was another or whose folder is gone, naming the partial file."""
    old = plan.unfinished.get(label)
    if not old or not old.get("steps"):  # not stopped, or stopped before its first step: a new run
        return False
    partial = plan.old_dir / "speed.partial.json"
    if old.get("budget") != budget:
        raise InputError(partial, f"unfinished.{label}.budget", f"{budget!r} (this call's)", repr(old.get("budget")))
    src, dst = plan.old_dir / folder, out / folder
    if not (src / "checkpoints").is_dir():
        raise InputError(partial, f"unfinished.{label}", f"its run folder {src} with checkpoints", "no such folder")
    if src.resolve() != dst.resolve():
        shutil.rmtree(dst, ignore_errors=True)
        shutil.copytree(src, dst)
    return True


def _timed_prior(scene: Path, presets: list[str], overrides: list[str], progress: bool) -> dict:
    """The speed suite's prior, computed afresh (its seconds count in the hashgrid's time)."""
    from .priors.scene_prior import compute_scene_prior

    _clear_prior_cache(scene)
    t0 = time.perf_counter()
    compute_scene_prior(scene, load_config(presets, overrides), progress=progress, n_images=2)
    return {"prior_s": time.perf_counter() - t0}


def suite_speed(
    scene: Path, out: Path, bcfg: dict, extra: list[str], progress: bool, execute: Execute | None = None
) -> tuple[dict, list[str]]:
    """hashgrid (all priors), mlp and hashgrid (event loss only) for one budget each. With
    ``bench.runs`` a call trains only some of them (to split the suite over shorter runs) and
    ``bench.resume`` takes over the finished runs of an earlier call; the table comes once hashgrid
    and the MLP are there (event-only is an optional third column), until then the result is marked
    partial. ``bench.mlp_budget_s`` gives the MLP a longer budget of its own."""
    execute = execute or _executor(None, progress)
    info = machine_info()
    plan = _speed_plan(bcfg, scene, info, extra)
    todo, runs, unfinished, prior_s, start = plan.todo, plan.runs, dict(plan.unfinished), plan.prior_s, plan.start
    stop_at = None if bcfg.get("stop_after_s") is None else time.time() + float(bcfg["stop_after_s"])
    hash_label = SPEED_RUNS[0][0]
    specs, budgets = [], {}
    for label, presets, folder in SPEED_RUNS:
        if label not in todo:
            continue
        rcfg = _mlp_bcfg(bcfg) if presets[:1] == ["mlp"] else bcfg
        budgets[label] = _run_length(rcfg)
        more = {"stop_at": stop_at, "resume": _continue_in(plan, label, folder, out, budgets[label])}
        specs.append(_run_spec(label, scene, presets, extra, out / folder, rcfg, True, progress, **more))
    resumed = {spec.name: spec.kwargs["resume"] for spec in specs}
    fresh_hash = hash_label in todo and not resumed[hash_label]
    if fresh_hash:  # hashgrid's time includes computing the priors (a continued run's were timed before)
        prior = RunSpec(
            "priors",
            str(scene / "priors"),
            _timed_prior,
            {"scene": scene, "presets": bcfg["base_presets"], "overrides": extra, "progress": progress},
        )
        prior_s = execute([prior])["priors"]["prior_s"]

    def keep(o: Outcome) -> None:
        if o.status != "done":
            return
        result = {**o.result, "budget": budgets[o.spec.name]}
        if result.get("unfinished"):
            unfinished[o.spec.name] = result
        else:
            unfinished.pop(o.spec.name, None)
            runs[o.spec.name] = result
        # each finished or stopped run is kept at once: a suite cut short (a time limit) still leaves its figures
        write_json(
            out / "speed.partial.json",
            {
                "machine": info,
                "scene": scene.name,
                "budget": _run_length(bcfg),
                "overrides": list(extra),
                "prior_s": prior_s,
                "runs": runs,
                "unfinished": unfinished,
                "start": start,
            },
        )

    execute(specs, keep)
    in_time = stop_at is None or time.time() < stop_at
    if fresh_hash and bcfg.get("start_budget_s") is not None and in_time:  # a user's first and second command
        if torch.cuda.is_available():
            torch.cuda.empty_cache()  # the child processes need the GPU memory this one's runs cached
        start = start_runs(scene, out, bcfg["base_presets"], extra, bcfg, quiet=not progress)
        partial = out / "speed.partial.json"
        if partial.exists():  # kept beside the runs, for a later call's bench.resume
            write_json(partial, {**json.loads(partial.read_text()), "start": start})
    # the specs' order; a stopped run is in ``unfinished`` only
    runs = {label: runs[label] for label in [*[k for k in runs if k not in budgets], *budgets] if label in runs}
    missing = [n for n in SPEED_DEFAULT_RUNS if SPEED_RUN_NAMES[n] not in runs]
    stopped = [n for n, label in SPEED_RUN_NAMES.items() if unfinished.get(label, {}).get("steps")]
    if "hashgrid" in missing or "mlp" in missing or stopped:  # no ratio yet, or a run to continue
        todo_next = [n for n in SPEED_RUN_NAMES if n in missing or n in stopped]
        at = ", ".join(f"{n} at {unfinished[SPEED_RUN_NAMES[n]]['train_s']:.0f} s" for n in stopped)
        return {"partial": True, "runs": runs, "unfinished": unfinished, "prior_s": prior_s, "start": start}, [
            f"speed suite partial: done {[n for n, label in SPEED_RUN_NAMES.items() if label in runs]}, missing "
            f"{missing}" + (f", stopped by bench.stop_after_s ({at} of training)" if stopped else "") + "; "
            f"finish with bench.runs=[{', '.join(todo_next)}] bench.resume={out / 'speed.partial.json'} on the same "
            "kind of machine"
        ]
    # a run not trained (bench.runs without event_only) shows as "-" in its column
    h, m, e, mf = (runs.get(label, {"budget": "not run", "curve": [], "phases_ms": None}) for label, _, _ in SPEED_RUNS)
    common = min(max(p["psnr_db"] for p in h["curve"]), max(p["psnr_db"] for p in m["curve"]))
    th, tm = _time_to(h["curve"], common), _time_to(m["curve"], common)
    th_total = None if th is None else th + prior_s
    res = {
        "runs": runs,
        "prior_s": prior_s,
        "start": start,
        "common_psnr_db": common,
        "time_to_common_s": {"hashgrid": th_total, "mlp": tm},
        "speedup_to_common": (tm / th_total) if th_total and tm else None,
        "step_speedup": m["ms_per_step"] / h["ms_per_step"],
        "rays_per_s_ratio": (h["rays_per_s"] / m["rays_per_s"]) if h["rays_per_s"] and m["rays_per_s"] else None,
    }
    uses_prior = {label: not presets for label, presets, _ in SPEED_RUNS}  # event-only and mlp need no prior
    res["psnr_at_s"] = {
        label: {str(t): _psnr_at(r["curve"], t, prior_s if uses_prior[label] else 0.0) for t in bcfg["equal_times_s"]}
        for label, r in runs.items()
    }
    if plots_available():
        plot_curves(
            out / "speed_psnr_vs_time.png",
            {
                k: (
                    np.array([p["time_s"] for p in r["curve"]]) + (prior_s if uses_prior[k] else 0.0),
                    np.array([p["psnr_db"] for p in r["curve"]]),
                )
                for k, r in runs.items()
            },
            "PSNR (EventNeRF protocol) against training time",
            "seconds (with priors: their time included)",
            "PSNR dB",
        )
    fastev_mlp = SPEED_RUNS[3][0] in runs  # the optional fourth column
    cols = [h, e, m] + ([mf] if fastev_mlp else [])
    extra_head, extra_rule = (" mlp (fastev's set-up) |", "---|") if fastev_mlp else ("", "")

    col_labels = [SPEED_RUNS[i][0] for i in (0, 2, 1, 3)][: len(cols)]  # cols' runs: h, e, m (, mf)

    def row(name: str, key: str, spec: str = ".2f", ratio: str = "") -> str:
        return f"| {name} | " + " | ".join(_f(r.get(key), spec) for r in cols) + f" | {ratio} |"

    def at_row(t: float) -> str:
        got = [res["psnr_at_s"].get(label, {}).get(str(t)) for label in col_labels]
        diff = f"{got[0] - got[2]:+.2f} dB" if got[0] is not None and got[2] is not None else ""
        return f"| PSNR dB at {_duration(t)} (priors included) | " + " | ".join(_f(v) for v in got) + f" | {diff} |"

    phases = sorted(set().union(*[set(r["phases_ms"] or {}) for r in cols]))
    lines = [
        "| | hashgrid (all priors) | hashgrid (event loss only) | mlp (EventNeRF) |"
        + extra_head
        + " ratio hashgrid (priors) / mlp |",
        "|---|---|---|---|" + extra_rule + "---|",
        row("ms per step", "ms_per_step", ratio=f"{_f(res['step_speedup'], '.1f')}x faster"),
        row("rays per second (median)", "rays_per_s", ".3g", f"{_f(res['rays_per_s_ratio'], '.1f')}x"),
        "| training budget | "
        + " | ".join(r.get("budget", _run_length(bcfg)).removesuffix(" per run") for r in cols)
        + " | |",
        row("steps", "steps", "d"),
        row("peak GPU memory MiB", "peak_gpu_mib", ".0f"),
        row("final PSNR dB (EventNeRF protocol)", "psnr_db"),
        row("SSIM", "ssim", ".3f"),
        row("depth AbsRel", "depth_abs_rel", ".3f"),
        f"| seconds to {common:.2f} dB (priors: + {prior_s:.1f} s) | {_f(th_total, '.1f')} | "
        f"{_f(_time_to(e['curve'], common), '.1f')} | {_f(tm, '.1f')} |"
        + (f" {_f(_time_to(mf['curve'], common), '.1f')} |" if fastev_mlp else "")
        + f" {_f(res['speedup_to_common'], '.1f')}x |",
        *[at_row(t) for t in bcfg["equal_times_s"]],
        "",
        "Per-phase ms per step (synchronised, from extra profiled steps):",
        "",
        "| phase | hashgrid (all priors) | hashgrid (event loss only) | mlp |" + extra_head,
        "|---|---|---|---|" + extra_rule,
        *[f"| {p} | " + " | ".join(_f((r["phases_ms"] or {}).get(p), ".3f") for r in cols) + " |" for p in phases],
        *(["", *report_lines(start)] if start else []),
        "",
        "![PSNR against time](speed_psnr_vs_time.png)"
        if plots_available()
        else f"(no speed_psnr_vs_time.png: {PLOTS_EXTRA})",
    ]
    res["flat_runs"] = _flat_runs(runs)
    for label in res["flat_runs"]:
        ps = [p["psnr_db"] for p in runs[label]["curve"]]
        lines += [
            "",
            f"**{label} did not learn in its budget**: its PSNR stayed within {max(ps) - min(ps):.2f} dB of "
            f"{ps[0]:.2f} dB at all {len(ps)} curve points, so a time to {common:.2f} dB measures its first "
            "curve point, not convergence." + _empty_start_note(runs[label]) + _skipped_note(runs[label]),
        ]
    return res, lines


def _table(runs: dict[str, dict]) -> list[str]:
    colour = any(r.get("psnr_db_channels") for r in runs.values())  # a colour scene: PSNR of R, G, B too
    lines = [
        "| run | PSNR dB | " + ("PSNR dB R / G / B | " if colour else "") + "SSIM | LPIPS | depth AbsRel | steps | "
        "PSNR dB (log variant) |",
        "|---|---|---|---|---|---|---|" + ("---|" if colour else ""),
    ]
    for k, r in runs.items():
        lp = r["lpips"] if not isinstance(r["lpips"], str) else None
        per = " / ".join(_f(v) for v in (r.get("psnr_db_channels") or {}).values()) or "n/a"
        lines.append(
            f"| {k} | {_f(r['psnr_db'])} | " + (f"{per} | " if colour else "") + f"{_f(r['ssim'], '.3f')} | "
            f"{_f(lp, '.3f')} | {_f(r['depth_abs_rel'], '.3f')} | {r['steps']} | {_f(r['psnr_log_db'])} |"
        )
    lp = next((r["lpips"] for r in runs.values() if isinstance(r["lpips"], str)), None)
    if lp:
        lines.append(f"\nLPIPS {lp}.")
    return lines


def _short(label: str) -> str:
    """A row label short enough for a tile: "sampling: random patches" -> "random patches",
    "without geometry loss" -> "no geometry loss", "full (density ...)" -> "full"; a parenthesis that
    adds a loss stays: "sampling: EventNeRF pixels (+ geo)" -> "EventNeRF pixels + geo"."""
    head, _, paren = label.partition(" (")
    extra = " " + paren.rstrip(")") if paren.startswith("+") else ""
    return head.removeprefix("sampling: ").replace("without ", "no ") + extra


def curves_image(path: Path, runs: dict[str, dict], by_steps: bool, title: str) -> Path:
    """Every run's learning curve (PSNR on the curve views, EventNeRF protocol) in one plot at ``path``:
    against training steps (``by_steps``: the runs of an equal-steps suite) or training seconds."""
    key = "step" if by_steps else "time_s"
    series = {
        _short(k): (np.array([q[key] for q in r["curve"]], float), np.array([q["psnr_db"] for q in r["curve"]], float))
        for k, r in runs.items()
        if r.get("curve")
    }
    return plot_curves(path, series, title, "training steps" if by_steps else "training seconds", "PSNR dB")


def _curves_line(out: Path, suite: str, runs: dict[str, dict], bcfg: dict) -> str:
    """The suite's curve image (``SUITE_curves.png``) and its Markdown line."""
    by_steps = bcfg.get("steps") is not None
    if not plots_available():
        return f"(no {suite}_curves.png: {PLOTS_EXTRA})"
    curves_image(
        out / f"{suite}_curves.png",
        runs,
        by_steps,
        f"{suite}: PSNR on {bcfg['curve_views']} view(s) every {bcfg['curve_every']} steps",
    )
    return f"![{suite}_curves]({suite}_curves.png)"


def _image_row(out: Path, name: str, runs: dict[str, dict]) -> str:
    tiles, labels = [], []
    for k, r in runs.items():
        panel = Path(r["run"]) / "eval" / "view_000.png"
        if panel.is_file():
            import cv2

            img = cv2.imread(str(panel))[LABEL_BAND:]  # the eval panel's own labels are dropped
            w = img.shape[1] // (5 if img.shape[1] > 4 * img.shape[0] else 4)
            if not tiles:
                tiles.append(img[:, : w - 4])  # each tile is followed by 4 px of padding
                labels.append("ground truth")
            tiles.append(img[:, w : 2 * w - 4])
            labels.append(_short(k))
    if tiles:
        h = min(t.shape[0] for t in tiles)
        save_panel(out / f"{name}.png", [t[:h] for t in tiles], labels)
    return f"![{name}]({name}.png)"


def suite_ablation(
    scene: Path, out: Path, bcfg: dict, extra: list[str], progress: bool, rows=None, execute: Execute | None = None
):
    rows = rows or ABLATIONS
    runs = (execute or _executor(None, progress))(
        [
            _run_spec(label, scene, presets, extra, out / f"ablation_{i}", bcfg, False, progress)
            for i, (label, presets) in enumerate(rows)
        ]
    )
    return {"runs": runs}, [
        *_table(runs),
        "",
        _image_row(out, "ablation_row", runs),
        "",
        _curves_line(out, "ablation", runs, bcfg),
    ]


def suite_windows(scene: Path, out: Path, bcfg: dict, extra: list[str], progress: bool, execute: Execute | None = None):
    runs = (execute or _executor(None, progress))(
        [
            _run_spec(
                f"{label}, max window {size}",
                scene,
                presets,
                [*extra, f"train.window.max_frames={size}"],
                out / f"windows_{label[:5]}_{size}",
                bcfg,
                False,
                progress,
            )
            for size in bcfg["window_sizes"]
            for label, presets in (("priors", []), ("event only", ["event_only"]))
        ]
    )
    spread = {
        lab: float(np.ptp([r["psnr_db"] for k, r in runs.items() if k.startswith(lab)]))
        for lab in ("priors", "event only")
    }
    return {"runs": runs, "psnr_spread_db": spread}, [
        *_table(runs),
        "",
        f"PSNR spread across window sizes: priors {spread['priors']:.2f} dB, event only {spread['event only']:.2f} dB.",
        "",
        _curves_line(out, "windows", runs, bcfg),
    ]


def _resimulation_config(scene: Path, overrides: list[str]) -> dict:
    """The simulate settings a simulated scene was made with (scene.yaml extra.config), with
    ``simulate.*`` overrides: the same scene (mesh, size, path, seed) with other event settings."""
    from .config import apply_overrides, merge
    from .scene import Scene

    meta = scene / "scene.yaml"
    stored = Scene.load(scene, load_gt=False).meta.extra.get("config")
    if not isinstance(stored, dict):
        raise InputError(
            meta,
            "extra.config",
            "the simulate settings `fastev simulate` stores (the noise suite "
            "simulates the same scene again with more noise, so it needs a simulated scene)",
            "missing (a converted or recorded scene?)",
        )
    # the defaults first, so that a scene written before a setting existed still simulates
    cfg = merge(load_config()["simulate"], stored, f"{meta} extra.config")
    return apply_overrides({"simulate": cfg}, overrides)["simulate"]


def suite_noise(
    scene: Path,
    out: Path,
    bcfg: dict,
    extra: list[str],
    progress: bool,
    sim_overrides: list[str],
    execute: Execute | None = None,
):
    from .sim.simulate import simulate

    noisy = out / "noisy_scene"
    n = bcfg["noise"]
    ov = [
        *sim_overrides,
        f"simulate.events.threshold_sigma={n['threshold_sigma']}",
        f"simulate.events.shot_noise_rate={n['shot_noise_rate']}",
        f"simulate.events.leak_rate={n['leak_rate']}",
        f"simulate.events.refractory={n['refractory']}",
    ]
    simulate(_resimulation_config(Path(scene), ov), noisy, progress=progress, overwrite=True)
    notes, res, specs = [], {"noise": n}, []

    def run(label: str, sc: Path, presets: list[str], overrides: list[str], folder: str) -> None:
        specs.append(_run_spec(label, sc, presets, overrides, out / folder, bcfg, False, progress))

    for sname, sc in (("clean", scene), ("noisy", noisy)):
        for label, presets in (("full", []), ("event only", ["event_only"])):
            run(f"{sname}, {label}", sc, presets, extra, f"noise_{sname}_{label[:5]}")
    if bcfg["noise_remedies"]:
        run(
            "noisy, full, per-pixel thresholds",
            noisy,
            [],
            [*extra, "train.event.pixel_thresholds=true"],
            "noise_noisy_pixel",
        )
        filtered, dropped, total = _filtered_copy(noisy, out / "noisy_filtered_scene", bcfg["noise_filter_ms"] / 1e3)
        res["noise_filter"] = {"dt_ms": bcfg["noise_filter_ms"], "dropped": dropped, "events": total}
        run("noisy, full, noise filter", filtered, [], extra, "noise_noisy_filter")
        if n["refractory"] > 0:
            run(
                "noisy, full, refractory bound",
                noisy,
                [],
                [*extra, "train.event.refractory_s=scene"],
                "noise_noisy_refractory",
            )
            run(
                "noisy, full, per-pixel thresholds + refractory bound",
                noisy,
                [],
                [*extra, "train.event.pixel_thresholds=true", "train.event.refractory_s=scene"],
                "noise_noisy_pixel_refractory",
            )
    runs = (execute or _executor(None, progress))(specs)
    if bcfg["noise_remedies"]:
        th = runs["noisy, full, per-pixel thresholds"].get("pixel_thresholds") or {}
        if "log_correlation" in th:
            notes.append(
                f"Per-pixel thresholds: learned on {100 * th['seen_fraction']:.0f} % of the pixel-polarities; "
                f"log correlation with the simulator's {th['log_correlation']:.2f}, RMS log error "
                f"{th['rms_log_error_learned']:.3f} against one C's {th['rms_log_error_global']:.3f}."
            )
        notes.append(
            f"Noise filter: {dropped:,} of {total:,} events dropped (no neighbour within "
            f"{bcfg['noise_filter_ms']:g} ms)."
        )
        r = runs.get("noisy, full, refractory bound")
        share = ((r or {}).get("refractory") or {}).get("rate_limited_event_share")
        if share is not None:
            notes.append(
                f"Refractory bound: {100 * share:.1f} % of the noisy scene's events come within "
                f"{r['refractory']['slack']:g} x {1e3 * n['refractory']:g} ms of another at their pixel; "
                "the windows holding them count as lower bounds in the event and gradient losses."
            )
    res["runs"] = runs
    return res, [
        f"Noisy scene: {n}.",
        "",
        *_table(runs),
        *([""] + notes if notes else []),
        "",
        _curves_line(out, "noise", runs, bcfg),
    ]


def _filtered_copy(scene: Path, out: Path, dt: float) -> tuple[Path, int, int]:
    """``scene`` converted to ``out`` through the background-activity filter (``fastev convert
    --filter-noise``); (out, events dropped, events before)."""
    from .scene.convert import convert

    rec = convert(scene, out, overwrite=True, progress=False, noise_filter_s=dt).meta.extra["noise_filter"]
    return out, rec["dropped"], rec["events_in"]


def run_suite(
    suite: str,
    scene: Path | None,
    out: Path,
    quick: bool = False,
    extra: list[str] = (),
    progress: bool = True,
    command: str = "",
    presets: list[str] = (),
    ray: RayOptions | None = None,
) -> Path:
    """Run one suite; scene None simulates the built-in scene (tiny with ``quick``) into ``out``. ``ray``:
    the suite's runs are tasks on that Ray cluster (``out`` and the scene on a filesystem every node
    shares), else they run here one after the other."""
    cfg = merged_config([], [o for o in extra if o.startswith("bench.")])
    bcfg = copy.deepcopy(cfg["bench"])
    quick_sizes = bcfg.get("quick") or {}
    if quick:  # the tiny sizes, except where the command line set a bench entry itself
        given = {o.split("=", 1)[0].removeprefix("bench.").split(".")[0] for o in extra if o.startswith("bench.")}
        bcfg.update({k: v for k, v in quick_sizes.items() if k not in given})
    # every bench setting is checked here, before any simulation or training
    bcfg = to_dict(build(BenchSettings, bcfg, "bench", cfg.sources))
    bcfg.pop("quick")
    bcfg["base_presets"] = (["bench_quick"] if quick else []) + list(presets)
    extra = [o for o in extra if not o.startswith("bench.")]
    extra, sim_ov = list(extra), []
    # the overrides given for every run are checked before the scene is simulated or a run starts
    from .train.run_folder import check_train_config

    check_train_config(
        load_config(bcfg["base_presets"], [o for o in extra if o.startswith("train.")])["train"], "command line"
    )
    if ray is not None:  # the workers' own folders are not this one's
        out, scene = Path(out).resolve(), None if scene is None else Path(scene).resolve()
    with ray_session(ray) as session:  # one Ray connection for all the suite's runs
        if session is not None:  # a GPU request no node can meet fails before the scene is simulated
            gpus_per_task(session, ray.gpus_per_task)
        return _run_checked(suite, scene, out, bcfg, extra, sim_ov, progress, command, ray)


def _run_checked(
    suite: str,
    scene: Path | None,
    out: Path,
    bcfg: dict,
    extra: list[str],
    sim_ov: list[str],
    progress: bool,
    command: str,
    ray: RayOptions | None,
) -> Path:
    """run_suite once its settings are checked."""
    if scene is None:
        from .sim.simulate import simulate

        scene = out / "scene"
        if not (scene / "scene.yaml").is_file():
            simulate(load_config(bcfg["base_presets"], sim_ov)["simulate"], scene, progress=progress)
    (out / DONE_FILE).unlink(missing_ok=True)  # the finished runs of this invocation only
    info = machine_info()
    fn = {"speed": suite_speed, "ablation": suite_ablation, "windows": suite_windows}.get(suite)
    if suite != "noise" and fn is None:
        raise ValueError(f"unknown suite {suite!r}; one of {SUITES}")
    execute = _executor(ray, progress)
    if suite == "noise":
        res, lines = suite_noise(Path(scene), out, bcfg, extra, progress, sim_ov, execute=execute)
    else:
        res, lines = fn(Path(scene), out, bcfg, extra, progress, execute=execute)
    if res.get("partial"):  # a split speed suite: no table yet (speed.partial.json holds the runs)
        print("\n".join(lines), file=sys.stderr if not progress else sys.stdout)
        return out / "speed.partial.json"
    write_json(out / f"{suite}.json", {"machine": info, "bench": bcfg, "scene": str(scene), **res})
    length = _run_length(bcfg) + (
        f", mlp {bcfg['mlp_budget_s']:g} s" if suite == "speed" and bcfg.get("mlp_budget_s") else ""
    )
    _append(out, _section(f"{suite} ({Path(scene).name}, {length})", info, command or f"fastev bench {suite}", lines))
    print("\n".join(lines), file=sys.stderr if not progress else sys.stdout)
    return out / "report.md"
