#!/usr/bin/env python3
"""Does the geometry loss's assumption hold on a simulated scene? Ground truth in place of render and prior.

    python tools/check_geometry_prior.py SCENE [SCENE ...] [--prior-frames K] [KEY=VALUE ...]

PAEv3d's geometry loss asks s / max(s) = D_min / D on event rays, s the flow magnitude |F| (the
paper: proportional to inverse depth, as for a camera that translates sideways); fastev can instead
use s = the inverse distance the flow implies once the window's known camera rotation is removed
(``fastev.losses.flow_inverse_distance``). This tool puts the simulator's ground truth in place of
the prior's flow and the rendered depth (D: distance along the ray, as rendered), at every
ground-truth view, on the object's pixels, and reports for each choice of s (medians over views):

- corr: the correlation of s with 1 / D (1: the assumption's shape holds up to an offset);
- offset: b / (a mean(1 / D)) of the least-squares fit s = a / D + b (0: proportional, as the loss
  assumes; strongly negative for |F| under a camera that turns to keep the object in view, where
  |F| ~ |1/D - 1/D_fixated|);
- loss at the true depth, and at a constant depth, by ``fastev.losses.geometry_loss`` itself (all
  rays kept): a loss whose target were right would be 0 at the true depth;
- depth error of the target: the distance the loss asks for, D_min max(s) / s, against the true one,
  median |D_target / D - 1| (pixels with s above 1 % of its maximum); and the same with both sides
  scaled by the median of s D instead (the shape of s alone, without the two extreme pixels).

The flow over a short interval h (a tenth of a frame) stands in for a window: the ground-truth flow
(pixels per second at the view) times h, with the trajectory's poses at t and t + h.

``--prior-frames K`` adds the rows that training sees: the motion prior's flow (default settings,
or KEY=VALUE overrides of ``priors.*``) over a window of K frames that starts at each view, with the
window's end poses, in place of the ground-truth flow (event pixels of the object only).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from fastev.config import load_config
from fastev.losses import flow_inverse_distance, geometry_loss
from fastev.priors.epipolar import scene_motion
from fastev.priors.prior import compute_motion_prior, settings_from_config
from fastev.priors.windows import Windows
from fastev.scene import Scene


def figures(s: np.ndarray, dist: np.ndarray) -> dict | None:
    """The figures above for values s [N] against true distances dist [N] (metres)."""
    ok = np.isfinite(s) & np.isfinite(dist) & (dist > 0)
    s, dist = s[ok], dist[ok]
    keep = s > 0.01 * s.max() if s.size else np.zeros(0, dtype=bool)
    if keep.sum() < 20:
        return None
    s, dist = s[keep].astype(np.float64), dist[keep].astype(np.float64)
    inv = 1.0 / dist
    a, b = np.polyfit(inv, s, 1)
    ones = torch.ones(s.size, dtype=torch.float64)
    st = torch.from_numpy(s)
    return {
        "corr": float(np.corrcoef(s, inv)[0, 1]),
        "offset": float(b / (a * inv.mean())) if a != 0 else float("nan"),
        "loss_true": float(geometry_loss(st, torch.from_numpy(dist), ones, 0.0)),
        "loss_const": float(geometry_loss(st, ones * float(np.median(dist)), ones, 0.0)),
        "target_depth_error": float(np.median(np.abs(dist.min() * s.max() / s / dist - 1.0))),
        # the same with both sides scaled by their median product instead of max s and min D: the
        # shape of s alone, without the two extreme pixels the loss's normalisation rests on
        "shape_depth_error": float(np.median(np.abs(np.median(s * dist) / s / dist - 1.0))),
    }


def _values(
    scene: Scene,
    dirs: np.ndarray,
    v: int,
    flow: np.ndarray,
    pose0: np.ndarray,
    pose1: np.ndarray,
    pixels: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(|F|, the de-rotated inverse distance, the true distance), each [N], on view v's object pixels
    (and ``pixels`` [H, W] bool, if given), from a displacement map ``flow`` [H, W, 2] px between the
    camera-to-world poses ``pose0`` and ``pose1`` [4, 4]; ``dirs`` [H, W, 3] the unit pixel directions."""
    gt, cam = scene.gt, scene.camera
    m = (gt.depth[v] > 0) & np.isfinite(gt.depth[v])
    if gt.mask is not None:
        m &= gt.mask[v]
    if pixels is not None:
        m &= pixels
    if m.sum() < 20:
        return None
    d = dirs[m].astype(np.float64)
    f = flow[m].astype(np.float64)
    n = len(d)
    s = flow_inverse_distance(
        torch.from_numpy(f),
        torch.from_numpy(d),
        torch.from_numpy(pose0).expand(n, 4, 4),
        torch.from_numpy(pose1).expand(n, 4, 4),
        cam.fx,
        cam.fy,
    ).numpy()
    return np.linalg.norm(f, axis=-1), s, gt.depth[v][m] / d[:, 2]  # optical-axis depth -> distance along the ray


