"""Novel views along an orbit or a given trajectory: images, depth maps, a video, a mesh."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..config import stage_settings
from ..errors import InputError
from ..io_utils import atomic_path, write_text
from ..plots import depth_to_color, to_uint8
from ..scene.trajectory import look_at
from ..settings.stages import RenderSettings
from ..train.run_folder import check_output_folder
from ..video import VIDEO_EXTRA, require_video, video_available, write_video
from .run import check_finite_renders, load_run, render_views

__all__ = ["orbit_poses", "render_run", "video_wanted"]


def orbit_poses(n: int, radius: float, elevation_deg: float, centre=(0.0, 0.0, 0.0)) -> np.ndarray:
    """[n, 4, 4] camera-to-world poses on a circle about the z axis, looking at ``centre``."""
    el = np.deg2rad(elevation_deg)
    out = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        eye = np.array(centre) + radius * np.array([np.cos(a) * np.cos(el), np.sin(a) * np.cos(el), np.sin(el)])
        out.append(look_at(eye, np.array(centre)))
    return np.stack(out)


def video_wanted(cfg: RenderSettings) -> bool:
    """``render.video``: true (an error up front without the ``video`` extra), false, or auto (a video
    where the extra is installed; a note beside the frames where not)."""
    if cfg.video is True:
        require_video("render.video: true")
        return True
    return cfg.video == "auto" and video_available()


def render_run(
    run_dir: str | Path,
    cfg: RenderSettings | dict,
    out_dir: str | Path | None = None,
    poses_file: str | Path | None = None,
    device: str = "auto",
    progress: bool = True,
) -> dict:
    """Render novel views of a run into ``out_dir`` (default RUN/render); returns what it wrote. ``cfg``: the
    ``render`` settings (or their mapping, checked first)."""
    cfg = stage_settings(RenderSettings, cfg, "render")
    video = video_wanted(cfg)
    out_dir = check_output_folder(Path(out_dir) if out_dir else Path(run_dir) / "render", "--out")
    scene, _, model, step = load_run(run_dir, device)
    if cfg.trajectory == "file" or poses_file:
        if not poses_file:
            raise InputError("config", "render.trajectory", "a --poses FILE with trajectory 'file'")
        from ..scene.formats import read_poses

        poses = read_poses(Path(poses_file)).poses
    else:
        centres = scene.trajectory.centres
        a = np.asarray(scene.meta.aabb)
        centre = (a[:3] + a[3:]) / 2
        radius = cfg.radius or float(np.linalg.norm(centres - centre, axis=1).mean())
        poses = orbit_poses(cfg.views, radius, cfg.elevation_deg, centre)
    r = render_views(model, scene, poses, cfg.chunk_rays, progress)
    check_finite_renders(r, run_dir)
    written = {"images": [], "depth": [], "video": None, "mesh": None, "step": step}
    frames = []
    for i in range(len(poses)):
        img = to_uint8(r["color"][i])
        frames.append(img)
        p = out_dir / f"frame_{i:04d}.png"
        with atomic_path(p) as tmp:
            cv2.imwrite(str(tmp), img)
        written["images"].append(str(p))
        if cfg.depth:
            p = out_dir / f"depth_{i:04d}.png"
            with atomic_path(p) as tmp:
                cv2.imwrite(str(tmp), depth_to_color(r["depth"][i], r["opacity"][i] > 0.5))
            written["depth"].append(str(p))
    if video:
        written["video"] = str(write_video(out_dir / "orbit.mp4", frames, int(cfg.fps)))
    elif cfg.video == "auto":
        write_text(out_dir / "orbit.txt", f"No orbit.mp4: writing videos needs {VIDEO_EXTRA}; the frames are PNGs\n")
    if cfg.mesh:
        written["mesh"] = _write_mesh(model, scene, out_dir / "mesh.obj", cfg.mesh_resolution, cfg.mesh_threshold)
    return written


def _write_mesh(model, scene, path: Path, res: int, threshold: float) -> str:
    import torch

    try:
        from skimage.measure import marching_cubes
    except ImportError as e:
        raise InputError("config", "render.mesh", "scikit-image installed for marching cubes", str(e)) from None
    a = np.asarray(scene.meta.aabb, dtype=np.float32)
    axes = [np.linspace(a[i], a[i + 3], res, dtype=np.float32) for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    dev = next(model.parameters()).device
    with torch.no_grad():
        sig = (
            torch.cat(
                [
                    model.field.density(torch.from_numpy(pts[i : i + 65536]).to(dev)).cpu()
                    for i in range(0, len(pts), 65536)
                ]
            )
            .numpy()
            .reshape(res, res, res)
        )
    if sig.max() < threshold:
        raise InputError(
            "config",
            "render.mesh_threshold",
            f"a density level the field reaches (max {sig.max():.3g})",
            str(threshold),
        )
    verts, faces, _, _ = marching_cubes(sig, threshold, spacing=tuple((a[3:] - a[:3]) / (res - 1)))
    verts += a[:3]
    lines = [f"v {v[0]:.5f} {v[1]:.5f} {v[2]:.5f}" for v in verts] + [
        f"f {f[0] + 1} {f[1] + 1} {f[2] + 1}" for f in faces
    ]
    write_text(path, "\n".join(lines) + "\n")
    return str(path)
