"""Make fastev's benchmark scene set with the simulator, each at the defaults of configs/simulate.yaml.

    python tools/make_benchmark_scenes.py --out DIR [--data DATA] [--only spot teapot]
                                          [--overwrite] [--quiet] [KEY=VALUE ...]

Scenes (written to DIR/<name>; the mesh files are read from DATA, default ./data):
  builtin   the built-in procedural scene (no file needed)
  spot      Spot the cow with its UV texture (meshes/spot/spot_triangulated.obj + spot_texture.png,
            Keenan Crane's public-domain model)
  suzanne   Blender's Suzanne, procedural checker texture (meshes/suzanne.obj)
  teapot    the Utah teapot, procedural checker texture (meshes/teapot.obj)

KEY=VALUE overrides (simulate keys, e.g. device=cpu width=173 height=130) apply to every scene.
The simulator is deterministic: the same arguments, run from the same folder (mesh paths are
recorded as given), rewrite every file byte for byte on the same Warp device. The time each
scene took is printed.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from fastev.config import load_config
from fastev.sim.simulate import simulate

SCENES = ("builtin", "spot", "suzanne", "teapot")


def scene_overrides(name: str, data: Path) -> list[str]:
    """The simulate overrides that define benchmark scene ``name`` (meshes under ``data``/meshes)."""
    meshes = data / "meshes"
    if name == "builtin":
        return ["name=builtin"]
    if name == "spot":
        return [
            "name=spot",
            "scene=mesh",
            f"mesh_path={meshes / 'spot' / 'spot_triangulated.obj'}",
            f"texture_path={meshes / 'spot' / 'spot_texture.png'}",
        ]
    return [f"name={name}", "scene=mesh", f"mesh_path={meshes / f'{name}.obj'}"]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, type=Path, help="folder for the scene folders")
    p.add_argument(
        "--data",
        "--shared",
        dest="data",
        type=Path,
        default=Path("data"),
        help="the folder holding meshes/ (default ./data)",
    )
    p.add_argument("--only", nargs="+", choices=SCENES, default=list(SCENES), help="make only these scenes")
    p.add_argument("--overwrite", action="store_true", help="replace existing scene folders")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="simulate overrides for every scene")
    args = p.parse_args(argv)
    for name in args.only:
        overrides = [f"simulate.{o}" for o in (*scene_overrides(name, args.data), *args.overrides)]
        cfg = load_config(overrides=overrides)["simulate"]
        start = time.perf_counter()
        scene = simulate(cfg, out_dir=args.out / name, progress=not args.quiet, overwrite=args.overwrite)
        took = time.perf_counter() - start
        print(
            f"{name}: {len(scene.events)} events, {scene.meta.extra['generator']['frames_rendered']} frames "
            f"rendered, {len(scene.gt)} test views -> {args.out / name} in {took:.1f} s",
            flush=True,
        )
    return 0


if __name__ == "__main__":
    from fastev.errors import run_reporting_errors

    sys.exit(run_reporting_errors("make_benchmark_scenes.py", main))
