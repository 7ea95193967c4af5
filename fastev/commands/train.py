"""fastev train SCENE --out RUN [--arch hashgrid|mlp] [--resume] [--gpus N] [KEY=VALUE ...]"""

from __future__ import annotations

import json

from .common import add_config_args, config_from_args, float_above
from .view import add_viewer_args, viewer_settings


def register(sub) -> None:
    p = sub.add_parser("train", help="train a field on a scene", description=__doc__)
    p.add_argument("scene", help="a fastev scene folder (fastev simulate / fastev convert)")
    p.add_argument("--out", required=True, help="the run folder to write")
    p.add_argument("--arch", choices=("hashgrid", "mlp"), help="field architecture (default: the config's)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue from the newest checkpoint in --out: the same SCENE and model settings, a "
        "train.steps beyond the checkpoint's step",
    )
    p.add_argument(
        "--viewer",
        action="store_true",
        help="serve the web viewer of the model while it trains (the extra fastev[viewer]; see fastev view)",
    )
    p.add_argument(
        "--viewer-budget",
        type=float_above(0.0),
        default=0.05,
        metavar="SHARE",
        help="the most of the wall time the viewer may spend rendering (default 0.05)",
    )
    p.add_argument(
        "--gpus",
        type=int,
        default=1,
        metavar="N",
        help="train on N GPUs of this machine (N processes through torchrun, each rendering its share of a "
        "step's N x train.sampling.rays_per_step pixels; on a machine without CUDA, N CPU processes); "
        "under torchrun, N must be its process count",
    )
    add_viewer_args(p, "viewer-")
    add_config_args(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..errors import InputError
    from ..train import distributed
    from ..train.trainer import Trainer, resolve_device

    launched = distributed.launched_world_size()
    if args.gpus < 1 or (launched > 1 and args.gpus not in (1, launched)):
        want = "a GPU count >= 1" if args.gpus < 1 else f"the launch's process count {launched} (or leave it out)"
        raise InputError("command line", "--gpus", want, str(args.gpus))
    if args.viewer and max(args.gpus, launched) > 1:
        raise InputError("command line", "--viewer", "a run on one GPU (the viewer serves one process)", "--gpus > 1")
    cfg = config_from_args(args, "train")
    if args.gpus > 1 and launched == 1:  # start the workers; each comes back here under torchrun
        distributed.check_gpu_count(args.gpus, resolve_device(cfg["train"]["device"]))
        return distributed.launch(args.gpus, args.argv)
    if args.arch:
        cfg["train"]["arch"] = args.arch
    if args.viewer:  # before the run folder is made
        from ..viewer.server import require_viser

        require_viser()
    trainer = Trainer(args.scene, cfg, args.out, resume=args.resume, progress=not args.quiet and None)
    live = None
    if args.viewer:
        import sys

        from ..viewer.live import LiveViewer

        live = LiveViewer(trainer, viewer_settings(args, "viewer-"), args.viewer_budget)
        print(f"fastev train: viewer at {live.viewer.url()}", file=sys.stderr, flush=True)
    try:
        summary = trainer.run(callback=live, callback_every=1 if live else 0)
        if live is not None:
            summary["viewer_render_share"] = round(live.share(), 4)
    finally:
        if live is not None:
            live.close()
        distributed.leave_world()
    if distributed.is_main_process():
        print(json.dumps(summary, indent=2))
    return 0
