"""Validation renders during training: a few views (the ground-truth views where the scene has them, else
frames of its trajectory) as panels of render, depth and, where known, the ground truth."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from ..rendering import render_image
from ..scene import Scene

__all__ = ["render_validation_views"]


@torch.no_grad()
def render_validation_views(
    model,
    scene: Scene,
    dirs_cam: torch.Tensor,  # [H, W, 3] unit camera-frame directions
    n_views: int,
    path_of: Callable[[int], Path],
) -> list[Path]:
    """Render ``n_views`` views of ``model`` (a ``fastev.model.Model``) spread over the scene's
    ground-truth views (else its trajectory) into ``path_of(k)`` for view k; the paths written."""
    from ..plots import depth_to_color, save_panel, to_uint8

    model.eval()
    gt = scene.gt
    if gt is not None and len(gt):
        idx = np.linspace(0, len(gt) - 1, n_views).round().astype(int)
        poses = [(gt.poses[i], gt.intensity[i] if gt.intensity is not None else None) for i in idx]
    else:
        tr = scene.trajectory
        idx = np.linspace(0, len(tr) - 1, n_views).round().astype(int)
        poses = [(tr.poses[i], None) for i in idx]
    paths = []
    for k, (c2w, ref) in enumerate(poses):
        r = render_image(model.renderer, dirs_cam, torch.from_numpy(c2w).float().to(dirs_cam.device))
        tiles = [
            to_uint8(r["color"].cpu().numpy()),
            depth_to_color(r["depth"].cpu().numpy(), r["opacity"].cpu().numpy() > 0.5),
        ]
        labels = ["render", "depth"]
        if ref is not None:
            tiles.insert(0, to_uint8(ref))
            labels.insert(0, "ground truth")
        paths.append(save_panel(path_of(k), tiles, labels))
    model.train()
    return paths
