"""fastev's own scene folder (``scene.yaml`` + npz files; see docs/SCENE_FORMAT.md) as a convert input.

Reading keeps everything the folder holds (events, camera, trajectory, ground truth, metadata), so
convert can re-export a scene (e.g. to EventNeRF) or add poses and intrinsics to it.
"""

from __future__ import annotations

from pathlib import Path

from ..scene import Scene
from .base import ReadOptions, Recording

__all__ = ["NAME", "detect", "read", "write"]

NAME = "fastev"


def detect(path: Path) -> bool:
    return path.is_dir() and (path / "scene.yaml").is_file()


def read(path: Path, opts: ReadOptions) -> Recording:
    scene = Scene.load(path)
    m = scene.meta
    extra = dict(m.extra)
    return Recording(
        events=scene.events,
        camera=scene.camera,
        trajectory=scene.trajectory,
        gt=scene.gt,
        time_origin_s=float(extra.pop("time_origin_s", 0.0)),
        contrast_threshold=m.contrast_threshold,
        color=m.color,
        name=m.name,
        aabb=m.aabb,
        extra=extra,
    )


def write(scene: Scene, dst: str | Path, *, overwrite: bool = False) -> dict:
    """Save ``scene`` as a fastev scene folder (``Scene.save``: atomic)."""
    scene.save(dst, overwrite=overwrite)
    return {"path": str(dst), "events": len(scene.events)}
