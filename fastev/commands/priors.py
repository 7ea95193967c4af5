"""fastev priors SCENE: contrast-maximisation motion prior for the training windows (cached)."""

from __future__ import annotations

import json
from pathlib import Path

from ..io_utils import finite_or_null
from .common import add_config_args, add_device_arg, config_from_args, int_at_least


def register(sub) -> None:
    p = sub.add_parser("priors", help="compute (or reload) the motion prior of a scene", description=__doc__)
    p.add_argument("scene", help="a fastev scene folder")
    p.add_argument("--images", type=int_at_least(0), default=4, metavar="N", help="write images of N windows (0: none)")
    add_device_arg(p)
    add_config_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..priors.scene_prior import compute_scene_prior

    cfg = config_from_args(args, "priors")
    prior, images = compute_scene_prior(
        Path(args.scene), cfg, device=args.device, progress=not args.quiet, n_images=args.images
    )
    print(
        json.dumps(
            finite_or_null({**prior.summary(), "images": [str(p) for p in images]}),
            indent=2,
            default=str,
            allow_nan=False,
        )
    )
    return 0
