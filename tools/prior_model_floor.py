#!/usr/bin/env python3
"""The floor of each motion model: its best fit to the simulator's ground-truth flow itself.

    python tools/prior_model_floor.py SCENE [SCENE ...] [--views 8] [--frames 20] [--nodes 9 17 33]

For windows of ``--frames`` frames centred on ground-truth views (as ``tools/validate_prior.py``),
the ground-truth displacement over the window on event pixels inside the object mask is fitted,
by least squares, with one homography (OpenCV, all points) and with bilinear node fields of
n x n nodes spanning the image (``grid_flow``'s field); the mean residual (px) per window is what no
contrast maximisation with that model can beat. Prints one line per window and the medians.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from validate_prior import _subset, centred_windows  # noqa: E402

from fastev.scene import Scene  # noqa: E402
from fastev_kernels.event_warp import grid_node_weights  # noqa: E402


def event_pixels(scene: Scene, t0: float, t1: float) -> np.ndarray:
    """[H, Wd] bool pixels with at least one event in [t0, t1)."""
    return scene.events.counts(t0, t1) > 0


def homography_residual(xy: np.ndarray, disp: np.ndarray) -> float:
    """Mean residual (px) of the least-squares homography from xy [N, 2] to xy + disp."""
    src, dst = xy.astype(np.float64), (xy + disp).astype(np.float64)
    h, _ = cv2.findHomography(src, dst, 0)
    return float(np.linalg.norm(cv2.perspectiveTransform(src[None], h)[0] - dst, axis=1).mean())


def node_field_residual(xy: np.ndarray, disp: np.ndarray, nodes: int, height: int, width: int) -> float:
    """Mean residual (px) of the least-squares bilinear field on nodes x nodes (grid_flow's stencil,
    ``fastev_kernels.event_warp.grid_node_weights``)."""
    idx, wts = grid_node_weights(torch.from_numpy(xy[:, 0]), torch.from_numpy(xy[:, 1]), height, width,
                                 (nodes, nodes))
    a = np.zeros((len(xy), nodes * nodes))
    np.add.at(a, (np.arange(len(xy))[:, None], idx.numpy()), wts.numpy())
    coef, *_ = np.linalg.lstsq(a, disp, rcond=None)
    return float(np.linalg.norm(a @ coef - disp, axis=1).mean())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="+", type=Path)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--nodes", type=int, nargs="+", default=[9, 17, 33])
    a = ap.parse_args(argv)
    for path in a.scenes:
        scene = Scene.load(path)
        gt = scene.gt
        if gt is None or gt.flow is None:
            print(f"{path}: no ground-truth flow", file=sys.stderr)
            return 2
        pick = _subset(len(gt), a.views)
        w = centred_windows(scene.trajectory.timestamps, gt.times[pick], a.frames)
        rows = []
        for i, v in enumerate(pick):
            disp = gt.flow[v] * (w.t1[i] - w.t0[i])              # [H, Wd, 2] px over the window
            m = event_pixels(scene, w.t0[i], w.t1[i])
            if gt.mask is not None:
                m &= gt.mask[v]
            ys, xs = np.nonzero(m)
            if len(xs) < 20:
                continue
            xy, d = np.stack([xs, ys], 1).astype(np.float64), disp[ys, xs].astype(np.float64)
            r = [homography_residual(xy, d)] + [node_field_residual(xy, d, n, *m.shape) for n in a.nodes]
            rows.append(r)
            print(f"{scene.meta.name} view {v}: |disp| {np.linalg.norm(d, axis=1).mean():.2f} px, homography "
                  f"{r[0]:.2f}, " + ", ".join(f"{n}x{n} nodes {x:.2f}" for n, x in zip(a.nodes, r[1:])))
        med = np.median(np.array(rows), axis=0)
        print(f"| {scene.meta.name} | {a.frames} | {len(rows)} | {med[0]:.2f} | "
              + " | ".join(f"{x:.2f}" for x in med[1:]) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
