#!/usr/bin/env python3
"""Train with a simulated scene's true per-pixel thresholds held fixed: the upper bound of what
learning them (``train.event.pixel_thresholds``) can recover.

    python tools/train_true_thresholds.py SCENE --out RUN [--preset NAME ...] [KEY=VALUE ...]

SCENE must hold ``sensor_thresholds.npz`` (``fastev simulate`` writes it). The run uses the
per-pixel map with every offset set to log(C(u) / C) from the file and never updated
(``train.event.pixel_threshold_after`` beyond the run's steps); then ``fastev eval RUN`` scores it as
any run. The learned runs are compared with this one in docs/BENCHMARKS.md "Noise robustness".
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from fastev.config import load_config
from fastev.errors import InputError
from fastev.train.pixel_thresholds import THRESHOLDS_FILE
from fastev.train.trainer import Trainer


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene")
    ap.add_argument("--out", required=True, help="the run folder to write")
    ap.add_argument("--preset", action="append", default=[], help="a preset of configs/presets (repeatable)")
    ap.add_argument("overrides", nargs="*", help="config overrides, e.g. train.steps=300")
    args = ap.parse_intermixed_args(argv)
    fixed = ["train.event.pixel_thresholds=true", "train.event.pixel_threshold_after=1000000000"]
    cfg = load_config(args.preset, [*args.overrides, *fixed])
    try:
        if not (Path(args.scene) / THRESHOLDS_FILE).is_file():  # before the trainer makes the run folder
            raise InputError(
                args.scene,
                THRESHOLDS_FILE,
                "the per-pixel thresholds of a simulated scene (fastev simulate writes them)",
                "missing",
            )
        trainer = Trainer(args.scene, cfg, args.out)
    except InputError as e:
        print(f"train_true_thresholds: {e}", file=sys.stderr)
        return 2
    offsets = np.log(trainer.true_thresholds / trainer.C)  # [2, H, W] log(C(u) / C), C the run's threshold
    with torch.no_grad():
        trainer.model.pixel_log_c.copy_(torch.from_numpy(offsets))
        trainer.model.pixel_seen.fill_(True)
    summary = trainer.run()
    print(f"{args.out}: {summary['steps']} steps with the true thresholds fixed, {summary['train_time_s']:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
