#!/usr/bin/env python3
"""The floor of each motion model: its best fit to the simulator's ground-truth flow itself.

    python tools/prior_model_floor.py SCENE [SCENE ...] [--views 8] [--frames 20] [--nodes 9 17 33]
    python tools/prior_model_floor.py SCENE [SCENE ...] --contrast [--views 8] [--frames 20] [KEY=VALUE ...]

For windows of ``--frames`` frames centred on ground-truth views (as ``tools/validate_prior.py``),
the ground-truth displacement over the window on event pixels inside the object mask is fitted,
by least squares, with one homography (OpenCV, all points) and with bilinear node fields of
n x n nodes spanning the image (``grid_flow``'s field); the mean residual (px) per window is what no
contrast maximisation with that model can beat. Prints one line per window and the medians.

``--contrast`` asks whether the rest of the prior's error is the optimiser's or the objective's: it
fits the prior (grid_flow, the defaults plus any ``priors.KEY=VALUE``), replaces its node field by the
least-squares fit to the ground truth (nodes with event support; the others keep the prior's), and
compares the two fields' contrast gain (the prior's objective) and endpoint error on the object's
event pixels. Where the ground-truth field scores lower, no better ascent of that objective finds it.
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

from fastev.config import load_config  # noqa: E402
from fastev.priors.epipolar import scene_motion  # noqa: E402
from fastev.priors.prior import compute_motion_prior, contrast_gain, settings_from_config  # noqa: E402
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


def node_matrix(xy: np.ndarray, nodes: tuple[int, int], height: int, width: int) -> np.ndarray:
    """[N, R C] bilinear weights of the points xy [N, 2] (px) to the nodes of grid_flow's field
    (``fastev_kernels.event_warp.grid_node_weights``)."""
    idx, wts = grid_node_weights(torch.from_numpy(xy[:, 0]), torch.from_numpy(xy[:, 1]), height, width, nodes)
    a = np.zeros((len(xy), nodes[0] * nodes[1]))
    np.add.at(a, (np.arange(len(xy))[:, None], idx.numpy()), wts.numpy())
    return a


def node_field_residual(xy: np.ndarray, disp: np.ndarray, nodes: int, height: int, width: int) -> float:
    """Mean residual (px) of the least-squares bilinear field on nodes x nodes fitted to disp [N, 2]."""
    a = node_matrix(xy, (nodes, nodes), height, width)
    coef, *_ = np.linalg.lstsq(a, disp, rcond=None)
    return float(np.linalg.norm(a @ coef - disp, axis=1).mean())


def window_targets(scene: Scene, views: int, frames: int):
    """The windows centred on ``views`` ground-truth views and, per window, the object's event pixels
    xy [N, 2] and their ground-truth displacement over the window [N, 2] (None: under 20 pixels)."""
    gt = scene.gt
    pick = _subset(len(gt), views)
    w = centred_windows(scene.trajectory.timestamps, gt.times[pick], frames)
    targets = []
    for i, v in enumerate(pick):
        disp = gt.flow[v] * (w.t1[i] - w.t0[i])  # [H, Wd, 2] px over the window
        m = event_pixels(scene, w.t0[i], w.t1[i])
        if gt.mask is not None:
            m &= gt.mask[v]
        ys, xs = np.nonzero(m)
        ok = len(xs) >= 20
        targets.append((np.stack([xs, ys], 1).astype(np.float64), disp[ys, xs].astype(np.float64)) if ok else None)
    return pick, w, targets


def contrast_check(scene: Scene, views: int, frames: int, overrides: list[str]) -> list[tuple]:
    """Per window (view, gain of the prior, gain of the ground-truth node field, EPE of each, px), for
    grid_flow: see the module docstring."""
    cfg = dict(load_config([], overrides)["priors"])
    s = settings_from_config(cfg)
    if s.model != "grid_flow":
        raise SystemExit(f"--contrast compares grid_flow node fields; priors.model is {s.model!r}")
    pick, w, targets = window_targets(scene, views, frames)
    settings = {k: v for k, v in cfg.items() if k != "batch_windows"}
    prior = compute_motion_prior(
        scene.events, w, settings_from_config({**settings}), progress=False, motion=scene_motion(scene)
    )
    h, wd = scene.events.height, scene.events.width
    truth = prior.params.copy()
    rows = []
    for i, t in enumerate(targets):
        if t is None or not prior.valid[i]:
            continue
        a = node_matrix(t[0], s.grid_nodes, h, wd)
        held = a.sum(axis=0) >= 1.0  # nodes the object's pixels pin down
        nodes = prior.params[i, 2:].reshape(-1, 2).astype(np.float64)
        coef, *_ = np.linalg.lstsq(a[:, held], t[1] - a[:, ~held] @ nodes[~held], rcond=None)
        gt_nodes = nodes.copy()
        gt_nodes[held] = coef
        truth[i, 2:] = gt_nodes.reshape(-1)
        rows.append(
            [
                int(pick[i]),
                i,
                float(np.linalg.norm(a @ nodes - t[1], axis=1).mean()),
                float(np.linalg.norm(a @ gt_nodes - t[1], axis=1).mean()),
            ]
        )
    if not rows:
        return []
    keep = np.array([r[1] for r in rows], dtype=np.int64)
    gains = contrast_gain(scene.events, w.take(keep), truth[keep], s)
    return [(v, float(prior.gain[i]), float(g), e_fit, e_gt) for (v, i, e_fit, e_gt), g in zip(rows, gains)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="+", type=Path)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--nodes", type=int, nargs="+", default=[9, 17, 33])
    ap.add_argument(
        "--contrast", action="store_true", help="compare the prior's contrast with that of the ground-truth node field"
    )
    a, overrides = ap.parse_known_args(argv)
    bad = [o for o in overrides if "=" not in o or o.startswith("-")]
    if bad or (overrides and not a.contrast):
        ap.error(f"unrecognized arguments: {' '.join(bad or overrides)}")
    for path in a.scenes:
        scene = Scene.load(path)
        if scene.gt is None or scene.gt.flow is None:
            print(f"{path}: no ground-truth flow", file=sys.stderr)
            return 2
        name = scene.meta.name
        if a.contrast:
            rows = contrast_check(scene, a.views, a.frames, overrides)
            for v, g_fit, g_gt, e_fit, e_gt in rows:
                print(
                    f"{name} view {v}: contrast gain prior {g_fit:.3f}, ground-truth field {g_gt:.3f}; "
                    f"EPE prior {e_fit:.2f} px, ground-truth field {e_gt:.2f} px"
                )
            r = np.array([row[1:] for row in rows]).reshape(-1, 4)
            higher = int((r[:, 0] >= r[:, 1]).sum())
            print(
                f"| {name} | {a.frames} | {len(r)} | {np.median(r[:, 2]):.2f} | {np.median(r[:, 3]):.2f} | "
                f"{np.median(r[:, 0]):.3f} | {np.median(r[:, 1]):.3f} | {higher} of {len(r)} |"
            )
            continue
        pick, _, targets = window_targets(scene, a.views, a.frames)
        rows = []
        for v, t in zip(pick, targets):
            if t is None:
                continue
            xy, d = t
            h, wd = scene.events.height, scene.events.width
            r = [homography_residual(xy, d)] + [node_field_residual(xy, d, n, h, wd) for n in a.nodes]
            rows.append(r)
            print(
                f"{name} view {v}: |disp| {np.linalg.norm(d, axis=1).mean():.2f} px, homography "
                f"{r[0]:.2f}, " + ", ".join(f"{n}x{n} nodes {x:.2f}" for n, x in zip(a.nodes, r[1:]))
            )
        med = np.median(np.array(rows), axis=0)
        print(f"| {name} | {a.frames} | {len(rows)} | {med[0]:.2f} | " + " | ".join(f"{x:.2f}" for x in med[1:]) + " |")
    return 0


if __name__ == "__main__":
    from fastev.errors import run_reporting_errors

    sys.exit(run_reporting_errors("prior_model_floor.py", main))
