#!/usr/bin/env python3
"""The motion prior on real events, scored against the true flow of a rotating camera.

    python benchmarks/ecd_rotation_prior.py ECD_FOLDER [--frames 2,5,10,18] [--device cpu] [--out rows.json]
        [KEY=VALUE ...]

ECD_FOLDER is an Event Camera Dataset recording of a camera that rotates (events.txt, calib.txt,
groundtruth.txt; e.g. real/ecd_shapes_rotation of the test recordings, FASTEV_TEST_DATA). It is
converted into a temporary scene, and fastev's motion prior is computed for every window of
``--frames`` pose frames (sliding one frame at a time) whose ends lie within the events, with the
poses (priors.epipolar=auto: grid_flow's nodes move along the lines the poses allow) and without
(none). KEY=VALUE entries override the config (``priors.anchor_frames=0`` fits each window on its
own events). The default lengths suit the shapes_rotation slice: its poses come at 200 Hz and 19
of them lie within the 98.6 ms of events, so 18 frames (90 ms) is the longest window; one frame
(5 ms, about 1,000 events and half a pixel of motion) is below the poses' own noise.

The true flow of a camera that only rotates follows from the poses' rotations and the intrinsics
alone (``fastev.priors.validation.rotation_displacement``: each pixel undistorted, its ray turned,
projected and distorted again). Each window is scored as tools/validate_prior.py scores simulated
scenes (``fastev.priors.validation``): the mean endpoint error over the window's event pixels, then
the median over windows, the median relative EPE (EPE / true displacement) and the contrast gain the
prior reports (IWE variance after / before, median over windows).

A hand-held "rotation" is not a perfect one, and motion capture is not exact. As checks of the
true flow the script also reports the poses' angular velocity against the IMU's
(imu_angular_velocity.txt: one sample, rad/s, camera axes), how far the poses' orientation departs
from its smooth path (a quadratic in time, ``smooth_trajectory``; in pixels), the EPE against the
rotation of that smooth path (where the prior agrees with it better than with the recorded poses,
the poses' noise limits the benchmark) and the prior's flow scale against it (its flow projected on
the true one: above 1, the events moved farther than the rotation says), and the camera centre's
travel: the parallax it adds, which the rotation's flow leaves out, is fx x travel / the poster's
distance, and the flow scale it gives a poster 1 m away. With priors.epipolar=auto the prior's
lines come from the same poses, so its rows against them are not independent of the truth. Prints
a Markdown table; ``--out`` writes JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from fastev.config import load_config
from fastev.priors.epipolar import scene_motion
from fastev.priors.prior import compute_motion_prior, settings_from_config
from fastev.priors.validation import (
    error_summary,
    rotation_displacement,
    scored_pixels,
    window_displacement,
    window_errors,
)
from fastev.priors.windows import Windows
from fastev.scene import Scene
from fastev.scene.convert import convert
from fastev.scene.trajectory import Trajectory, quaternion_to_rotation, rotation_to_quaternion
from fastev.scene.travel import camera_travel

IMU_FILE = "imu_angular_velocity.txt"
SMOOTH_DEGREE = 2  # a hand's turn over a tenth of a second is smooth; what a quadratic leaves is mostly pose noise


def rotation_vector(R: np.ndarray) -> np.ndarray:
    """[..., 3, 3] rotations -> [..., 3] axis x angle (radians)."""
    q = rotation_to_quaternion(R)
    s = np.linalg.norm(q[..., :3], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., 3:])
    return np.where(s > 1e-12, q[..., :3] / np.maximum(s, 1e-300) * angle, 2.0 * q[..., :3])


def event_frames(scene: Scene) -> np.ndarray:
    """[K] indices of the pose frames within the events' span (a window between two has events throughout)."""
    t = scene.trajectory.timestamps
    return np.flatnonzero((t >= scene.events.t_start) & (t <= scene.events.t_end))


