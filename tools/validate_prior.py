#!/usr/bin/env python3
"""Validate the motion prior: endpoint error against ground-truth flow, contrast gain on real data.

    python tools/validate_prior.py SCENE [SCENE ...] [--frames 4 | --frames-max 50] [--device cpu] [--json OUT]
        [--stage-times] [--refits] [KEY=VALUE ...]

For a simulated scene (ground-truth flow at its test views), one window of ``--frames`` frames is
centred on every test view; the prior's displacement over the window is compared with the
ground-truth flow times the window's duration, on pixels with events inside the object mask (the
tables' EPE). Where the scene has depth, also against the exact displacement in the flow's own
convention (``flow[y, x]``: the content at (x, y) at the window's start; ``start_time_error``): the
view's flow belongs to the point at a pixel at the window's middle, which over a long window has
moved several pixels from where it was at the start.
For an events-only recording (no ground truth) the contrast gain of the trainer's windows is
reported. Prints a Markdown table row per scene.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from fastev.config import Config, load_config
from fastev.priors import validation
from fastev.priors.epipolar import scene_motion
from fastev.priors.prior import compute_motion_prior, settings_from_config
from fastev.priors.scene_prior import scene_windows
from fastev.priors.validation import error_summary, scored_pixels, view_pixels_at
from fastev.priors.windows import Windows
from fastev.scene import Scene
from fastev.settings.train import WindowSettings


def centred_windows(frame_times: np.ndarray, view_times: np.ndarray, frames: int | np.ndarray) -> Windows:
    """One window of ``frames`` frames (one count, or one per view) around each view time (clipped to
    the trajectory)."""
    frames = np.broadcast_to(np.asarray(frames, dtype=np.int64), view_times.shape)
    k = np.searchsorted(frame_times, view_times)
    start = np.clip(k - frames // 2, 0, len(frame_times) - 1 - frames)
    end = start + frames
    return Windows(
        start.astype(np.int64), end.astype(np.int64), frame_times[start], frame_times[end], int(frames.max()), 0
    )


def window_lengths(count: int, frames: int, frames_max: int | None, seed: int = 0) -> np.ndarray:
    """[count] frames per window: ``frames`` each, or drawn from U[1, frames_max] as the trainer draws them."""
    if not frames_max:
        return np.full(count, frames, dtype=np.int64)
    return np.random.default_rng(seed).integers(1, frames_max + 1, size=count)


def _subset(n: int, count: int | None) -> np.ndarray:
    """``count`` indices evenly spread over range(n) (all when None)."""
    return np.arange(n) if not count or count >= n else np.linspace(0, n - 1, count).round().astype(int)


def scored_truth(scene: Scene, prior, w: Windows, pick: np.ndarray, i: int) -> tuple[np.ndarray, np.ndarray] | None:
    """Window ``i``'s ground truth: (displacement [H, W, 2] px over the window, scored pixels [H, W] bool:
    the window's event pixels inside the object mask), the window centred on ground-truth view
    ``pick[i]``; None with fewer than ``validation.MIN_SCORED_PIXELS`` scored pixels."""
    gt, v = scene.gt, pick[i]
    m = scored_pixels(prior.density[i], gt.mask[v] if gt.mask is not None else None)
    return None if m is None else (gt.flow[v] * (w.t1[i] - w.t0[i]), m)


def start_time_error(scene: Scene, flow: np.ndarray, w: Windows, pick: np.ndarray, i: int, m: np.ndarray) -> float:
    """EPE px of window ``i``'s ``flow`` [H, W, 2] in its own convention: ``flow[y, x]`` is the displacement
    over the window of the content at (x, y) at the window's start. Each scored pixel ``m`` [H, W] of the
    view ``pick[i]`` (at the window's middle) is unprojected with the view's depth, projected at the
    window's two poses (its start position q0 and the exact displacement), and the flow is read at q0
    (bilinear); NaN where the scene has no depth or no point stays inside the image."""
    gt = scene.gt
    if gt.depth is None:
        return float("nan")
    v = pick[i]
    start, end = view_pixels_at(
        scene.camera, gt.depth[v], gt.poses[v], scene.trajectory.interpolate(np.array([w.t0[i], w.t1[i]]))
    )
    q0, exact = start[m], (end - start)[m]  # [M, 2] each
    h, wd = m.shape
    keep = (
        np.isfinite(q0).all(1)
        & np.isfinite(exact).all(1)
        & (q0[:, 0] >= 0)
        & (q0[:, 0] <= wd - 1)
        & (q0[:, 1] >= 0)
        & (q0[:, 1] <= h - 1)
    )
    if not keep.any():
        return float("nan")
    q0, exact = q0[keep], exact[keep]
    x0, y0 = np.minimum(np.floor(q0[:, 0]).astype(int), wd - 2), np.minimum(np.floor(q0[:, 1]).astype(int), h - 2)
    fx, fy = (q0[:, 0] - x0)[:, None], (q0[:, 1] - y0)[:, None]
    f = flow.astype(np.float64)
    read = (1 - fy) * ((1 - fx) * f[y0, x0] + fx * f[y0, x0 + 1]) + fy * (
        (1 - fx) * f[y0 + 1, x0] + fx * f[y0 + 1, x0 + 1]
    )
    return float(np.linalg.norm(read - exact, axis=1).mean())


def window_errors(
    scene: Scene,
    prior,
    w: Windows,
    pick: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, dict[int, np.ndarray]]:
    """(EPE [W], true displacement [W], scored pixels {window: [H, W] bool}): px means over each window's
    scored pixels (``scored_truth``) for the windows ``w`` centred on ground-truth views ``pick`` [W];
    NaN (and no mask) where the window has no prior or too few scored pixels."""
    return validation.window_errors(prior, lambda i: scored_truth(scene, prior, w, pick, i))


def refit_report(
    scene: Scene, frames: int, device: str, settings: dict, views: int | None, frames_max: int | None = None
) -> list[dict]:
    """The windows whose contrast gain under the anchors' motion is below 1, each scored twice: with the
    anchors' motion (``refit_below`` ~ 0: no refit) and with its own fit where that scores higher
    (``refit_below`` = 1). One dict per such window: frames, the two gains and, with ground truth, EPEs."""
    pick = _subset(len(scene.gt), views)
    lengths = window_lengths(len(pick), frames, frames_max)
    w = centred_windows(scene.trajectory.timestamps, scene.gt.times[pick], lengths)
    run = {}
    for name, below in (("anchors", 1e-9), ("own", 1.0)):
        run[name] = compute_motion_prior(
            scene.events,
            w,
            settings_from_config({**{**settings, "refit_below": below}}),
            device=device,
            progress=False,
            motion=scene_motion(scene),
        )
    errs = {name: window_errors(scene, p, w, pick)[0] for name, p in run.items()}
    rows = []
    for i in np.flatnonzero(run["anchors"].valid & (run["anchors"].gain < 1.0)):
        rows.append(
            {
                "window": int(i),
                "frames": int(lengths[i]),
                "gain_anchors": float(run["anchors"].gain[i]),
                "gain_own": float(run["own"].gain[i]),
                "refitted": bool(run["own"].refitted[i]),
                "epe_anchors_px": float(errs["anchors"][i]),
                "epe_own_px": float(errs["own"][i]),
            }
        )
    return rows


def flow_errors(
    scene: Scene, frames: int, device: str, settings: dict, views: int | None, frames_max: int | None = None
) -> dict:
    gt = scene.gt
    pick = _subset(len(gt), views)
    lengths = window_lengths(len(pick), frames, frames_max)
    w = centred_windows(scene.trajectory.timestamps, gt.times[pick], lengths)
    t0 = time.perf_counter()
    prior = compute_motion_prior(
        scene.events, w, settings_from_config({**settings}), device=device, progress=False, motion=scene_motion(scene)
    )
    seconds = time.perf_counter() - t0
    epe_all, mag_all, masks = window_errors(scene, prior, w, pick)
    start = [start_time_error(scene, prior.flow[i], w, pick, i, m) for i, m in masks.items()]
    errors = error_summary(epe_all, mag_all)
    return {
        "scene": scene.meta.name,
        "windows": errors.pop("windows"),
        "frames_per_window": f"U[1, {frames_max}] (median {np.median(lengths):g})" if frames_max else frames,
        **errors,
        "median_epe_start_px": float(np.nanmedian(start)) if np.isfinite(start).any() else float("nan"),
        "mean_epe_start_px": float(np.nanmean(start)) if np.isfinite(start).any() else float("nan"),
        "median_gain": float(np.nanmedian(prior.gain[prior.valid])),
        "seconds": seconds,
        "windows_per_s": len(w) / seconds,
        "model": prior.model,
        "fits_on_lines": list(prior.fits_on_lines),
    }


def contrast_gains(scene: Scene, device: str, settings: dict, window: WindowSettings, views: int | None) -> dict:
    w = scene_windows(scene, window)
    pick = _subset(len(w), views)
    w = w.take(pick)
    t0 = time.perf_counter()
    prior = compute_motion_prior(
        scene.events, w, settings_from_config({**settings}), device=device, progress=False, motion=scene_motion(scene)
    )
    seconds = time.perf_counter() - t0
    g = prior.gain[prior.valid]
    return {
        "scene": scene.meta.name,
        "windows": int(prior.valid.sum()),
        "invalid": int((~prior.valid).sum()),
        "median_gain": float(np.median(g)),
        "min_gain": float(g.min()),
        "fraction_gain_above_1.5": float(np.mean(g > 1.5)),
        "seconds": seconds,
        "model": prior.model,
        "anchors": int(prior.anchors[0]),
        "anchor_s": float(prior.anchors[1]),
        "anchor_note": prior.summary().get("anchor_note"),
    }


@contextlib.contextmanager
def stage_timer():
    """Inside, the prior's ascent stages and its multi-start search run under timers; yields the
    {stage: seconds} they fill (a stage named by its model, node or patch grid and pyramid scales)."""
    from fastev.priors import cmax

    times: dict = {}
    stage, search = cmax._stage, cmax._search_translation

    def timed_stage(batch, model, grid, theta, s, active, scales, penalty=None, reparam=None):
        t = time.perf_counter()
        out = stage(batch, model, grid, theta, s, active, scales, penalty=penalty, reparam=reparam)
        key = f"{model} {grid[0]}x{grid[1]} at scales {', '.join(f'{v:g}' for v in scales)}"
        times[key] = times.get(key, 0.0) + time.perf_counter() - t
        return out

    def timed_search(batch, s):
        t = time.perf_counter()
        out = search(batch, s)
        times["multi-start search"] = times.get("multi-start search", 0.0) + time.perf_counter() - t
        return out

    cmax._stage, cmax._search_translation = timed_stage, timed_search
    try:
        yield times
    finally:
        cmax._stage, cmax._search_translation = stage, search


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="+", type=Path)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument(
        "--frames-max",
        type=int,
        default=None,
        help="draw each window's frames from U[1, FRAMES_MAX] (the trainer's windows) instead",
    )
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--views", type=int, default=None, help="use this many windows, evenly spread (default all)")
    ap.add_argument(
        "--refits",
        action="store_true",
        help="also list the windows the anchors' motion leaves below gain 1, with the anchors' "
        "motion and with their own fit (gain, EPE): what priors.refit_below trades",
    )
    ap.add_argument(
        "--stage-times",
        action="store_true",
        help="also print the seconds spent in each ascent stage (model, nodes, pyramid scales)",
    )
    a, overrides = ap.parse_known_args(argv)  # trailing KEY=VALUE config overrides
    bad = [o for o in overrides if "=" not in o or o.startswith("-")]
    if bad:
        ap.error(f"unrecognized arguments: {' '.join(bad)}")
    cfg = load_config([], overrides)
    settings = dict(cfg["priors"])
    with stage_timer() if a.stage_times else contextlib.nullcontext() as stage_times:
        rows = [_validate(path, a, settings, cfg, stage_times) for path in a.scenes]
    if a.json:
        a.json.write_text(json.dumps(rows, indent=2))
    return 0


def _validate(path: Path, a: argparse.Namespace, settings: dict, cfg: dict, stage_times: dict | None) -> dict:
    """One scene's table row (printed), and its stage times when timed."""
    scene = Scene.load(path)
    if scene.gt is not None and scene.gt.flow is not None:
        r = flow_errors(scene, a.frames, a.device, settings, a.views, a.frames_max)
        print(
            f"| {r['scene']} | {r['frames_per_window']} | {r['windows']} | {r['median_epe_px']:.3f} | "
            f"{r['mean_epe_px']:.3f} | {r['median_flow_px']:.2f} | {r['median_relative_epe']:.3f} | "
            f"{r['median_gain']:.2f} | {r['seconds']:.1f} |"
            + (" fits on the poses' lines: {} of {}".format(*r["fits_on_lines"]) if r["fits_on_lines"][1] else "")
            + (
                f" EPE against the exact displacement from the window's start: {r['median_epe_start_px']:.3f} / "
                f"{r['mean_epe_start_px']:.3f}"
                if math.isfinite(r["median_epe_start_px"])
                else ""
            )
        )
    else:
        r = contrast_gains(scene, a.device, settings, Config.from_dict(cfg).train.window, a.views)
        print(
            f"| {r['scene']} | {r['windows']} (+{r['invalid']} too few events) | median gain {r['median_gain']:.2f} | "
            f"min {r['min_gain']:.2f} | share > 1.5: {r['fraction_gain_above_1.5']:.2f} | {r['seconds']:.1f} s | "
            + (
                f"{r['anchors']} anchor{'' if r['anchors'] == 1 else 's'} of {r['anchor_s']:.3g} s |"
                if r["anchors"]
                else "windows fitted alone |"
            )
        )
        if r["anchor_note"]:
            print(f"  note: {r['anchor_note']}")
    if a.refits and scene.gt is not None and scene.gt.flow is not None:
        r["refits"] = refit_report(scene, a.frames, a.device, settings, a.views, a.frames_max)
        for q in r["refits"]:
            print(
                f"  window {q['window']}, {q['frames']} frames: gain {q['gain_anchors']:.4f} on the anchors' motion, "
                f"{q['gain_own']:.4f} refitted{'' if q['refitted'] else ' (not taken)'}; "
                f"EPE {q['epe_anchors_px']:.3f} px -> {q['epe_own_px']:.3f} px"
            )
        if not r["refits"]:
            print("  no window below gain 1 on the anchors' motion")
    elif a.refits:
        print(f"  --refits: {path} has no ground-truth flow to score the refits against; skipped", file=sys.stderr)
    if stage_times is not None:
        r["stage_seconds"] = dict(stage_times)
        for key, sec in sorted(stage_times.items(), key=lambda kv: -kv[1]):
            print(f"  {sec:7.2f} s  {key}")
        stage_times.clear()
    sys.stdout.flush()
    return r


if __name__ == "__main__":
    from fastev.errors import run_reporting_errors

    sys.exit(run_reporting_errors("validate_prior.py", main))
