"""``fastev convert SRC DST``: a recording in any supported format -> a fastev scene (or EventNeRF's layout)."""

from __future__ import annotations

import argparse
import math

from ..scene.formats import READABLE, WRITABLE
from ..scene.formats.base import TIME_UNITS
from ..scene.hot_pixels import DEFAULT_FACTOR
from .common import float_above, int_at_least


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "convert",
        help="convert a recording into a fastev scene folder",
        description="Convert an event recording (EventNeRF, PAEv3d h5, DSEC h5, Event Camera Dataset "
        "text, Robust e-NeRF npz, aedat4, Prophesee RAW / DAT, plain npz, or a fastev "
        "scene) into a fastev scene folder, or export a scene to another layout with --to. "
        "A recording without poses becomes an events-only scene.",
    )
    p.add_argument("src", help="input file or folder")
    p.add_argument("dst", help="output scene folder (or file, for --to npz / paev3d)")
    p.add_argument("--format", choices=READABLE, help="input format (default: detected)")
    p.add_argument("--to", choices=WRITABLE, default="fastev", help="output layout (default: %(default)s)")
    p.add_argument(
        "--poses",
        metavar="FILE",
        help="camera-to-world poses: text 't px py pz qx qy qz qw' lines or npz "
        "(timestamps + poses); times in seconds of the recording's own clock",
    )
    p.add_argument(
        "--intrinsics",
        metavar="FILE",
        help="intrinsics: text 'fx fy cx cy [k1 k2 p1 p2 k3]', a 3x3 K, "
        "EventNeRF's 4x4 (+ distortion row), or npz with intrinsics/K",
    )
    p.add_argument("--width", type=int_at_least(1), help="sensor width in pixels (formats that do not record it)")
    p.add_argument("--height", type=int_at_least(1), help="sensor height in pixels")
    p.add_argument("--contrast-threshold", type=float_above(0.0), metavar="C", help="the sensor's contrast threshold")
    p.add_argument(
        "--aabb",
        type=float,
        nargs=6,
        metavar=("XMIN", "YMIN", "ZMIN", "XMAX", "YMAX", "ZMAX"),
        help="scene bounds in metres (world frame)",
    )
    p.add_argument("--color", choices=("mono", "bayer_rggb"), help="colour layout of the sensor")
    p.add_argument("--name", help="scene name (default: from the input)")
    p.add_argument(
        "--time-unit",
        choices=("auto", *TIME_UNITS),
        default="auto",
        help="unit of raw timestamps where the format does not fix it (auto: whole numbers are "
        "microseconds, fractional values seconds)",
    )
    p.add_argument(
        "--h5-dataset",
        metavar="NAME",
        help="dataset of a PAEv3d event.h5 (default: 'events', or the only N x 4 dataset)",
    )
    p.add_argument("--sort", action="store_true", help="sort events by time instead of refusing unsorted input")
    p.add_argument(
        "--trim-to-poses", action="store_true", help="drop events outside the poses' time span instead of refusing them"
    )
    p.add_argument(
        "--drop-hot-pixels",
        nargs="?",
        type=float,
        const=DEFAULT_FACTOR,
        metavar="FACTOR",
        help="drop the events of hot pixels: at least FACTOR x the median active pixel's count and more "
        "than FACTOR x (their neighbours' mean + 1) over the stream (default FACTOR "
        f"{DEFAULT_FACTOR:g}; recorded in scene.yaml; fastev inspect lists them)",
    )
    p.add_argument(
        "--filter-noise",
        nargs="?",
        type=float_above(0.0),
        const=10.0,
        metavar="MS",
        help="drop events that none of their 8 neighbours supports within MS milliseconds before them "
        "(background-activity filter: shot noise and leak events are isolated, an edge is not; "
        "default MS 10, for edges that cross a pixel in under 10 ms; recorded in scene.yaml)",
    )
    p.add_argument(
        "--poses-count",
        type=int,
        metavar="N",
        help="training poses to write with --to eventnerf (default: EventNeRF's 1001)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace DST if it exists")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..errors import InputError
    from ..scene.convert import convert

    if args.aabb and not (
        all(math.isfinite(v) for v in args.aabb) and all(a < b for a, b in zip(args.aabb[:3], args.aabb[3:]))
    ):
        raise InputError(
            "command line",
            "--aabb",
            "XMIN YMIN ZMIN XMAX YMAX ZMAX, finite, each min below its max",
            " ".join(f"{v:g}" for v in args.aabb),
        )
    scene = convert(
        args.src,
        args.dst,
        to=args.to,
        overwrite=args.overwrite,
        n_poses=args.poses_count,
        progress=not args.quiet,
        format=args.format,
        poses=args.poses,
        intrinsics=args.intrinsics,
        width=args.width,
        height=args.height,
        contrast_threshold=args.contrast_threshold,
        aabb=tuple(args.aabb) if args.aabb else None,
        color=args.color,
        name=args.name,
        time_unit=args.time_unit,
        h5_dataset=args.h5_dataset,
        sort=args.sort,
        trim_to_poses=args.trim_to_poses,
        hot_pixel_factor=args.drop_hot_pixels,
        noise_filter_s=None if args.filter_noise is None else args.filter_noise / 1e3,
    )
    poses = f"{len(scene.trajectory):,} poses" if scene.trajectory is not None else "no poses (events-only)"
    print(
        f"{args.dst}: {len(scene.events):,} events, {scene.events.width} x {scene.events.height}, "
        f"{scene.events.duration:.3f} s, {poses}, intrinsics {scene.meta.extra.get('intrinsics')}"
    )
    return 0
