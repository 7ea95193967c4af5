"""fastev train SCENE --out RUN [--arch hashgrid|mlp] [--resume] [KEY=VALUE ...]"""
from __future__ import annotations

import json

from .common import add_config_args, config_from_args


def register(sub) -> None:
    p = sub.add_parser("train", help="train a field on a scene", description=__doc__)
    p.add_argument("scene", help="a fastev scene folder (fastev simulate / fastev convert)")
    p.add_argument("--out", required=True, help="the run folder to write")
    p.add_argument("--arch", choices=("hashgrid", "mlp"), help="field architecture (default: the config's)")
    p.add_argument("--resume", action="store_true",
                   help="continue from the newest checkpoint in --out: the same SCENE and model settings, a "
                        "train.steps beyond the checkpoint's step")
    add_config_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..train.trainer import Trainer

    cfg = config_from_args(args, "train")
    if args.arch:
        cfg["train"]["arch"] = args.arch
    summary = Trainer(args.scene, cfg, args.out, resume=args.resume, progress=not args.quiet and None).run()
    print(json.dumps(summary, indent=2))
    return 0
