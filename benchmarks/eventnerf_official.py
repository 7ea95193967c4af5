"""EventNeRF's released code as the baseline, trained and scored on a fastev scene as ``fastev bench speed``
scores fastev's runs.

    python benchmarks/eventnerf_official.py --eventnerf /path/to/EventNeRF --scene scenes/spot \\
        --out bench/official --budget-s 240 --checkpoint-every-s 60 [--dry-run] [KEY=VALUE ...]

EventNeRF's code (https://github.com/r00tman/EventNeRF, CC BY-NC-SA 4.0) is not part of fastev: this
script takes the path of one's own checkout and runs it unmodified.

1. The scene is exported with fastev's EventNeRF writer (``fastev convert SCENE OUT/data/NAME --to
   eventnerf``) and fitted to its loader (benchmarks/eventnerf_official_layout.py: the cameras moved into
   the unit sphere, >= 3 validation views, the splits "curve" and "eval" holding the ground-truth views
   ``fastev bench speed`` scores: bench.curve_views evenly spaced, the first bench.eval_views).
2. OUT/eventnerf.txt is the checkout's configs/nerf/lego.txt (``--template``) with this run's data,
   window (train.window.max_frames), event threshold and log eps (the scene's, as fastev's trainer takes
   them), colour layout (is_colored for bayer_rggb), seed_offset (``--seed-offset``, default train.seed;
   EventNeRF's own generator, so not the same start as fastev's at that seed), one GPU, a checkpoint every
   ``--save-every`` steps, a log line every step and no periodic view renders.
3. ``python ddp_train_nerf.py --config OUT/eventnerf.txt`` runs in the checkout, with
   benchmarks/eventnerf_official_shim first on PYTHONPATH (matplotlib >= 3.9 lacks the
   ``cm.get_cmap`` it calls), until its own step times (``iter_time``, which leave out its logging,
   renders and checkpoints, as fastev's step clock does) add up to ``--budget-s`` (default
   bench.mlp_budget_s, else bench.budget_s), or for ``--steps``.
4. The checkpoint last before every ``--checkpoint-every-s`` seconds of that clock, and the last one, are
   rendered with ``python ddp_test_nerf.py --ckpt_path CKPT --render_splits curve[,eval] --is_cycled True``
   and scored with fastev's protocol (``fastev.evaluation.protocol.evaluate_images``, EventNeRF's fit)
   against the scene's gt.npz: PSNR and SSIM on the curve views at every point (as bench's curve), the
   full evaluation on the eval views at the last one.
5. OUT/official.json and OUT/official.md hold the figures (time, steps, PSNR, SSIM); --dry-run prints
   the commands and settings without running anything.

The scene must have ground-truth views and the sensor size the checkout's data_loader_split.py
hard-codes (346 x 260). Its renders are 8-bit PNGs, 3 channels; a mono scene is scored on their mean.

EventNeRF's code needs a CUDA GPU: on a CPU it stops at its first CUDA call
(``torch.cuda.get_device_properties``; no environment variable gives it a CPU path). The Python that
runs it (``--python``, default this one) needs torch with CUDA, numpy, configargparse, imageio,
opencv-python (cv2), numba (with llvmlite), matplotlib and tensorboardX (with protobuf). Its
environment.yml pins torch 1.10 (CUDA 11.3, Python 3.9), which predates the H100; these current
versions hold every API it calls (torch 2.x warns that ``torch.cuda.amp`` is deprecated; torch.load's
weights-only default reads its checkpoints)::

    pip install torch==2.13.0 numpy==2.4.6 configargparse==1.10.2 imageio==2.38.2 \\
        opencv-python-headless==5.1.0.95 numba==0.68.1 llvmlite==0.50.0 matplotlib==3.11.2 \\
        tensorboardX==2.6.5 protobuf==7.37.1
"""

from __future__ import annotations

import argparse
import shlex
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
from eventnerf_official_layout import check_sensor, config_text, curve_views, eval_views, lay_out, parse_config
from eventnerf_official_run import (
    SHIM_DIR,
    Checkpoint,
    checkpoints,
    environment,
    pick,
    render,
    render_command,
    render_dir,
    train,
    train_command,
)

from fastev.config import load_config, stage_settings
from fastev.errors import InputError, TrainingError, run_reporting_errors
from fastev.evaluation.protocol import evaluate_images
from fastev.evaluation.run import reference_views
from fastev.io_utils import atomic_folder, write_json, write_text
from fastev.model import event_settings
from fastev.scene import Scene
from fastev.scene.convert import convert
from fastev.scene.formats.eventnerf import EVENTNERF_POSES
from fastev.settings.train import TrainSettings