def sliding_windows(frame_times: np.ndarray, frames: np.ndarray, length: int) -> Windows:
    """Every window of ``length`` frames between the ``frames`` [K] (consecutive indices), one frame apart."""
    start = frames[0] + np.arange(len(frames) - length, dtype=np.int64)
    return Windows(start, start + length, frame_times[start], frame_times[start + length], int(length), 0)


def smooth_trajectory(trajectory: Trajectory, degree: int = SMOOTH_DEGREE) -> Trajectory:
    """The trajectory's smooth path: its rotation vectors (about the middle pose) and centres, each a
    polynomial of ``degree`` in time fitted to every pose (least squares)."""
    t, P = trajectory.timestamps, trajectory.poses
    mid = len(t) // 2
    s = t - t[mid]
    poly = np.polynomial.polynomial
    rv = poly.polyval(
        s, poly.polyfit(s, rotation_vector(np.einsum("ji,njk->nik", P[mid, :3, :3], P[:, :3, :3])), degree)
    ).T
    angle = np.linalg.norm(rv, axis=1, keepdims=True)
    q = np.concatenate([np.sin(angle / 2) * rv / np.maximum(angle, 1e-300), np.cos(angle / 2)], axis=1)
    out = P.copy()
    out[:, :3, :3] = P[mid, :3, :3] @ quaternion_to_rotation(q)
    out[:, :3, 3] = poly.polyval(s, poly.polyfit(s, P[:, :3, 3], degree)).T
    return Trajectory(t, out, source=f"{trajectory.source} (smoothed)")


def pose_rotation_facts(trajectory: Trajectory, smooth: Trajectory, frames: np.ndarray, focal_px: float) -> dict:
    """The poses' mean angular velocity over ``frames`` (rad/s, axes of the first frame's camera), and
    their orientation's departure from the smooth path (RMS angle, radians and pixels at ``focal_px``)."""
    t, R = trajectory.timestamps[frames], trajectory.poses[frames, :3, :3]
    omega = rotation_vector(R[0].T @ R[-1]) / (t[-1] - t[0])
    off = rotation_vector(np.einsum("nji,njk->nik", smooth.poses[:, :3, :3], trajectory.poses[:, :3, :3]))
    wobble = float(np.sqrt(np.mean(np.sum(off**2, axis=1))))
    return {
        "omega_rad_s": omega.tolist(),
        "omega_norm_rad_s": float(np.linalg.norm(omega)),
        "wobble_rad": wobble,
        "wobble_px": wobble * focal_px,
    }


def parallax_scale(scene: Scene, smooth: Trajectory, frames: np.ndarray, distance_m: float = 1.0) -> float:
    """How much farther the smooth path's full motion moves a plane ``distance_m`` ahead than its rotation
    alone, over ``frames`` (first to last): the flow scale (sum of f . r / sum of r . r over every pixel)."""
    cam, (c2w_0, c2w_1) = scene.camera, smooth.poses[[frames[0], frames[-1]]]
    rot = rotation_displacement(cam, c2w_0, c2w_1)
    full = window_displacement(cam, np.full((cam.height, cam.width), distance_m), c2w_0, c2w_0, c2w_1)
    return float(np.sum(full * rot) / np.sum(rot * rot))


def imu_facts(folder: Path, omega_poses: np.ndarray) -> dict | None:
    """The IMU's angular velocity (rad/s) against the poses' ``omega_poses`` [3]: norms and the angle between."""
    path = folder / IMU_FILE
    if not path.is_file():
        return None
    imu = np.loadtxt(path, dtype=np.float64).ravel()[:3]
    cos = float(imu @ omega_poses / (np.linalg.norm(imu) * np.linalg.norm(omega_poses)))
    return {
        "omega_rad_s": imu.tolist(),
        "omega_norm_rad_s": float(np.linalg.norm(imu)),
        "angle_to_poses_deg": float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))),
    }


