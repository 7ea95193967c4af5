#!/usr/bin/env python3
"""Where the motion prior's flow error sits, and how well the poses' lines hold.

    python tools/prior_error_parts.py SCENE [--views 12] [--frames 20 | --frames-max 50] [KEY=VALUE ...]
    python tools/prior_error_parts.py --orbit [--width 346 --height 260 --fov 60]

SCENE mode (a simulated scene with ground-truth flow): one window of ``--frames`` frames centred on
each of ``--views`` ground-truth views (as ``tools/validate_prior.py``), the prior fitted with the
settings given, and per window, on the object's event pixels: the endpoint error (EPE, px); the error
of the window's mean flow (a global motion error); the best single scale of the prior's flow against
the truth and the EPE left after that rescaling (a speed error); how far the truth used (the view's
flow x the window's duration) is from the exact displacement over the window (each pixel's point
unprojected with the view's depth, projected at the window's two poses: the truth's own error, which
grows with the window); and, where the scene has poses, the mean distance of the true displacement
from its point's line (``fastev.priors.epipolar``: how well the first-order lines hold on that scene).
Prints one row per window and the medians (``--frames-max``: also by window length).

``--orbit`` mode: a camera orbiting a centre at 4 m (looking at it), for turns of 2 to 90 degrees a
window: the largest distance of the exact flow of points 3-5 m away from their nodes' lines (px),
the first-order error that ``MAX_LINE_ERROR_PX`` bounds.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from validate_prior import _subset, centred_windows, scored_truth, window_lengths  # noqa: E402

from fastev.config import load_config  # noqa: E402
from fastev.priors import cmax  # noqa: E402
from fastev.priors.epipolar import CameraMotion, scene_motion  # noqa: E402
from fastev.priors.prior import compute_motion_prior, settings_from_config  # noqa: E402
from fastev.priors.validation import window_displacement  # noqa: E402
from fastev.scene import Scene  # noqa: E402
from fastev.scene.camera import PinholeCamera  # noqa: E402
from fastev.scene.trajectory import Trajectory, look_at  # noqa: E402


def _across(r: np.ndarray, e: np.ndarray) -> np.ndarray:
    """|r x e| [N]: the distance of displacements r [N, 2] from lines of unit direction e [N, 2]."""
    return np.abs(r[:, 0] * e[:, 1] - r[:, 1] * e[:, 0])


def error_parts(scene: Scene, views: int, frames: int, settings: dict, frames_max: int | None = None) -> list[dict]:
    gt = scene.gt
    pick = _subset(len(gt), views)
    w = centred_windows(scene.trajectory.timestamps, gt.times[pick], window_lengths(len(pick), frames, frames_max))
    motion = scene_motion(scene)
    prior = compute_motion_prior(scene.events, w, settings_from_config({**settings}), progress=False, motion=motion)
    h, wd = scene.events.height, scene.events.width
    rows = []
    for i in np.flatnonzero(prior.valid):
        truth = scored_truth(scene, prior, w, pick, i)
        if truth is None:
            continue
        (ref, m), v = truth, pick[i]
        p, r = prior.flow[i].astype(np.float64)[m], ref[m].astype(np.float64)
        scale = float((p * r).sum() / (r * r).sum())
        row = {
            "view": int(v),
            "frames": int(w.end_frames[i] - w.start_frames[i]),
            "epe_px": float(np.linalg.norm(p - r, axis=1).mean()),
            "true_px": float(np.linalg.norm(r, axis=1).mean()),
            "mean_flow_error_px": float(np.linalg.norm(p.mean(0) - r.mean(0))),
            "best_scale": scale,
            "epe_rescaled_px": float(np.linalg.norm(p / scale - r, axis=1).mean()),
        }
        if gt.depth is not None:  # the truth itself: flow x duration against the exact displacement
            exact = window_displacement(
                scene.camera, gt.depth[v], gt.poses[v], *scene.trajectory.interpolate(np.array([w.t0[i], w.t1[i]]))
            )[m]
            row["truth_linearised_px"] = float(np.nanmean(np.linalg.norm(r - exact, axis=1)))
        if motion is not None:  # the lines at every pixel (a node grid of the sensor's own size)
            a, e, ok = motion.node_lines(w.t0[i : i + 1], w.t1[i : i + 1], (h, wd), h, wd)
            a, e, ok = a.reshape(h, wd, 2)[m], e.reshape(h, wd, 2)[m], ok.reshape(h, wd)[m]
            row["truth_off_line_px"] = float(_across((r - a)[ok], e[ok]).mean()) if ok.any() else float("nan")
        rows.append(row)
    return rows


def orbit_line_errors(width: int, height: int, fov: float) -> list[tuple[float, float]]:
    """(turn in degrees a window, largest distance in px of an exact flow from its line) for an orbit."""
    cam = PinholeCamera.from_fov(width, height, fov)
    times = np.linspace(0.0, 1.0, 11)
    out = []
    for deg in (2, 7, 15, 30, 45, 60, 90):
        poses = np.stack(
            [look_at(np.array([4 * np.cos(t), 4 * np.sin(t), 1.0]), np.zeros(3)) for t in np.deg2rad(deg) * times]
        )
        motion = CameraMotion(cam, Trajectory(times, poses))
        a, e, _ = (
            t[0]
            for t in motion.node_lines(np.array([0.0]), np.array([1.0]), (9, 9), height, width, max_error_px=np.inf)
        )  # the check's subject, unchecked
        p0, pr, p1 = motion.trajectory.interpolate(np.array([0.0, 0.5, 1.0]))
        x, y = cmax.node_positions((9, 9), height, width)
        rays = np.stack([(x - cam.cx) / cam.fx, (y - cam.cy) / cam.fy, np.ones_like(x)], axis=-1)
        worst = 0.0
        for depth in (3.0, 3.5, 4.0, 4.5, 5.0):
            pts = depth * rays @ pr[:3, :3].T + pr[:3, 3]
            seen = [np.stack(cam.project((pts - q[:3, 3]) @ q[:3, :3]), axis=-1) for q in (p0, p1)]
            worst = max(worst, float(np.nanmax(_across(seen[1] - seen[0] - a, e))))
        out.append((float(deg), worst))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene", nargs="?", type=Path)
    ap.add_argument("--views", type=int, default=12)
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument(
        "--frames-max",
        type=int,
        default=None,
        help="draw each window's frames from U[1, FRAMES_MAX] (the trainer's windows) instead",
    )
    ap.add_argument("--orbit", action="store_true", help="the lines' first-order error on an orbit instead")
    ap.add_argument("--width", type=int, default=346)
    ap.add_argument("--height", type=int, default=260)
    ap.add_argument("--fov", type=float, default=60.0, help="horizontal field of view, degrees (--orbit)")
    a, overrides = ap.parse_known_args(argv)
    if a.orbit:
        print("| turn a window (degrees) | largest distance of an exact flow from its line px |\n|---|---|")
        for deg, worst in orbit_line_errors(a.width, a.height, a.fov):
            print(f"| {deg:g} | {worst:.2f} |")
        return 0
    if a.scene is None:
        ap.error("give a SCENE, or --orbit")
    scene = Scene.load(a.scene)
    if scene.gt is None or scene.gt.flow is None:
        ap.error(f"{a.scene}: no ground-truth flow (simulated scenes carry it)")
    settings = {k: v for k, v in load_config([], overrides)["priors"].items() if k != "batch_windows"}
    rows = error_parts(scene, a.views, a.frames, settings, a.frames_max)
    if not rows:
        print(f"{a.scene}: no window with enough event pixels on the object", file=sys.stderr)
        return 2
    keys = [k for k in rows[0] if k != "view"]
    print("| view | " + " | ".join(keys) + " |\n|" + "---|" * (len(keys) + 1))

    def cells(values: dict) -> str:
        return " | ".join(f"{values[k]:.0f}" if k == "frames" else f"{values[k]:.3f}" for k in keys)

    def medians(sel: list[dict]) -> dict:
        return {k: np.nanmedian([r[k] for r in sel]) for k in keys}

    for r in rows:
        print(f"| {r['view']} | {cells(r)} |")
    print(f"| median | {cells(medians(rows))} |")
    if a.frames_max:
        for lo, hi in ((1, 10), (11, 20), (21, 30), (31, 40), (41, a.frames_max)):
            sel = [r for r in rows if lo <= r["frames"] <= hi]
            if sel:
                print(f"| median of {len(sel)}, {lo}-{hi} frames | {cells(medians(sel))} |")
    return 0


if __name__ == "__main__":
    from fastev.errors import run_reporting_errors

    sys.exit(run_reporting_errors("prior_error_parts.py", main))
