"""Images people would rather look at: curves, depth maps, side-by-side panels (OpenCV only)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .io_utils import write_image

__all__ = ["plot_curves", "depth_to_color", "to_uint8", "save_panel"]

_COLORS = [(200, 80, 30), (40, 40, 220), (40, 160, 40), (160, 40, 160), (0, 140, 220), (120, 120, 120),
           (0, 0, 0), (140, 140, 0), (30, 90, 160)]   # BGR; nine series before a colour repeats


def to_uint8(img: np.ndarray) -> np.ndarray:
    """[H, W] or [H, W, C] floats in [0, 1] -> uint8 BGR (grey expanded to 3 channels)."""
    a = np.clip(np.nan_to_num(np.asarray(img, dtype=np.float32)), 0, 1)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    else:
        a = a[..., ::-1]
    return (a * 255 + 0.5).astype(np.uint8)


def depth_to_color(depth: np.ndarray, mask: np.ndarray | None = None, lo: float | None = None,
                   hi: float | None = None) -> np.ndarray:
    """[H, W] metres -> uint8 BGR colour map (turbo); pixels outside ``mask`` black."""
    d = np.nan_to_num(np.asarray(depth, dtype=np.float32))
    m = (d > 0) if mask is None else mask.astype(bool)
    if m.any():
        lo = float(np.percentile(d[m], 1)) if lo is None else lo
        hi = float(np.percentile(d[m], 99)) if hi is None else hi
    else:
        lo, hi = 0.0, 1.0
    n = np.clip((d - lo) / max(hi - lo, 1e-6), 0, 1)
    out = cv2.applyColorMap((n * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    out[~m] = 0
    return out


LABEL_BAND = 16   # px: height of the strip above a labelled panel's tiles that holds their labels


def save_panel(path: Path, tiles: list[np.ndarray], labels: list[str] | None = None) -> Path:
    """Tiles (uint8 BGR) side by side, 4 px apart, written atomically; with ``labels``, each tile's
    label in a black strip of ``LABEL_BAND`` px above it (never over the image)."""
    h = max(t.shape[0] for t in tiles)
    padded = [np.pad(t, ((0, h - t.shape[0]), (0, 4), (0, 0))) for t in tiles]
    panel = np.concatenate(padded, axis=1)
    if labels:
        band = np.zeros((LABEL_BAND, panel.shape[1], 3), np.uint8)
        x = 0
        for t, lab in zip(padded, labels):
            cv2.putText(band, lab, (x + 3, LABEL_BAND - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1,
                        cv2.LINE_AA)
            x += t.shape[1]
        panel = np.concatenate([band, panel], axis=0)
    write_image(path, panel)
    return Path(path)


def plot_curves(path: Path, series: dict[str, tuple[np.ndarray, np.ndarray]], title: str, xlabel: str,
                ylabel: str, log_y: bool = False, size: tuple[int, int] = (640, 400)) -> Path:
    """Line plot of named (x, y) series to a PNG (axes with min/max ticks, legend)."""
    W, H = size
    img = np.full((H, W, 3), 255, np.uint8)
    left, right, top, bottom = 60, 15, 30, 40
    xs = [np.asarray(x, float) for x, _ in series.values()]
    ys = [np.asarray(y, float) for _, y in series.values()]
    if log_y:
        ys = [np.log10(np.clip(y, 1e-12, None)) for y in ys]
    finite = [v[np.isfinite(v)] for v in ys]
    allx = np.concatenate([x for x in xs if len(x)]) if any(len(x) for x in xs) else np.array([0.0, 1.0])
    ally = np.concatenate([v for v in finite if len(v)]) if any(len(v) for v in finite) else np.array([0.0, 1.0])
    x0, x1 = float(allx.min()), float(allx.max()) or 1.0
    y0, y1 = float(ally.min()), float(ally.max())
    if y1 - y0 < 1e-12:
        y0, y1 = y0 - 0.5, y1 + 0.5
    if x1 - x0 < 1e-12:
        x1 = x0 + 1.0

    def px(x, y):
        return (int(left + (x - x0) / (x1 - x0) * (W - left - right)),
                int(H - bottom - (y - y0) / (y1 - y0) * (H - top - bottom)))

    cv2.rectangle(img, (left, top), (W - right, H - bottom), (0, 0, 0), 1)
    fmt = (lambda v: f"1e{v:.1f}") if log_y else (lambda v: f"{v:.3g}")
    for v, pos in ((y0, H - bottom), (y1, top + 8)):
        cv2.putText(img, fmt(v), (2, pos), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"{x0:.3g}", (left, H - bottom + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1)
    cv2.putText(img, f"{x1:.3g}", (W - right - 40, H - bottom + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1)
    cv2.putText(img, xlabel, (W // 2 - 30, H - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, ylabel, (2, top - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, title, (left + 80, top - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for k, ((name, _), x, y) in enumerate(zip(series.items(), xs, ys)):
        c = _COLORS[k % len(_COLORS)]
        ok = np.isfinite(y)
        pts = np.array([px(a, b) for a, b in zip(x[ok], y[ok])], np.int32)
        if len(pts) > 1:
            cv2.polylines(img, [pts], False, c, 1, cv2.LINE_AA)
        elif len(pts) == 1:
            cv2.circle(img, tuple(int(v) for v in pts[0]), 2, c, -1)
        cv2.putText(img, name, (left + 8, top + 16 + 14 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.4, c, 1, cv2.LINE_AA)
    write_image(path, img)
    return Path(path)