EXPNAME = "official"
NO_PERIODIC_RENDERS = 10**9  # i_img: only the first step renders its validation and training view
EVENTNERF_GAMMA = 2.2  # its event loss takes log(rgb ** 2.2 + tonemap_eps)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--eventnerf", type=Path, required=True, help="a checkout of EventNeRF's code")
    p.add_argument("--scene", type=Path, required=True, help="a fastev scene folder with ground-truth views")
    p.add_argument("--out", type=Path, required=True, help="output folder (its data/, logs/ are replaced)")
    p.add_argument("--budget-s", type=float, help="seconds of its step clock (default bench.mlp_budget_s/budget_s)")
    p.add_argument("--steps", type=int, help="train this many steps instead of a budget")
    p.add_argument("--checkpoint-every-s", type=float, default=60.0, help="seconds between curve points")
    p.add_argument("--save-every", type=int, default=100, help="its i_weights: steps between checkpoints")
    p.add_argument("--seed-offset", type=int, help="its seed_offset (default train.seed)")
    p.add_argument("--template", default="configs/nerf/lego.txt", help="config in the checkout to start from")
    p.add_argument("--python", default=sys.executable, help="the Python that runs EventNeRF's code")
    p.add_argument("--poses-count", type=int, help="training poses of the export (default EventNeRF's 1001)")
    p.add_argument("--preset", action="append", default=[], help="fastev preset after 'mlp' (repeatable)")
    p.add_argument("--keep-checkpoints", action="store_true", help="keep the checkpoints that were not rendered")
    p.add_argument("--dry-run", action="store_true", help="print the commands and settings, run nothing")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="fastev settings (bench.*, eval.*, train.*)")
    a = p.parse_args(argv)
    for name in ("budget_s", "checkpoint_every_s"):
        v = getattr(a, name)
        if v is not None and not v > 0:
            raise InputError("command line", f"--{name.replace('_', '-')}", "a positive number of seconds", str(v))
    for name in ("steps", "save_every", "poses_count"):
        v = getattr(a, name)
        if v is not None and v < 1:
            raise InputError("command line", f"--{name.replace('_', '-')}", "a positive integer", str(v))
    if a.steps is not None and a.budget_s is not None:
        raise InputError("command line", "--steps", "either --steps or --budget-s", "both")
    if a.steps is not None and a.steps % a.save_every:
        raise InputError(
            "command line", "--steps", f"a multiple of --save-every ({a.save_every}): its last checkpoint", str(a.steps)
        )
    return a


def _template(checkout: Path, name: str) -> Path:
    path = checkout / name
    if not path.is_file():
        raise InputError(checkout, "--template", "a configargparse file of the checkout (configs/nerf/lego.txt)", name)
    return path


def _settings(a: argparse.Namespace, cfg: dict, scene: Scene, out: Path) -> dict:
    """The config keys this run sets in the template."""
    C, eps, gamma = event_settings(scene, stage_settings(TrainSettings, cfg["train"], "train"))
    if abs(gamma - EVENTNERF_GAMMA) > 1e-9:
        warnings.warn(f"the scene's gamma is {gamma:g}; EventNeRF's event loss uses 2.2", stacklevel=2)
    settings = {
        "datadir": out / "data",
        "scene": scene.root.name,
        "expname": EXPNAME,
        "basedir": out / "logs",
        "winsize": int(cfg["train"]["window"]["max_frames"]),
        "is_colored": scene.meta.color == "bayer_rggb",
        "event_threshold": C,
        "tonemap_eps": eps,
        "seed_offset": a.seed_offset if a.seed_offset is not None else int(cfg["train"]["seed"]),
        "world_size": 1,
        "trainskip": 1,
        "testskip": 1,
        "i_print": 1,
        "i_img": NO_PERIODIC_RENDERS,
        "i_weights": a.save_every,
    }
    if a.steps is not None:  # steps 0..N_iters - 1: the checkpoint of step --steps is the last
        settings["N_iters"] = a.steps + 1
    return settings


def _commit(checkout: Path) -> str:
    r = subprocess.run(["git", "-C", str(checkout), "rev-parse", "HEAD"], capture_output=True, text=True)
    return r.stdout.strip() if r.returncode == 0 else "unknown (not a git checkout)"


def _score(folder: Path, views: list[int], scene: Scene, eval_cfg: dict) -> dict:
    """fastev's protocol on ddp_test_nerf.py's renders ``folder/NNNNNN.png`` of the ground-truth ``views``."""
    images = []
    for i in views:
        f = folder / f"{i:06d}.png"
        img = cv2.imread(str(f), cv2.IMREAD_COLOR)
        if img is None:
            raise TrainingError(f"{f}: ddp_test_nerf.py wrote no render of ground-truth view {i}")
        if img.shape[:2] != (scene.camera.height, scene.camera.width):
            raise InputError(
                f, "image", f"{scene.camera.width} x {scene.camera.height}", f"{img.shape[1]} x {img.shape[0]}"
            )
        images.append(img[..., ::-1])
    pred = np.stack(images).astype(np.float32) / 255.0
    gt = scene.gt.intensity[views]
    if gt.ndim == 3:  # a mono scene: EventNeRF renders 3 channels trained on the same events
        pred = pred.mean(-1)
    ref = reference_views(gt, pred.shape, scene.root / "gt.npz")
    metrics, _ = evaluate_images(pred, ref, eval_cfg)
    return metrics


