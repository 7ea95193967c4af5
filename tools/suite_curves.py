#!/usr/bin/env python3
"""Every run's learning curve of a `fastev bench` suite, drawn from the suite's JSON as one image.

    python tools/suite_curves.py SUITE.json OUT.png [--title TEXT]

SUITE.json is what `fastev bench ablation|windows|noise` writes (``ablation.json`` etc.; also
``runs_done.json``, the finished runs of a suite a time limit stopped). The suites draw the same image
themselves since the curve image was added (``SUITE_curves.png``); this redraws it for results from
before, e.g. the GPU runs kept in docs/gpu/. Curves are PSNR (EventNeRF protocol, on the suite's curve
views) against training steps for an equal-steps suite (``bench.steps`` set), else against training
seconds.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from fastev.bench import curves_image
from fastev.errors import InputError


def _runs(path: Path) -> tuple[dict[str, dict], bool]:
    """(label -> run, whether the runs had equal steps) from a suite JSON or a runs_done.json."""
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise InputError(path, "(file)", "a suite JSON written by fastev bench", str(e)) from None
    if isinstance(doc, list):  # runs_done.json: [{run_dir, ...}], no labels and no bench settings
        runs = {r.get("run_dir", f"run {i}"): r for i, r in enumerate(doc) if isinstance(r, dict)}
        by_steps = len({r.get("steps") for r in runs.values()}) == 1
    elif isinstance(doc, dict) and isinstance(doc.get("runs"), dict):
        runs = doc["runs"]
        by_steps = (doc.get("bench") or {}).get("steps") is not None
    else:
        raise InputError(
            path, "runs", "a dict of runs (a suite JSON) or a list of runs (runs_done.json)", type(doc).__name__
        )
    bad = [k for k, r in runs.items() if not isinstance(r, dict) or not isinstance(r.get("curve"), list)]
    if bad or not runs:
        raise InputError(
            path,
            "runs.*.curve",
            "each run's learning curve (a list of {step, time_s, psnr_db})",
            f"missing for {bad}" if bad else "no runs",
        )
    return runs, by_steps


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("suite_json", type=Path)
    ap.add_argument("out", type=Path, help="PNG to write")
    ap.add_argument("--title", default=None)
    a = ap.parse_args(argv)
    try:
        runs, by_steps = _runs(a.suite_json)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    curves_image(a.out, runs, by_steps, a.title or f"{a.suite_json.stem}: PSNR against training")
    print(a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
