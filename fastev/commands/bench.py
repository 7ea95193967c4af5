"""fastev bench SUITE: speed vs the MLP baseline, ablations, window sizes, noise (Markdown report)."""

from __future__ import annotations

import sys
from pathlib import Path

from .common import add_ray_args, ray_options


def register(sub) -> None:
    from ..bench import SUITES

    p = sub.add_parser("bench", help="run a benchmark suite and write a Markdown report", description=__doc__)
    p.add_argument("suite", choices=SUITES)
    p.add_argument("--scene", help="scene folder (default: simulate the built-in scene into --out)")
    p.add_argument("--out", required=True, help="report folder (report.md is appended to)")
    p.add_argument("--quick", action="store_true", help="tiny sizes for a CPU smoke run")
    p.add_argument(
        "--preset",
        action="append",
        default=[],
        metavar="NAME",
        help="presets applied to every run (and the simulated scene), e.g. demo_cpu; repeatable",
    )
    p.add_argument("--quiet", action="store_true")
    p.add_argument(
        "--ray",
        action="store_true",
        help="run the suite's runs at once as tasks on a Ray cluster "
        "(--out and --scene on a filesystem every node shares; docs/CLUSTER.md)",
    )
    add_ray_args(p, "run")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="config overrides for every run (bench.* too)")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..bench import run_suite

    report = run_suite(
        args.suite,
        Path(args.scene) if args.scene else None,
        Path(args.out),
        quick=args.quick,
        extra=args.overrides,
        presets=args.preset,
        progress=not args.quiet,
        command="fastev " + " ".join(sys.argv[1:]),
        ray=ray_options(args) if args.ray or args.address else None,
    )
    # a split speed suite (bench.runs) that is not complete yet has only its partial results
    print(f"{'partial results' if report.name == 'speed.partial.json' else 'report'}: {report}")
    return 0
