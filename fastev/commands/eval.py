"""fastev eval RUN: render the ground-truth views, compute the metrics (EventNeRF protocol)."""

from __future__ import annotations

import json

from .common import add_config_args, add_run_args, config_from_args


def register(sub) -> None:
    p = sub.add_parser("eval", help="evaluate a run against the scene's ground truth", description=__doc__)
    add_run_args(p, "where to write metrics.json and images (default RUN/eval)")
    add_config_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..evaluation.run import evaluate_run

    cfg = config_from_args(args, "eval")
    m = evaluate_run(args.run, cfg["eval"], args.out, device=args.device, progress=not args.quiet)
    print(json.dumps(m, indent=2, default=str))
    return 0
