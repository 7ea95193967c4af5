"""Command start to a PSNR: hashgrid trained in a fresh process, timed from the moment it is launched.

``fastev bench speed`` times its runs inside one process, where Python, torch and the kernels are
already loaded and compiled. A user's ``fastev train`` pays for all of that first. Here the run is a
new Python process (imports, scene loading, kernel compilation and the motion prior included), twice:

- **cold**: empty Taichi and Warp kernel caches and no cached prior (a first run on a machine);
- **warm**: the same caches again, now filled, and the prior cached in the scene folder (a second run).

The child process reports the wall-clock second its trainer was ready and, at each curve point, the
training seconds so far (``Trainer.elapsed``, which leaves the curve's own renders out); the time to
a PSNR is ready-time + training seconds at the first curve point that reaches it.

    python -m fastev.bench_start SPEC.json   # the child (what start_runs launches)
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from .errors import TrainingError
from .io_utils import write_json

MODES = ("cold", "warm")


def cache_env(caches: Path) -> dict[str, str]:
    """The environment that points Taichi's and Warp's compiled-kernel caches into ``caches``.

    Args:
        caches: folder of the two caches (``taichi/``, ``warp/``), made on first use.

    Returns:
        The current environment with ``TI_OFFLINE_CACHE_FILE_PATH`` and ``WARP_CACHE_PATH`` set.
    """
    return {
        **os.environ,
        "TI_OFFLINE_CACHE_FILE_PATH": str(caches / "taichi"),
        "WARP_CACHE_PATH": str(caches / "warp"),
        "PYTHONUNBUFFERED": "1",
    }


def time_to(curve: list[dict], target_db: float) -> float | None:
    """Seconds from command start to the first curve point at or above ``target_db`` (None: never).

    Args:
        curve: points ``{"start_s", "psnr_db", ...}`` in training order.
        target_db: the PSNR to reach (EventNeRF protocol), dB.

    Returns:
        The point's ``start_s``, or None when no point reaches the target.
    """
    return next((p["start_s"] for p in curve if p["psnr_db"] >= target_db), None)


def start_runs(
    scene: Path,
    out: Path,
    presets: list[str],
    overrides: list[str],
    bcfg: dict,
    quiet: bool = True,
) -> dict:
    """hashgrid's cold and warm runs, each in a new process, timed from its launch.

    Args:
        scene: the scene folder (its cached prior is removed before the cold run).
        out: folder of the runs (``OUT/start_cold``, ``OUT/start_warm``) and of the kernel caches.
        presets: presets of the runs (the suite's base presets).
        overrides: ``KEY=VALUE`` overrides of the runs (the suite's, then the run length).
        bcfg: the bench settings (``start_target_db``, ``start_budget_s``, ``start_curve_every``, ``curve_views``).
        quiet: no progress lines from the child processes.

    Returns:
        ``{"target_db", "cold": {...}, "warm": {...}}``; each mode holds ``ready_s`` (launch to a trained
        step 0: imports, scene, model, prior, compilation), ``setup_parts_s``, ``curve`` (points with
        ``start_s``, seconds since launch), ``start_to_target_s`` and ``best_psnr_db``.

    Raises:
        TrainingError: a child process failed (its last output lines are in the message).
    """
    caches = out / "start_caches"
    shutil.rmtree(caches, ignore_errors=True)
    target = float(bcfg["start_target_db"])
    result: dict = {"target_db": target}
    for mode in MODES:
        if mode == "cold":
            shutil.rmtree(scene / "priors", ignore_errors=True)
        run_dir = out / f"start_{mode}"
        shutil.rmtree(run_dir, ignore_errors=True)
        spec = {
            "scene": str(scene),
            "run_dir": str(run_dir),
            "presets": list(presets),
            "overrides": [
                *overrides,
                f"train.time_budget_s={bcfg['start_budget_s']}",
                "train.steps=100000000",
                "train.val_every=0",
            ],
            "curve_every": int(bcfg["start_curve_every"]),
            "curve_views": int(bcfg["curve_views"]),
            "target_db": target,
            "progress": not quiet,
        }
        out.mkdir(parents=True, exist_ok=True)
        spec_path = out / f"start_{mode}.spec.json"
        write_json(spec_path, spec)
        launched = time.time()
        proc = subprocess.run(
            [sys.executable, "-m", "fastev.bench_start", str(spec_path)],
            env=cache_env(caches),
            capture_output=quiet,
            text=True,
        )
        if proc.returncode != 0:
            tail = "\n".join(((proc.stderr or "") + (proc.stdout or "")).splitlines()[-15:])
            raise TrainingError(f"the {mode} start run ({run_dir}) failed with status {proc.returncode}:\n{tail}")
        child = json.loads((run_dir / "start.json").read_text())
        ready = child["ready_wall"] - launched
        curve = [{**p, "start_s": ready + p["time_s"]} for p in child["curve"]]
        result[mode] = {
            "ready_s": ready,
            "setup_parts_s": child["setup_parts_s"],
            "curve": curve,
            "start_to_target_s": time_to(curve, target),
            "best_psnr_db": max((p["psnr_db"] for p in curve), default=None),
            "run": str(run_dir),
        }
    return result


def report_lines(start: dict) -> list[str]:
    """The Markdown table of the cold and warm runs.

    Args:
        start: what :func:`start_runs` returned.

    Returns:
        The table's lines.
    """

    def f(v, spec=".1f"):
        return "-" if v is None else format(v, spec)

    target = start["target_db"]
    lines = [
        f"Command start to {target:g} dB (hashgrid, all priors; a new process, timed from its launch):",
        "",
        "| | cold (empty kernel caches, no cached prior) | warm (caches filled, prior cached) |",
        "|---|---|---|",
        "| launch to the first step, s | " + " | ".join(f(start[m]["ready_s"]) for m in MODES) + " |",
    ]
    parts = sorted(set().union(*[set(start[m]["setup_parts_s"]) for m in MODES]))
    lines += [
        f"| of which {p}, s | " + " | ".join(f(start[m]["setup_parts_s"].get(p)) for m in MODES) + " |" for p in parts
    ]
    lines += [
        f"| launch to {target:g} dB, s | " + " | ".join(f(start[m]["start_to_target_s"]) for m in MODES) + " |",
        "| best PSNR on the curve, dB | " + " | ".join(f(start[m]["best_psnr_db"], ".2f") for m in MODES) + " |",
    ]
    missed = [m for m in MODES if start[m]["start_to_target_s"] is None]
    if missed:
        lines += ["", f"The {' and '.join(missed)} run did not reach {target:g} dB within `bench.start_budget_s`."]
    return lines


def _child(spec_path: Path) -> int:
    """The child process: train with a curve, stop once the target is reached, write ``RUN/start.json``."""
    spec = json.loads(spec_path.read_text())
    from .bench import _Curve
    from .config import load_config
    from .train.trainer import Trainer

    cfg = load_config(spec["presets"], spec["overrides"])
    trainer = Trainer(Path(spec["scene"]), cfg, Path(spec["run_dir"]), progress=spec["progress"])
    ready = time.time()
    curve = _Curve(spec["curve_views"], cfg["eval"])
    target = float(spec["target_db"])

    class Reached(Exception):
        pass

    def callback(t) -> None:
        curve(t)
        if curve.points and curve.points[-1]["psnr_db"] >= target:
            raise Reached  # the run has shown what it is timed for; the rest of its budget would only cost time

    try:
        trainer.run(callback=callback, callback_every=spec["curve_every"])
    except Reached:
        pass
    parts = {k: round(v, 3) for k, v in trainer.setup_s.items()}
    write_json(
        Path(spec["run_dir"]) / "start.json",
        {"ready_wall": ready, "setup_parts_s": parts, "curve": curve.points},
    )
    return 0


if __name__ == "__main__":
    sys.exit(_child(Path(sys.argv[1])))
