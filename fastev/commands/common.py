"""Argument helpers shared by the sub-commands."""

from __future__ import annotations

import argparse
import math

from ..config import load_config


def add_run_args(p: argparse.ArgumentParser, out_help: str) -> None:
    """The arguments of a command that reads a run folder: RUN, --out, --device."""
    p.add_argument("run", help="a run folder made by fastev train")
    p.add_argument("--out", help=out_help)
    add_device_arg(p)


def add_device_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))


def add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--preset",
        action="append",
        default=[],
        metavar="NAME",
        help="a preset of configs/presets (synthetic, real, mlp, ablation_*); repeatable",
    )
    p.add_argument("--config", action="append", default=[], metavar="FILE", help="a YAML file of overrides; repeatable")
    p.add_argument(
        "overrides",
        nargs="*",
        metavar="KEY=VALUE",
        help="config overrides, e.g. train.steps=2000 train.losses.geo.weight=0",
    )
    p.add_argument("--quiet", action="store_true", help="no progress output")


def config_from_args(args: argparse.Namespace, overrides_prefix: str = "") -> dict:
    ov = [o if "." in o.split("=", 1)[0] or not overrides_prefix else f"{overrides_prefix}.{o}" for o in args.overrides]
    return load_config([*args.preset, *args.config], ov)


def add_ray_args(p: argparse.ArgumentParser, what: str) -> None:
    """The options of a command that runs tasks on a Ray cluster (``what``: what one task is)."""
    from ..runner import RayOptions

    default = RayOptions()
    p.add_argument(
        "--address",
        default=None,
        help="the Ray cluster: auto (the one this machine is a node of), "
        "HOST:PORT (its head, from a node), ray://HOST:PORT (its Ray Client server); default: a local "
        "Ray instance on this machine",
    )
    p.add_argument(
        "--gpus-per-task",
        type=float,
        default=None,
        metavar="G",
        help=f"GPUs each {what} holds (0.5: two share one; 0: CPUs only); default 1 where the cluster has GPUs, else 0",
    )
    p.add_argument(
        "--cpus-per-task",
        type=float_above(0.0),
        default=default.cpus_per_task,
        metavar="N",
        help=f"CPU cores each {what} holds (default %(default)s)",
    )
    p.add_argument(
        "--max-retries",
        type=int_at_least(0),
        default=default.max_retries,
        metavar="N",
        help=f"how many times the task of a {what} whose worker or node died is run again (default %(default)s)",
    )


def ray_options(args: argparse.Namespace):
    """The RayOptions of the options ``add_ray_args`` added."""
    from ..runner import RayOptions

    return RayOptions(
        address=args.address,
        gpus_per_task=args.gpus_per_task,
        cpus_per_task=args.cpus_per_task,
        max_retries=args.max_retries,
    )


def _bounded(kind: type, low: float, strict: bool, what: str):
    """An argparse ``type``: a finite ``kind`` (int or float) >= ``low`` (> with ``strict``); argparse then
    names the option in its error."""
    bound = f"{'>' if strict else '>='} {low:g}"

    def parse(text: str):
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what} {bound}, got {text!r}") from None
        if not (math.isfinite(value) and (value > low if strict else value >= low)):
            raise argparse.ArgumentTypeError(f"expected {what} {bound}, got {text}")
        return value

    return parse


def int_at_least(low: int):
    """An integer option >= ``low``."""
    return _bounded(int, low, False, "an integer")


def float_above(low: float):
    """A finite number option > ``low``."""
    return _bounded(float, low, True, "a finite number")
