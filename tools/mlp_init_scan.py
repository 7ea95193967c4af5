#!/usr/bin/env python3
"""Which seeds give EventNeRF's MLP a field with density to start from, on a scene's box.

    python tools/mlp_init_scan.py SCENE [--seeds 0 1 2 ...] [KEY=VALUE ...]

For each seed, the coarse and fine networks are built exactly as ``fastev train --preset mlp``
builds them (``torch.manual_seed(train.seed)`` then the field; overrides as on the command line)
and their optical depth across the scene box at their median density is printed
(``MLPField.initial_optical_depth``). EventNeRF's density-head bias is drawn from N(0, 25): below
``DEAD_OPTICAL_DEPTH`` (0.01) a network renders only the background and the trainer warns.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from fastev.config import load_config
from fastev.field.mlp import empty_networks
from fastev.model import build_model
from fastev.scene import Scene


def scan(scene_path: Path, seeds: list[int], overrides: list[str]) -> list[tuple[int, float, float]]:
    """[(seed, coarse optical depth, fine optical depth)] on the scene's box."""
    scene = Scene.load(scene_path, load_gt=False)
    rows = []
    for seed in seeds:
        cfg = load_config(["mlp"], [*overrides, f"train.seed={seed}"])
        torch.manual_seed(seed)  # as the trainer: the seed, then the model
        depth = build_model(scene, cfg, torch.device("cpu")).field.initial_optical_depth()
        rows.append((seed, depth["coarse"], depth["fine"]))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", type=Path)
    ap.add_argument("--seeds", type=int, nargs="+", default=list(range(8)))
    ap.add_argument("overrides", nargs="*", metavar="KEY=VALUE")
    args = ap.parse_args(argv)
    print("| seed | coarse optical depth | fine optical depth | starts empty |")
    print("|---|---|---|---|")
    for seed, c, f in scan(args.scene, args.seeds, args.overrides):
        empty = empty_networks({"coarse": c, "fine": f})
        print(f"| {seed} | {c:.3g} | {f:.3g} | {', '.join(empty) or '-'} |")
    return 0


if __name__ == "__main__":
    from fastev.errors import run_reporting_errors

    sys.exit(run_reporting_errors("mlp_init_scan.py", main))
