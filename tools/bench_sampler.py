#!/usr/bin/env python3
"""Time the trainer's pixel sampler per step on a synthetic full-size event stream (CPU).

    python tools/bench_sampler.py [--pixels 2048] [--windows 4] [--module PATH] [--repeats 30]
        [--shape FRAMES HEIGHT WIDTH]

Builds per-frame cumulative polarity sums like the trainer's (default 346 x 260, 1001 frames, about
5 % of the pixels changing per frame, FRAMES - 2 windows of 1-99 frames), then prints the median milliseconds of
``PixelSampler.sample`` per strategy and the set-up time. ``--module`` loads ``PixelSampler`` from
another file (e.g. an older ``fastev/sampling.py`` from ``git show REV:fastev/sampling.py``), so an
old and a new sampler are timed on the same machine with the same inputs.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import sys
import time
from pathlib import Path

import torch

from fastev.config import load_settings


def _sampler_class(module: Path | None):
    if module is None:
        from fastev.sampling import PixelSampler

        return PixelSampler
    # the file's relative imports (.errors) resolve inside the installed fastev package
    spec = importlib.util.spec_from_file_location("fastev._bench_sampling", module)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod.PixelSampler


def synthetic_cumulative(frames: int = 1001, height: int = 260, width: int = 346, seed: int = 0):
    """[F, H, W] int16 cumulative polarity sums and [F - 2] start / end frames of windows of
    1 to min(99, F - 2) frames."""
    g = torch.Generator().manual_seed(seed)
    steps = torch.randint(-1, 2, (frames, height, width), generator=g, dtype=torch.int16)
    steps *= (torch.rand(frames, height, width, generator=g) < 0.05).to(torch.int16)
    longest = min(99, frames - 2)
    start = torch.randint(0, frames - longest - 1, (frames - 2,), generator=g)  # the draws of earlier runs at 1001
    return (
        torch.cumsum(steps, 0, dtype=torch.int16),
        start,
        start + torch.randint(1, longest + 1, (frames - 2,), generator=g),
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pixels", type=int, default=2048, help="pixels per step (per pose)")
    ap.add_argument("--windows", type=int, default=4, help="windows per step (train.window.windows_per_step)")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--module", type=Path, help="a sampling.py to time instead of the installed one")
    ap.add_argument("--strategies", nargs="*", default=["density_patches", "eventnerf_pixels"])
    ap.add_argument("--shape", nargs=3, type=int, default=[1001, 260, 346], metavar=("FRAMES", "HEIGHT", "WIDTH"))
    a = ap.parse_args(argv)
    if a.shape[0] < 3 or min(a.shape[1:]) < 2:
        ap.error(f"--shape: expected at least 3 frames and 2 x 2 pixels, got {a.shape}")
    cls = _sampler_class(a.module)
    cum, start, end = synthetic_cumulative(*a.shape)
    print(
        f"sampler {a.module or 'fastev.sampling'}, {a.pixels} pixels x {a.windows} windows per step, "
        f"{tuple(cum.shape)} cumulative sums, {len(start)} windows, torch threads {torch.get_num_threads()}"
    )
    for strategy in a.strategies:
        cfg = load_settings([], [f"train.sampling.strategy={strategy}", "train.losses.grad.weight=0"]).train.sampling
        t = time.perf_counter()
        sampler = cls(cum, start, end, cfg, torch.Generator().manual_seed(1))
        setup = time.perf_counter() - t
        times = []
        for _ in range(a.repeats):
            t = time.perf_counter()
            sampler.sample(a.pixels, a.windows)
            times.append(time.perf_counter() - t)
        print(
            f"{strategy}: {1e3 * statistics.median(times):.2f} ms per step (median of {a.repeats}), "
            f"set-up {setup:.2f} s"
        )
    return 0


if __name__ == "__main__":
    from fastev.errors import run_reporting_errors

    sys.exit(run_reporting_errors("bench_sampler.py", main))
