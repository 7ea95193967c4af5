"""``fastev inspect SCENE``: what a scene folder holds, and an image of its events."""

from __future__ import annotations

import argparse
import json

from .common import int_at_least


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "inspect",
        help="summarise a scene folder or a recording file and write an image of its events",
        description="Print a scene's events, rate, duration, resolution, polarity balance, poses "
        "(count, span, camera path) and ground truth, and write an image of the "
        "accumulated events (red positive, blue negative). A recording file that "
        "fastev convert reads (e.g. a Prophesee .raw) is read the same way, nothing "
        "written but the image named with --image.",
    )
    p.add_argument("scene", help="fastev scene folder, or a recording file")
    p.add_argument(
        "--image",
        metavar="PNG",
        help="where to write the event image (default: SCENE/inspect.png "
        "for a scene folder, none for a recording file)",
    )
    p.add_argument("--no-image", action="store_true", help="write no image")
    p.add_argument("--json", action="store_true", help="print the facts as JSON instead of text")
    p.add_argument("--width", type=int_at_least(1), help="sensor width in pixels (recordings that do not record it)")
    p.add_argument("--height", type=int_at_least(1), help="sensor height in pixels")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..scene.inspect import format_summary, inspect_scene

    info = inspect_scene(
        args.scene, image=False if args.no_image else (args.image or True), width=args.width, height=args.height
    )
    print(json.dumps(info, indent=2) if args.json else format_summary(info))
    return 0
