"""EventNeRF's scene sphere: the sphere its MLP lives in, and where a ray leaves it.

EventNeRF (like NeRF++, whose code it builds on) expects a scene normalised so that every camera lies
inside the unit sphere, and renders each ray from just in front of its camera to where it leaves that
sphere. A fastev scene keeps its own units (metres, cameras often outside the object's unit sphere),
so the MLP baseline takes the sphere that normalisation would map to the unit sphere: NeRF++'s
``normalize_cam_dict`` centres it on the mean camera centre with 1.1 x the farthest camera's distance
as its radius; fastev also keeps the scene box inside it, for camera paths that do not surround the
object. ``train.mlp.sphere`` gives one explicitly instead ([0, 0, 0, 1] for a scene already in
EventNeRF's frame).
"""

from __future__ import annotations

import numpy as np
import torch

from .errors import InputError

__all__ = ["scene_sphere", "sphere_exit", "SPHERE_MARGIN"]

SPHERE_MARGIN = 1.1  # NeRF++'s normalize_cam_dict: radius = 1.1 x the farthest camera from the centre


def scene_sphere(
    aabb,  # (xmin, ymin, zmin, xmax, ymax, zmax) metres, the scene box
    centres: np.ndarray,  # [F, 3] camera centres, metres
    setting=None,  # train.mlp.sphere: None, or [cx, cy, cz, radius] metres
    where: str = "config",
) -> tuple[tuple[float, float, float], float]:
    """The scene's sphere: (centre (x, y, z) metres, radius metres).

    ``setting`` None: centred on the mean camera centre, radius 1.1 x the farthest camera centre or
    box corner from it. A given sphere must hold every camera centre (EventNeRF's rays start at the
    camera and end where they leave the sphere); an InputError naming ``train.mlp.sphere`` otherwise.
    """
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    if setting is None:
        a = np.asarray(aabb, dtype=np.float64).reshape(2, 3)
        corners = np.array([[a[i, 0], a[j, 1], a[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
        mid = c.mean(axis=0)
        reach = max(float(np.linalg.norm(c - mid, axis=1).max()), float(np.linalg.norm(corners - mid, axis=1).max()))
        return (float(mid[0]), float(mid[1]), float(mid[2])), SPHERE_MARGIN * reach
    ok = (
        isinstance(setting, (list, tuple))
        and len(setting) == 4
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) for v in setting)
        and setting[3] > 0
    )
    if not ok:
        raise InputError(
            where,
            "train.mlp.sphere",
            "null (from the cameras) or [cx, cy, cz, radius] in metres, radius > 0",
            repr(setting),
        )
    mid, radius = np.asarray(setting[:3], dtype=np.float64), float(setting[3])
    dist = np.linalg.norm(c - mid, axis=1)
    if dist.size and float(dist.max()) >= radius:
        i = int(dist.argmax())
        raise InputError(
            where,
            "train.mlp.sphere",
            "a sphere holding every camera centre (EventNeRF's rays start at the camera and end where they leave it)",
            f"{list(setting)}: camera {i} is {float(dist[i]):.4g} m from its centre",
        )
    return (float(mid[0]), float(mid[1]), float(mid[2])), radius


def sphere_exit(
    rays_o: torch.Tensor,  # [R, 3] origins, metres
    rays_d: torch.Tensor,  # [R, 3] unit directions
    centre: torch.Tensor,  # [3] the sphere's centre, metres
    radius: float,
) -> torch.Tensor:  # [R] metres along the ray
    """Distance along each ray to where it leaves the sphere (EventNeRF's ``intersect_sphere`` for unit
    directions). A ray that misses it (a camera outside it) gets its closest approach, which the renderer
    clamps to its near bound: such a ray renders the background."""
    oc = rays_o - centre
    b = (oc * rays_d).sum(-1)
    disc = b * b - ((oc * oc).sum(-1) - radius * radius)
    return -b + torch.sqrt(disc.clamp(min=0.0))
