"""A colour (RGGB Bayer) event scene against its mono twin: the same geometry simulated both ways,
trained for the same steps, scored per channel with EventNeRF's protocol.

    python benchmarks/colour_scene.py --out OUT [--steps 600] [--preset NAME ...] [KEY=VALUE ...]

Prints a Markdown table (PSNR overall and R / G / B, SSIM, train time) and writes OUT/colour.json.
Presets and overrides apply to both runs (``--preset demo --preset demo_cpu``: the CPU demo's sizes).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from fastev.config import load_config
from fastev.evaluation.run import evaluate_run
from fastev.io_utils import write_json
from fastev.sim.simulate import simulate
from fastev.train.trainer import Trainer


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--preset", action="append", default=[], metavar="NAME")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE")
    a = p.parse_args(argv)
    rows = {}
    for color in ("bayer_rggb", "mono"):
        overrides = [f"simulate.color={color}", f"train.steps={a.steps}", "train.val_every=0", *a.overrides]
        cfg = load_config(a.preset, overrides)
        scene = a.out / f"scene_{color}"
        if not (scene / "scene.yaml").is_file():
            simulate(cfg["simulate"], scene, progress=True)
        run = a.out / f"run_{color}"
        summary = Trainer(scene, cfg, run).run()
        m = evaluate_run(run, cfg["eval"], progress=True)["eventnerf"]
        rows[color] = {
            "psnr_db": m["psnr_db"],
            "psnr_db_channels": m.get("psnr_db_channels"),
            "ssim": m["ssim"],
            "steps": summary["steps"],
            "train_time_s": summary["train_time_s"],
            "device": summary["device"],
        }
    write_json(a.out / "colour.json", rows)
    print("| scene | PSNR dB | R | G | B | SSIM | steps | train s |\n|---|---|---|---|---|---|---|---|")
    for color, r in rows.items():
        ch = r["psnr_db_channels"] or {}
        print(
            f"| {color} | {r['psnr_db']:.2f} | "
            + " | ".join(f"{ch[k]:.2f}" if k in ch else "-" for k in "RGB")
            + f" | {r['ssim']:.3f} | {r['steps']} | {r['train_time_s']:.1f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
