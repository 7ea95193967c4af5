"""fastev render RUN: novel views along an orbit (or --poses FILE), depth maps, a video, a mesh."""

from __future__ import annotations

import json

from .common import add_config_args, add_run_args, config_from_args


def register(sub) -> None:
    p = sub.add_parser("render", help="render novel views of a run", description=__doc__)
    add_run_args(p, "output folder (default RUN/render)")
    p.add_argument("--poses", help="a trajectory file (t px py pz qx qy qz qw lines, or npz timestamps/poses)")
    add_config_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..evaluation.novel import render_run

    cfg = config_from_args(args, "render")
    w = render_run(args.run, cfg["render"], args.out, args.poses, device=args.device, progress=not args.quiet)
    print(json.dumps({k: (v if not isinstance(v, list) else f"{len(v)} files") for k, v in w.items()}, indent=2))
    return 0