def truths(scene: Scene, smooth: Trajectory, windows: Windows) -> dict:
    """The true displacements [H, W, 2] px of each window, by name: "poses", the rotation of the recorded
    poses (the benchmark's truth); "smooth", the rotation of their smooth path (``smooth_trajectory``).
    Each a function of the window's index."""
    cam = scene.camera
    ends = np.concatenate([windows.t0, windows.t1])
    raw = scene.trajectory.interpolate(ends).reshape(2, len(windows), 4, 4)
    fit = smooth.interpolate(ends).reshape(2, len(windows), 4, 4)
    return {
        "poses": lambda i: rotation_displacement(cam, raw[0, i], raw[1, i]),
        "smooth": lambda i: rotation_displacement(cam, fit[0, i], fit[1, i]),
    }


def _scored(prior, displacement):
    """``window_errors``' truth of one displacement function: (ref, event pixels where it is defined) or None."""

    def truth(i: int):
        ref = displacement(i)
        m = scored_pixels(prior.density[i], np.isfinite(ref).all(axis=-1))
        return None if m is None else (ref, m)

    return truth


def flow_scale(prior, displacement) -> float:
    """The median over the scored windows of the prior's flow projected on the true one, relative to it
    (sum of f . r / sum of r . r over the window's event pixels): above 1, the events moved farther
    than the truth says (a faster turn, or the parallax of the camera's travel)."""
    truth, scales = _scored(prior, displacement), []
    for i in np.flatnonzero(prior.valid):
        t = truth(int(i))
        if t is not None:
            ref, m = t
            f = prior.flow[i].astype(np.float64)[m]
            scales.append(float(np.sum(f * ref[m]) / np.sum(ref[m] ** 2)))
    return float(np.median(scales)) if scales else float("nan")


