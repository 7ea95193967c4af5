"""fastev demo: simulate the built-in scene, compute its priors, train, evaluate, render.

Needs no file and no download. On a CUDA machine it runs the full-size scene; on a CPU it uses the
smaller `demo_cpu` preset so that the whole demo takes a few minutes. Training runs a fixed number of
seeded steps (the preset's `train.steps`, or --steps), so its result does not depend on the machine's load.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch

from ..config import load_settings
from .common import int_at_least


def register(sub) -> None:
    p = sub.add_parser("demo", help="the end-to-end demo on the built-in scene", description=__doc__)
    p.add_argument("--out", default="fastev-demo", help="folder for the scene, the run and the images")
    p.add_argument("--steps", type=int_at_least(1), default=None, help="training steps (default: the preset's)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier demo in --out")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..evaluation.novel import render_run
    from ..evaluation.run import evaluate_run
    from ..sim.simulate import simulate
    from ..train.run_folder import check_train_config
    from ..train.trainer import Trainer

    out = Path(args.out)
    presets = ["demo"] if torch.cuda.is_available() else ["demo", "demo_cpu"]
    # every stage's settings are checked before the scene is simulated: a bad one leaves no folder
    settings = load_settings(presets, [] if args.steps is None else [f"train.steps={args.steps}"])
    check_train_config(settings.train, "demo config")
    cfg = settings.to_dict()
    say = (lambda m: None) if args.quiet else (lambda m: print(f"[fastev demo] {m}", file=sys.stderr))
    say(f"presets {presets}; simulating the built-in scene into {out / 'scene'}")
    simulate(cfg["simulate"], out / "scene", progress=not args.quiet, overwrite=args.overwrite)
    run_dir = out / "run"
    if args.overwrite and run_dir.exists():
        import shutil

        shutil.rmtree(run_dir)
    say("training (priors are computed first and cached in the scene folder)")
    summary = Trainer(out / "scene", cfg, run_dir, progress=not args.quiet).run()
    say("evaluating against the ground-truth views")
    metrics = evaluate_run(run_dir, settings.eval, progress=not args.quiet)
    say("rendering novel views")
    written = render_run(run_dir, settings.render, progress=not args.quiet)
    report = {
        "train_time_s": round(summary["train_time_s"], 1),
        "steps": summary["steps"],
        "device": summary["device"],
        "psnr_db_eventnerf_protocol": round(metrics["eventnerf"]["psnr_db"], 2),
        "ssim": metrics["eventnerf"]["ssim"],
        "depth": metrics.get("depth"),
        "images": {
            "evaluation panels": str(run_dir / "eval"),
            "novel views": str(run_dir / "render"),
            "video": written["video"],
            "loss curve": str(run_dir / "loss.png"),
            "validation renders": str(run_dir / "val"),
            "scene preview": str(out / "scene" / "preview.png"),
        },
    }
    print(json.dumps(report, indent=2, default=str))
    return 0