def truth_values(scene: Scene, dirs: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per view: ``_values`` of the ground-truth flow over a tenth of a frame from the view's time."""
    gt, tr = scene.gt, scene.trajectory
    h = 0.1 * float(np.median(np.diff(tr.timestamps)))
    out = []
    for v in range(len(gt.times)):
        t = float(np.clip(gt.times[v], tr.t_start, tr.t_end - h))
        p0, p1 = tr.interpolate(np.array([t, t + h]))
        if (x := _values(scene, dirs, v, gt.flow[v] * h, p0, p1)) is not None:
            out.append(x)
    return out


def prior_values(
    scene: Scene, dirs: np.ndarray, frames: int, settings: dict
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per view: ``_values`` of the prior's flow over the window of ``frames`` frames starting at the
    view, on the object's event pixels."""
    gt, tr = scene.gt, scene.trajectory
    ft = tr.timestamps
    k = np.clip(np.searchsorted(ft, gt.times), 0, len(ft) - 1 - frames)
    w = Windows(k, k + frames, ft[k], ft[k + frames], frames, 0)
    prior = compute_motion_prior(
        scene.events, w, settings_from_config({**settings}), progress=False, motion=scene_motion(scene)
    )
    out = []
    for v in np.flatnonzero(prior.valid):
        x = _values(scene, dirs, v, prior.flow[v], tr.poses[k[v]], tr.poses[k[v] + frames], prior.density[v] > 0)
        if x is not None:
            out.append(x)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("items", nargs="+", metavar="SCENE or KEY=VALUE", help="scene folders, then priors.* overrides")
    ap.add_argument("--prior-frames", type=int, default=0, help="also with the prior's flow over K-frame windows")
    args = ap.parse_intermixed_args(argv)  # scenes and overrides on either side of --prior-frames
    scenes = [Path(x) for x in args.items if "=" not in x]
    cfg = load_config(overrides=[x for x in args.items if "=" in x])
    settings = {k: v for k, v in cfg["priors"].items() if k != "batch_windows"}
    print(
        "| scene | flow | s | views | corr(s, 1/D) | offset of s = a/D + b | loss at true depth "
        "| loss at constant depth | median depth error of the loss's target "
        "| the same, scaled by the median instead of the extremes |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for path in scenes:
        scene = Scene.load(path)
        gt = scene.gt
        if gt is None or gt.flow is None or gt.depth is None or scene.trajectory is None:
            print(f"{path}: no ground-truth flow, depth and poses (simulated scenes carry them)", file=sys.stderr)
            return 2
        dirs = scene.camera.pixel_directions()  # [H, W, 3] unit, camera frame
        sources = [("ground-truth flow", truth_values(scene, dirs))]
        if args.prior_frames:
            sources.append(
                (f"prior, {args.prior_frames}-frame windows", prior_values(scene, dirs, args.prior_frames, settings))
            )
        for (source, values), (name, k) in (
            (src, kind) for src in sources for kind in (("abs F (the paper)", 0), ("de-rotated", 1))
        ):
            rows = [r for x in values if (r := figures(x[k], x[2])) is not None]
            if not rows:
                print(f"{path}: no view with enough object pixels", file=sys.stderr)
                return 2
            med = {key: float(np.nanmedian([r[key] for r in rows])) for key in rows[0]}
            print(
                f"| {scene.meta.name} | {source} | {name} | {len(rows)} | {med['corr']:.2f} | {med['offset']:+.2f} "
                f"| {med['loss_true']:.3f} | {med['loss_const']:.3f} | {med['target_depth_error']:.2f} | "
                f"{med['shape_depth_error']:.3f} |"
            )
    return 0


if __name__ == "__main__":
    from fastev.errors import run_reporting_errors

    sys.exit(run_reporting_errors("check_geometry_prior.py", main))
