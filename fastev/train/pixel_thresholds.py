"""What a run learned of the sensor's per-pixel contrast thresholds (``train.event.pixel_thresholds``).

The trainer learns a log offset per pixel and polarity around the sensor's C, centred to mean 0
over the pixel-polarities seen; one that never had a window with net polarity of its sign keeps 0.
A simulated scene carries the thresholds its events were made with (``sensor_thresholds.npz``: ``threshold_pos`` and
``threshold_neg``, [H, W] float32 log-intensity units), so the learned map can be judged.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..scene.sensor_thresholds import THRESHOLDS_FILE, read_sensor_thresholds

__all__ = [
    "THRESHOLDS_FILE",
    "read_sensor_thresholds",
    "threshold_summary",
    "save_threshold_image",
    "report_learned_thresholds",
]


def threshold_summary(
    offsets: np.ndarray,  # [2, H, W] learned log offsets (C+, C-)
    seen: np.ndarray,  # [2, H, W] bool: pixel-polarities the training's events spoke for
    C: float,
    truth: np.ndarray | None = None,  # [2, H, W] true thresholds, or None
) -> dict:
    """Figures of the learned map: the share of pixel-polarities it learned (``seen_fraction``), the
    spread of the learned thresholds, and, with ``truth``, how well they match it there: the
    correlation of log thresholds and the RMS log error of one global C against the learned C(u)."""
    seen = seen.astype(bool)
    out = {"seen_fraction": float(seen.mean()), "C": float(C)}
    if not seen.any():
        return out
    learned = C * np.exp(offsets[seen])
    out["learned_p10_p50_p90"] = [float(v) for v in np.percentile(learned, [10, 50, 90])]
    if truth is not None:
        t, g = np.log(truth[seen]), np.log(learned)
        out["true_p10_p50_p90"] = [float(v) for v in np.percentile(truth[seen], [10, 50, 90])]
        out["log_correlation"] = float(np.corrcoef(g, t)[0, 1]) if g.std() > 0 and t.std() > 0 else 0.0
        out["rms_log_error_global"] = float(np.sqrt(np.mean((t - np.log(C)) ** 2)))
        out["rms_log_error_learned"] = float(np.sqrt(np.mean((t - g) ** 2)))
    return out


def _colour(log_ratio: np.ndarray, span: float) -> np.ndarray:
    """[H, W] log(C(u) / C) -> uint8 BGR: blue below C, red above, white at C (saturating at +-span)."""
    n = np.clip(log_ratio / span, -1, 1)
    img = np.ones(log_ratio.shape + (3,), np.float32)
    img[..., 0] -= np.clip(n, 0, 1)  # above C: less blue and green -> red
    img[..., 1] -= np.abs(n)
    img[..., 2] -= np.clip(-n, 0, 1)  # below C: less red and green -> blue
    return (img * 255 + 0.5).astype(np.uint8)


def save_threshold_image(
    path: str | Path,
    offsets: np.ndarray,  # [2, H, W] learned log offsets
    seen: np.ndarray,  # [2, H, W] bool: the pixel-polarities learned
    C: float,
    truth: np.ndarray | None = None,  # [2, H, W] true thresholds
    span: float = 0.7,
) -> Path:
    """Learned C+ and C- as colour maps (and the true ones beside them, on the same pixels, when
    known), written atomically; sensors under 200 pixels wide are drawn at twice the size."""
    from ..plots import save_panel

    maps = [offsets[0], offsets[1]]
    labels = ["learned C+", "learned C-"]
    if truth is not None:
        maps += [np.where(seen[k], np.log(truth[k] / C), 0.0) for k in (0, 1)]
        labels += ["true C+", "true C-"]
    scale = 2 if offsets.shape[2] < 200 else 1
    tiles = [np.repeat(np.repeat(_colour(m, span), scale, 0), scale, 1) for m in maps]
    return save_panel(Path(path), tiles, labels)


def report_learned_thresholds(model, image_path: str | Path, truth: np.ndarray | None = None) -> dict:
    """The learned per-pixel thresholds' figures of ``model`` (a ``fastev.model.Model`` with
    ``pixel_log_c``; against ``truth`` [2, H, W] where known: :func:`threshold_summary`) and their image
    at ``image_path`` (:func:`save_threshold_image`)."""
    import torch

    offsets = model.pixel_log_c.detach().cpu().double().numpy()
    C = float(torch.exp(model.log_c.detach()))
    seen = model.pixel_seen.cpu().numpy()
    save_threshold_image(image_path, offsets, seen, C, truth)
    return threshold_summary(offsets, seen, C, truth)