def _point(c: Checkpoint, metrics: dict) -> dict:
    """A checkpoint's row: its step, its times, and the EventNeRF-protocol PSNR and SSIM of its renders."""
    m = metrics["eventnerf"]
    return {"step": c.step, "train_s": c.train_s, "wall_s": c.wall_s, "psnr_db": m["psnr_db"], "ssim": m["ssim"]}


def _markdown(r: dict) -> str:
    f = r["final"]
    lines = [
        f"## EventNeRF's released code on {r['scene']}",
        "",
        f"fastev commit {r['machine'].get('commit')}, EventNeRF {r['eventnerf']['commit']}, "
        f"{r['machine'].get('gpu', 'no GPU seen by fastev')}, {r['machine'].get('date')}: `{r['command']}`",
        "",
        f"| step | train s | wall s | PSNR dB (EventNeRF protocol, {len(r['curve_views'])} views) | SSIM |",
        "|---|---|---|---|---|",
        *(
            f"| {p['step']} | {p['train_s']:.1f} | {p['wall_s']:.1f} | {p['psnr_db']:.2f} | {p['ssim']:.3f} |"
            for p in r["curve"]
        ),
        "",
        f"Last checkpoint, step {f['step']}, {f['train_s']:.1f} s of its step clock ({f['wall_s']:.1f} s after "
        f"launch), on {len(r['eval_views'])} evaluation views: PSNR **{f['psnr_db']:.2f}** dB, SSIM "
        f"{f['ssim']:.3f}, LPIPS {f['lpips'] if isinstance(f['lpips'], str) else format(f['lpips'], '.3f')}. "
        f"Median step {r['ms_per_step']:.2f} ms over {r['steps_logged']} steps; its set-up before the first "
        f"step {r['setup_s']:.1f} s.",
    ]
    return "\n".join(lines) + "\n"


def _commands(
    a: argparse.Namespace,
    checkout: Path,
    out: Path,
    config: Path,
    budget_s: float | None,
    settings: dict,
    layout_note: str,
) -> str:
    """The --dry-run text: each step's command (or, for the steps this script does itself, what it does)."""
    env = f"PYTHONPATH={shlex.quote(str(SHIM_DIR))}${{PYTHONPATH:+:$PYTHONPATH}} PYTHONUNBUFFERED=1"
    exp = out / "logs" / EXPNAME
    ckpt = exp / "model_STEP.pth"
    export = ["fastev", "convert", str(a.scene), str(out / "data" / a.scene.resolve().name), "--to", "eventnerf"]
    if a.poses_count:
        export += ["--poses-count", str(a.poses_count)]
    stop = f"until its summed iter_time reaches {budget_s:g} s" if budget_s else f"for {a.steps} steps"
    return "\n".join(
        [
            "# 1. export (fastev)",
            shlex.join([*export, "--overwrite"]),
            f"# 2. lay out for EventNeRF's loader: {layout_note}",
            f"# 3. config {config}: {checkout / a.template} with",
            *(f"#      {k} = {v}" for k, v in settings.items()),
            f"# 4. train, {stop} (then its process group is stopped)",
            f"cd {shlex.quote(str(checkout))} && {env} {shlex.join(train_command(a.python, config))}",
            f"# 5. render the checkpoint last before every {a.checkpoint_every_s:g} s of training (curve), "
            "and the last (curve and eval)",
            f"cd {shlex.quote(str(checkout))} && {env} {shlex.join(render_command(a.python, config, ckpt, ['curve']))}",
            f"cd {shlex.quote(str(checkout))} && {env} "
            f"{shlex.join(render_command(a.python, config, ckpt, ['curve', 'eval']))}",
            f"# 6. score {exp}/render_{{curve,eval}}_STEP/NNNNNN.png against "
            f"{a.scene / 'gt.npz'} (fastev.evaluation.protocol.evaluate_images); write {out / 'official.json'}, "
            f"{out / 'official.md'}",
        ]
    )