def score(prior, truth: dict) -> dict:
    """The prior's error summary and flow scale against each of ``truths`` (keys prefixed by its name), on
    each window's event pixels where the truth is defined, and its median contrast gain."""
    out = {}
    for name, displacement in truth.items():
        out.update(
            {
                f"{name}_{k}": v
                for k, v in error_summary(*window_errors(prior, _scored(prior, displacement))[:2]).items()
            }
        )
        out[f"{name}_flow_scale"] = flow_scale(prior, displacement)
    gains = prior.gain[prior.valid]
    return {
        **out,
        "median_gain": float(np.median(gains)) if gains.size else float("nan"),
        "valid": int(prior.valid.sum()),
        "fits_on_lines": list(prior.fits_on_lines),
        "anchors": int(prior.anchors[0]),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("src", type=Path, help="an Event Camera Dataset folder of a rotating camera")
    ap.add_argument("--frames", default="2,5,10,18", help="window lengths in pose frames, comma-separated")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--out", type=Path, help="write the figures as JSON here")
    a, overrides = ap.parse_known_args(argv)  # trailing KEY=VALUE config overrides
    bad = [o for o in overrides if "=" not in o or o.startswith("-")]
    if bad:
        ap.error(f"unrecognized arguments: {' '.join(bad)}")
    lengths = [int(v) for v in a.frames.split(",") if v.strip()]
    settings = dict(load_config([], overrides)["priors"])
    with tempfile.TemporaryDirectory() as tmp:
        convert(a.src, Path(tmp) / "scene", progress=False)
        scene = Scene.load(Path(tmp) / "scene")
    tr, cam = scene.require_poses("scoring the prior against the poses' flow"), scene.camera
    frames = event_frames(scene)
    smooth = smooth_trajectory(tr)
    facts = {
        "events": len(scene.events),
        "duration_s": scene.events.duration,
        "poses": len(tr),
        "pose_rate_hz": (len(tr) - 1) / (tr.t_end - tr.t_start),
        "frames_within_events": [int(frames[0]), int(frames[-1])],
        "rotation": pose_rotation_facts(tr, smooth, frames, cam.fx),
        "centre_travel_m": camera_travel(tr, scene.meta.aabb).span_m,
    }
    facts["imu"] = imu_facts(a.src, np.asarray(facts["rotation"]["omega_rad_s"]))
    facts["travel_parallax_px_at_1m"] = cam.fx * facts["centre_travel_m"]
    facts["parallax_flow_scale_at_1m"] = parallax_scale(scene, smooth, frames)
    _print_facts(facts)

    rows = []
    print(
        "\n| window | epipolar | windows | median EPE px | relative EPE | true flow px | EPE px, smooth rotation "
        "| relative | flow scale vs smooth | median gain | s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for length in lengths:
        if not 1 <= length <= len(frames) - 1:
            print(f"  --frames {length}: the events span {len(frames) - 1} pose intervals; skipped", file=sys.stderr)
            continue
        w = sliding_windows(tr.timestamps, frames, length)
        truth = truths(scene, smooth, w)
        for mode in ("auto", "none"):
            t0 = time.perf_counter()
            prior = compute_motion_prior(
                scene.events,
                w,
                settings_from_config({**{**settings, "epipolar": mode}}),
                device=a.device,
                progress=False,
                motion=scene_motion(scene),
            )
            seconds = time.perf_counter() - t0
            r = {
                "frames": length,
                "window_ms": 1e3 * length / facts["pose_rate_hz"],
                "epipolar": mode,
                "windows_total": len(w),
                **score(prior, truth),
                "seconds": seconds,
            }
            rows.append(r)
            label = "poses" if prior.epipolar else "none"
            print(
                f"| {length} ({r['window_ms']:.0f} ms) | {label} | {r['poses_windows']} "
                f"| {r['poses_median_epe_px']:.2f} | {r['poses_median_relative_epe']:.2f} | "
                f"{r['poses_median_flow_px']:.2f} | {r['smooth_median_epe_px']:.2f} | "
                f"{r['smooth_median_relative_epe']:.2f} | {r['smooth_flow_scale']:.2f} | {r['median_gain']:.3f} | "
                f"{seconds:.0f} |",
                flush=True,
            )
    if a.out:
        a.out.write_text(
            json.dumps({"source": str(a.src), "settings_overrides": overrides, "facts": facts, "rows": rows}, indent=2)
        )
    return 0


def _print_facts(f: dict) -> None:
    r, imu = f["rotation"], f["imu"]
    print(
        f"{f['events']:,} events over {1e3 * f['duration_s']:.1f} ms; {f['poses']} poses at "
        f"{f['pose_rate_hz']:.0f} Hz, "
        f"frames {f['frames_within_events'][0]}-{f['frames_within_events'][1]} within the events"
    )
    print(
        f"rotation from the poses: {r['omega_norm_rad_s']:.3f} rad/s "
        f"({', '.join(f'{v:.3f}' for v in r['omega_rad_s'])})"
        f"; their orientation departs from its smooth path (degree {SMOOTH_DEGREE}) by {1e3 * r['wobble_rad']:.2f} "
        f"mrad RMS = {r['wobble_px']:.2f} px"
    )
    if imu:
        print(
            f"IMU: {imu['omega_norm_rad_s']:.3f} rad/s ({', '.join(f'{v:.3f}' for v in imu['omega_rad_s'])}), "
            f"{imu['angle_to_poses_deg']:.1f} degrees from the poses' axis"
        )
    print(
        f"camera centre travel {1e3 * f['centre_travel_m']:.1f} mm over the poses: a parallax of "
        f"{f['travel_parallax_px_at_1m']:.2f} px x (1 m / the poster's distance) that the rotation's flow leaves "
        f"out; with the poster 1 m away the flow over frames "
        f"{f['frames_within_events'][0]}-{f['frames_within_events'][1]} "
        f"is x{f['parallax_flow_scale_at_1m']:.3f} the rotation's"
    )


if __name__ == "__main__":
    from fastev.errors import run_reporting_errors

    sys.exit(run_reporting_errors("ecd_rotation_prior.py", main))
