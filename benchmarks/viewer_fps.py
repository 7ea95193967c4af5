"""The viewer's frame rate: a trained run rendered as the viewer renders it (fastev.viewer.views), at the
sizes it uses while the camera moves and when it is still, along an orbit of the scene.

    python benchmarks/viewer_fps.py RUN [--sides 96,346] [--frames 30] [--device auto]

Prints frames per second per mode and size (median over the frames, after two warm-up frames); the
web page's transport (a JPEG over a websocket) comes on top.
"""

from __future__ import annotations

import argparse
import statistics
import sys

import numpy as np

from fastev.evaluation.novel import orbit_poses
from fastev.evaluation.run import load_run
from fastev.viewer.views import MODES, display_fit, render_mode, view_camera


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("run")
    p.add_argument("--sides", default="96,346")
    p.add_argument("--frames", type=int, default=30)
    p.add_argument("--device", default="auto")
    a = p.parse_args(argv)
    scene, _, model, step = load_run(a.run, a.device)
    cam = scene.camera
    fov_y, aspect = float(2 * np.arctan(0.5 * cam.height / cam.fy)), cam.width / cam.height
    centres = scene.trajectory.centres
    box = np.asarray(scene.meta.aabb)
    centre = (box[:3] + box[3:]) / 2
    poses = orbit_poses(a.frames + 2, float(np.linalg.norm(centres - centre, axis=1).mean()), 20.0, centre)
    fit = display_fit(model, scene)
    print(f"run {a.run} step {step}, device {next(model.parameters()).device}")
    print("| mode | view (px) | frames/s | ms per frame |\n|---|---|---|---|")
    for side in (int(s) for s in a.sides.split(",")):
        camera = view_camera(fov_y, aspect, side)
        for mode in MODES:
            secs = [render_mode(model, camera, P, mode, fit).seconds for P in poses]
            ms = 1000 * statistics.median(secs[2:])
            print(f"| {mode} | {camera.width} x {camera.height} | {1000 / ms:.1f} | {ms:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