def main(argv: list[str] | None = None) -> int:
    a = parse_args(argv)
    cfg = load_config(["mlp", *a.preset], a.overrides)
    checkout, out = a.eventnerf.resolve(), a.out.resolve()
    template = _template(checkout, a.template)
    scene = Scene.load(a.scene)
    if scene.gt is None or scene.gt.intensity is None:
        raise InputError(scene.root, "gt.npz", "ground-truth intensity views to score the renders against")
    check_sensor(checkout, scene)
    n_gt = len(scene.gt)
    curve = curve_views(n_gt, int(cfg["bench"]["curve_views"]))
    final = eval_views(n_gt, cfg["bench"]["eval_views"])
    budget_s = None if a.steps is not None else a.budget_s or cfg["bench"]["mlp_budget_s"] or cfg["bench"]["budget_s"]
    settings = _settings(a, cfg, scene, out)
    poses = a.poses_count or EVENTNERF_POSES
    if poses <= 1 + settings["winsize"]:
        raise InputError(
            "command line",
            "--poses-count",
            f"more than 1 + winsize = {1 + settings['winsize']} training poses (EventNeRF's loader drops the first "
            "1 + winsize; train.window.max_frames sets winsize)",
            str(poses),
        )
    config = out / "eventnerf.txt"
    name = scene.root.name
    if a.dry_run:
        note = (
            "cameras moved into the unit sphere (train.mlp.sphere), >= 3 validation views, "
            f"split curve = ground-truth views {curve}, split eval = views {final}"
        )
        print(_commands(a, checkout, out, config, budget_s, settings, note))
        return 0

    with atomic_folder(out / "data", overwrite=True) as tmp:
        convert(a.scene, tmp / name, to="eventnerf", n_poses=a.poses_count, progress=True)
        layout = lay_out(tmp / name, scene, cfg["train"]["mlp"]["sphere"], curve, final)
    write_text(config, config_text(template.read_text(), settings))
    if parse_config(config.read_text()).get("expname") != EXPNAME:
        raise InputError(config, "expname", f"{EXPNAME} (the template's keys could not be set)")
    exp = out / "logs" / EXPNAME
    if exp.exists():
        shutil.rmtree(exp)  # EventNeRF resumes from any checkpoint it finds there
    exp.mkdir(parents=True)
    env = environment()
    run = train(train_command(a.python, config), checkout, env, out / "train.log", budget_s)
    ckpts = checkpoints(exp, run)
    if not ckpts:
        last = max(run.step_times, default=0)
        ran = f"after step {last} ({run.train_s(last):.1f} s of its step clock)" if last else "before its first step"
        raise TrainingError(
            f"no complete checkpoint in {exp}: training stopped {ran}, before its first checkpoint "
            f"(every {a.save_every} steps): a larger --budget-s or a smaller --save-every"
        )
    chosen = pick(ckpts, a.checkpoint_every_s, budget_s)
    curve_cfg = {**cfg["eval"], "also_log_variant": False, "lpips": "off"}  # as bench's curve points
    points, render_s = [], 0.0
    for c in chosen:
        last = c is chosen[-1]
        splits = ["curve", "eval"] if last else ["curve"]
        render_s += render(
            render_command(a.python, config, c.path, splits), checkout, env, out / f"render_{c.step:06d}.log"
        )
        points.append(_point(c, _score(render_dir(exp, "curve", c.step), curve, scene, curve_cfg)))
        if last:
            fm = _score(render_dir(exp, "eval", c.step), final, scene, cfg["eval"])
    if not a.keep_checkpoints:
        for c in ckpts:
            if c not in chosen:
                c.path.unlink()
    from fastev.machine import machine_info  # here: it initialises CUDA in this process

    e = fm["eventnerf"]
    result = {
        "scene": str(a.scene),
        "command": shlex.join(["python", "benchmarks/eventnerf_official.py", *(argv or sys.argv[1:])]),
        "machine": machine_info(),
        "eventnerf": {"checkout": str(checkout), "commit": _commit(checkout), "config": str(config)},
        "layout": layout,
        "budget_s": budget_s,
        "steps_requested": a.steps,
        "stopped_at_budget": run.stopped_at_budget,
        "save_every_steps": a.save_every,
        "checkpoint_every_s": a.checkpoint_every_s,
        "steps_logged": len(run.step_times),
        "ms_per_step": 1e3 * float(np.median(list(run.step_times.values()))),
        "setup_s": run.first_step_wall_s,
        "first_step_view_renders_s": run.view_renders_s,
        "render_s": render_s,
        "curve_views": curve,
        "eval_views": final,
        "curve": points,
        "final": {
            **_point(chosen[-1], fm),
            "psnr_db_channels": e.get("psnr_db_channels"),
            "lpips": e["lpips"],
            "psnr_log_db": fm.get("log", {}).get("psnr_db"),
            "psnr_raw_db": fm["raw"]["psnr_db"],
        },
    }
    write_json(out / "official.json", result)
    write_text(out / "official.md", _markdown(result))
    print(_markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(run_reporting_errors("eventnerf_official", lambda: main(None)))
