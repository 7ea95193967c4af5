"""fastev view RUN: a web viewer of a trained run (orbit the camera, intensity / depth / opacity, the
training cameras and the events of a window). Serves on http://HOST:PORT; on a headless server, reach
it with `ssh -L PORT:localhost:PORT SERVER` and open http://localhost:PORT."""

from __future__ import annotations

import sys
import time

from .common import add_device_arg, float_above, int_at_least


def add_viewer_args(p, prefix: str = "") -> None:
    """--[prefix]host, --[prefix]port and the render sizes, shared by `view` and `train --viewer`."""
    from ..viewer.server import ViewerSettings

    d = ViewerSettings()
    p.add_argument(
        f"--{prefix}host",
        default=d.host,
        help=f"address to serve on (default {d.host}: this machine only; 0.0.0.0: every interface)",
    )
    p.add_argument(f"--{prefix}port", type=int_at_least(1), default=d.port, help=f"port (default {d.port})")
    p.add_argument(
        f"--{prefix}full-side",
        type=int_at_least(8),
        default=d.full_side,
        help=f"longer side in pixels of a still view (default {d.full_side})",
    )
    p.add_argument(
        f"--{prefix}moving-side",
        type=int_at_least(8),
        default=d.moving_side,
        help=f"longer side in pixels while the camera moves (default {d.moving_side})",
    )


def viewer_settings(args, prefix: str = ""):
    from ..viewer.server import ViewerSettings

    a = prefix.replace("-", "_")
    return ViewerSettings(
        host=getattr(args, f"{a}host"),
        port=getattr(args, f"{a}port"),
        full_side=getattr(args, f"{a}full_side"),
        moving_side=getattr(args, f"{a}moving_side"),
    )


def register(sub) -> None:
    p = sub.add_parser("view", help="a web viewer of a trained run", description=__doc__)
    p.add_argument("run", help="a run folder made by fastev train")
    add_device_arg(p)
    add_viewer_args(p)
    p.add_argument(
        "--seconds", type=float_above(0.0), default=None, help="stop serving after this long (default: until Ctrl-C)"
    )
    p.set_defaults(func=run)


def run(args) -> int:
    from ..evaluation.run import load_run
    from ..priors.scene_prior import scene_windows
    from ..viewer.server import Viewer, read_metrics, require_viser

    require_viser()
    scene, cfg, model, step = load_run(args.run, args.device)
    viewer = Viewer(
        model, scene, scene_windows(scene, cfg.train.window), viewer_settings(args), metrics=read_metrics(args.run)
    )
    print(f"fastev view: step {step} of {args.run} at {viewer.url()} (Ctrl-C stops)", file=sys.stderr, flush=True)
    end = None if args.seconds is None else time.perf_counter() + args.seconds
    try:
        while end is None or time.perf_counter() < end:
            if viewer.step() == 0:
                time.sleep(0.01)
    finally:
        viewer.close()
    return 0
