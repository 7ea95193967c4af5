"""The ``fastev`` command line: a thin layer over library calls.

Each sub-command lives in ``fastev/commands/<name>.py`` with ``register(subparsers)`` adding its
parser and setting ``func`` (a function of the parsed arguments returning an exit code).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .errors import run_reporting_errors

COMMANDS = ("simulate", "convert", "inspect", "priors", "train", "eval", "render", "view", "bench", "batch", "demo")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fastev", description=__doc__.splitlines()[0])
    parser.add_argument(
        "--version", action="version", version=f"fastev {importlib.import_module('fastev').__version__}"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"fastev.commands.{name}")
        except ModuleNotFoundError as e:
            if e.name == f"fastev.commands.{name}":
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    # KEY=VALUE overrides may stand anywhere on the line (argparse only takes them before options)
    stray = [e for e in extra if e.startswith("-") or "=" not in e]
    if stray or (extra and not hasattr(args, "overrides")):
        parser.error(f"unrecognized arguments: {' '.join(stray or extra)}")
    if extra:
        args.overrides = [*args.overrides, *extra]
    args.argv = list(sys.argv[1:] if argv is None else argv)  # what a launcher (train --gpus) passes on
    return run_reporting_errors(f"fastev {args.command}", lambda: args.func(args))


if __name__ == "__main__":
    sys.exit(main())
