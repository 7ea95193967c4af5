"""Load a trained run and evaluate it against the scene's ground-truth views."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from ..config import Config, stage_settings
from ..errors import InputError
from ..io_utils import write_json
from ..model import Model, build_model, resolve_device
from ..plots import depth_to_color, save_panel, to_uint8
from ..progress_bars import progress_bar
from ..rendering import render_image
from ..scene import Scene
from ..settings.stages import EvalSettings
from ..train.checkpoint import latest_checkpoint, load_checkpoint, load_model_state
from ..train.run_folder import check_output_folder, read_run_settings
from .protocol import depth_errors, evaluate_images

__all__ = ["load_run", "evaluate_run", "render_views", "reference_views"]


def load_run(
    run_dir: str | Path, device: str = "auto", checkpoint: str | Path | None = None
) -> tuple[Scene, Config, Model, int]:
    """(scene, typed settings, model with the newest checkpoint's weights, its step). The run's config.yaml
    gets every stage's checks; a checkpoint that is damaged, holds non-finite weights or does not fit
    the model the config builds is an InputError naming it."""
    run_dir = Path(run_dir)
    scene_path, cfg = read_run_settings(run_dir)
    ck = Path(checkpoint) if checkpoint else latest_checkpoint(run_dir)
    if ck is None:
        raise InputError(run_dir / "checkpoints", "step_*.pt", "at least one checkpoint")
    dev = resolve_device(device)
    state = load_checkpoint(ck, map_location=dev)
    scene = Scene.load(scene_path)
    model = build_model(scene, cfg, dev)
    load_model_state(model, state, ck, cfg.to_dict())
    model.eval()
    return scene, cfg, model, int(state["step"])


def render_views(
    model: Model,
    scene: Scene,
    poses: np.ndarray,  # [V, 4, 4] camera-to-world
    chunk: int,
    progress: bool = True,
    desc: str = "render",
) -> dict[str, np.ndarray]:
    """Render views: color [V, H, W, C], depth [V, H, W] metres, opacity [V, H, W]. ``progress``: a bar
    (``desc`` names the stage) on stderr."""
    dev = next(model.parameters()).device
    dirs = torch.from_numpy(scene.camera.pixel_directions()).to(dev)
    out: dict[str, list[np.ndarray]] = {"color": [], "depth": [], "opacity": []}
    with progress_bar(len(poses), desc, "view", progress) as bar:
        for c2w in poses:
            r = render_image(model.renderer, dirs, torch.from_numpy(np.asarray(c2w)).float().to(dev), chunk)
            for k in out:
                out[k].append(r[k].cpu().numpy())
            bar.update()
    return {k: np.stack(v) for k, v in out.items()}


def check_finite_renders(r: dict[str, np.ndarray], run_dir: str | Path) -> None:
    """An InputError naming the run when a render holds NaN or inf (nothing of it is written then)."""
    for k in ("color", "depth", "opacity"):
        bad = ~np.isfinite(r[k])
        if bad.any():
            view = int(np.argwhere(bad)[0][0])
            raise InputError(
                run_dir,
                "checkpoint",
                "weights whose renders are finite",
                f"{int(bad.sum())} NaN / inf values of {k} (first in view {view})",
            )


def reference_views(
    intensity: np.ndarray,  # [V, H, W] or [V, H, W, 3] ground-truth display values
    shape: tuple[int, ...],  # the renders' shape: [V, H, W] (mono) or [V, H, W, 3] (colour)
    where: str | Path,
) -> np.ndarray:
    """The ground-truth views shaped like the renders: grey views of a colour scene (readers keep an image
    whose channels are equal as one channel) in all three channels; an InputError naming ``where`` if
    they cannot be."""
    if intensity.ndim == 3 and len(shape) == 4 and intensity.shape == tuple(shape[:3]):
        return np.repeat(intensity[..., None], shape[3], axis=-1)
    if intensity.shape != tuple(shape):
        hint = (
            " (colour ground truth of a mono scene: for a colour event camera convert the recording with "
            "--color bayer_rggb)"
            if intensity.ndim == 4 and len(shape) == 3
            else ""
        )
        raise InputError(
            where, "intensity", f"views shaped like the renders {tuple(shape)}{hint}", str(intensity.shape)
        )
    return intensity


def evaluate_run(
    run_dir: str | Path,
    eval_cfg: EvalSettings | dict,
    out_dir: str | Path | None = None,
    device: str = "auto",
    progress: bool = True,
) -> dict:
    """Render the scene's ground-truth views, compute the metrics, write metrics.json and panels.
    ``eval_cfg``: the ``eval`` settings (or their mapping, checked first)."""
    eval_cfg = stage_settings(EvalSettings, eval_cfg, "eval")
    out_dir = check_output_folder(Path(out_dir) if out_dir else Path(run_dir) / "eval", "--out")
    scene, cfg, model, step = load_run(run_dir, device)
    gt = scene.gt
    if gt is None or gt.intensity is None:
        raise InputError(
            scene.root,
            "gt.npz",
            "ground-truth intensity views to evaluate against "
            "(a simulated scene, or a dataset converted with its frames)",
        )
    V = len(gt) if eval_cfg.max_views is None else min(len(gt), eval_cfg.max_views)
    r = render_views(model, scene, gt.poses[:V], eval_cfg.chunk_rays, progress, desc="eval")
    check_finite_renders(r, run_dir)
    pred = r["color"][..., 0] if r["color"].shape[-1] == 1 else r["color"]
    ref = reference_views(gt.intensity[:V], pred.shape, scene.root / "gt.npz")
    metrics, mapped = evaluate_images(pred, ref, eval_cfg)
    if gt.depth is not None:
        metrics["depth"] = depth_errors(r["depth"], gt.depth[:V], None if gt.mask is None else gt.mask[:V])
    metrics.update({"step": step, "views": V, "arch": cfg.train.arch, "run": str(run_dir)})
    for i in range(V):
        mask = gt.mask[i] if gt.mask is not None else None
        err = np.abs(mapped["eventnerf"][i] - ref[i])
        err = err.mean(-1) if err.ndim == 3 else err
        tiles = [
            to_uint8(ref[i]),
            to_uint8(mapped["eventnerf"][i]),
            to_uint8(np.clip(err * 4, 0, 1)),
            depth_to_color(r["depth"][i], r["opacity"][i] > 0.5),
        ]
        labels = ["ground truth", "render (fitted)", "|error| x4", "depth"]
        if gt.depth is not None:
            tiles.append(depth_to_color(gt.depth[i], mask))
            labels.append("gt depth")
        save_panel(out_dir / f"view_{i:03d}.png", tiles, labels)
    write_json(out_dir / "metrics.json", metrics)
    return metrics
