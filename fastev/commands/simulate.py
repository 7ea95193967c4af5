"""``fastev simulate``: render an event camera's view of a mesh into a fastev scene folder."""

from __future__ import annotations

import argparse
from pathlib import Path

from ..config import load_config

STAGE = "simulate"


def register(subparsers) -> None:
    p = subparsers.add_parser(
        STAGE,
        help="simulate events, poses and ground truth of a mesh (built-in scene by default)",
        description="Simulate an event camera orbiting a mesh (ESIM event model, Warp ray-cast ground truth) "
        "and write a fastev scene folder. Defaults: configs/simulate.yaml.",
    )
    p.add_argument(
        "--config",
        action="append",
        default=[],
        metavar="FILE",
        help="a YAML file of overrides (top-level key `simulate:`); repeatable",
    )
    p.add_argument(
        "--preset", action="append", default=[], metavar="NAME", help="a preset of configs/presets; repeatable"
    )
    p.add_argument(
        "overrides",
        nargs="*",
        metavar="KEY=VALUE",
        help="simulate settings, e.g. width=64 views=200 scene=mesh mesh_path=cow.obj "
        "events.contrast_threshold=0.3 (the `simulate.` prefix is optional)",
    )
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="scene folder to write")
    p.add_argument("--overwrite", action="store_true", help="replace an existing scene folder")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=run)


def section_overrides(overrides: list[str]) -> list[str]:
    """``width=64`` -> ``simulate.width=64`` (keys already starting with ``simulate.`` are kept)."""
    return [o if o.startswith(f"{STAGE}.") else f"{STAGE}.{o}" for o in overrides]


def run(args: argparse.Namespace) -> int:
    from ..sim.simulate import simulate

    cfg = load_config([*args.preset, *args.config], section_overrides(args.overrides))[STAGE]
    scene = simulate(cfg, out_dir=args.out, progress=not args.quiet, overwrite=args.overwrite)
    ev = scene.events
    print(
        f"{args.out}: {len(ev)} events over {ev.duration:.3f} s, {ev.width} x {ev.height}, "
        f"{len(scene.trajectory)} poses, {len(scene.gt)} test views"
    )
    return 0
