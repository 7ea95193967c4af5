#!/usr/bin/env python3
"""How well the gradient loss's linearised event model predicts a simulated scene's events.

    python tools/check_event_model.py SCENE [--frames 2 4 10 20] [--bins 0.5 1 2 4 8]

PAEv3d's gradient loss asks the rendered log intensity L to satisfy E(u) = -grad L(u) . d(u), with
E = C x the window's summed polarity at pixel u and d the displacement over the window (the prior's
flow). This tool puts the simulator's ground truth in place of the render and the prior (L from the
ground-truth intensity at a ground-truth view, d its flow times the window's duration, windows of
``--frames`` frames centred on it) and reports, on the object's pixels binned by |d| in pixels, the
L1 error of that prediction relative to the L1 of predicting no events at all:
``sum |pred - E| / sum |E|``. Below 1 the linear model carries information about E; at or above 1
it does worse than zero, and a loss built on it teaches wrong gradients.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from validate_prior import centred_windows  # noqa: E402

from fastev.config import load_settings  # noqa: E402
from fastev.losses import log_intensity  # noqa: E402
from fastev.model import event_settings  # noqa: E402
from fastev.scene import Scene  # noqa: E402


def summed_polarity(scene: Scene, t0: float, t1: float) -> np.ndarray:
    """[H, Wd] float64 sum of polarities (+1 / -1) per pixel in [t0, t1)."""
    ev = scene.events.slice_time(t0, t1)
    out = np.zeros((scene.events.height, scene.events.width))
    np.add.at(out, (ev.y.astype(np.int64), ev.x.astype(np.int64)), np.sign(ev.p.astype(np.float64)))
    return out


def linear_model_errors(scene: Scene, frames: int, bins: list[float]) -> list[tuple[float, float, int]]:
    """Per |d| bin (the last one open-ended): (sum |pred - E|, sum |E|, pixels) over every ground-truth view."""
    gt = scene.gt
    import torch

    C, eps, gamma = event_settings(scene, load_settings().train)  # as the trainer reads them
    w = centred_windows(scene.trajectory.timestamps, gt.times, frames)
    edges = np.array([0.0, *bins, np.inf])
    acc = np.zeros((len(edges) - 1, 3))
    for v in range(len(gt)):
        img = gt.intensity[v].astype(np.float64)
        img = img.mean(-1) if img.ndim == 3 else img
        L = log_intensity(torch.from_numpy(img), gamma, eps).numpy()
        gy, gx = np.gradient(L)
        d = gt.flow[v].astype(np.float64) * (w.t1[v] - w.t0[v])  # [H, Wd, 2] px over the window
        pred = -(gx * d[..., 0] + gy * d[..., 1])
        E = C * summed_polarity(scene, w.t0[v], w.t1[v])
        m = gt.mask[v] if gt.mask is not None else np.ones(L.shape, bool)
        mag = np.linalg.norm(d, axis=-1)
        k = np.digitize(mag, edges) - 1
        for b in range(len(edges) - 1):
            sel = m & (k == b)
            acc[b] += (np.abs(pred - E)[sel].sum(), np.abs(E)[sel].sum(), sel.sum())
    return [tuple(r) for r in acc]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", type=Path)
    ap.add_argument("--frames", type=int, nargs="+", default=[2, 4, 10, 20])
    ap.add_argument("--bins", type=float, nargs="+", default=[0.5, 1, 2, 4, 8])
    a = ap.parse_args(argv)
    scene = Scene.load(a.scene)
    if scene.gt is None or scene.gt.flow is None or scene.gt.intensity is None:
        print(f"{a.scene}: needs ground-truth intensity and flow (a simulated scene)", file=sys.stderr)
        return 2
    labels = [f"{lo:g}-{hi:g}" for lo, hi in zip([0, *a.bins[:-1]], a.bins)] + [f">= {a.bins[-1]:g}"]
    print("| frames per window | " + " | ".join(f"|d| {x} px" for x in labels) + " |")
    print("|---" * (len(labels) + 1) + "|")
    for k in a.frames:
        rows = linear_model_errors(scene, k, a.bins)
        cells = [f"{e / z:.2f} ({int(n)} px)" if z > 0 else f"- ({int(n)} px)" for e, z, n in rows]
        print(f"| {k} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    from fastev.errors import run_reporting_errors

    sys.exit(run_reporting_errors("check_event_model.py", main))
