"""Images people would rather look at: image panels and depth maps (OpenCV), line plots (matplotlib,
the optional extra ``plots``)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from .errors import MissingDependencyError
from .io_utils import atomic_path, write_image

__all__ = ["plot_curves", "plots_available", "depth_to_color", "to_uint8", "save_panel", "PLOTS_EXTRA"]

PLOTS_EXTRA = "pip install 'fastev[plots]' (matplotlib)"

_COLORS = [
    (200, 80, 30),
    (40, 40, 220),
    (40, 160, 40),
    (160, 40, 160),
    (0, 140, 220),
    (120, 120, 120),
    (0, 0, 0),
    (140, 140, 0),
    (30, 90, 160),
]  # BGR; nine series before a colour repeats


def to_uint8(img: np.ndarray) -> np.ndarray:
    """An image of floats as OpenCV writes it.

    Args:
        img: [H, W] or [H, W, C] floats in [0, 1], RGB (C = 3) or grey (C = 1); NaN as 0, others clipped.

    Returns:
        [H, W, 3] uint8 BGR (grey expanded to 3 channels).
    """
    a = np.clip(np.nan_to_num(np.asarray(img, dtype=np.float32)), 0, 1)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    else:
        a = a[..., ::-1]
    return (a * 255 + 0.5).astype(np.uint8)


def depth_to_color(
    depth: np.ndarray, mask: np.ndarray | None = None, lo: float | None = None, hi: float | None = None
) -> np.ndarray:
    """A depth map as a colour image (turbo colour map); pixels outside ``mask`` black.

    Args:
        depth: [H, W] metres.
        mask: [H, W] bool pixels to colour; None: those with depth > 0.
        lo: the depth (metres) at the colour map's low end; None: the 1st percentile inside the mask.
        hi: the depth at its high end; None: the 99th percentile inside the mask.

    Returns:
        [H, W, 3] uint8 BGR.
    """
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


LABEL_BAND = 16  # px: height of the strip above a labelled panel's tiles that holds their labels


def save_panel(path: Path, tiles: list[np.ndarray], labels: list[str] | None = None) -> Path:
    """Tiles side by side, 4 px apart, written atomically; with ``labels``, each tile's label in a black
    strip of ``LABEL_BAND`` px above it (never over the image).

    Args:
        path: the image file to write (PNG, JPEG: by its suffix).
        tiles: [H_i, W_i, 3] uint8 BGR images (shorter ones padded below with black).
        labels: one label per tile; None: no labels.

    Returns:
        ``path``, as a Path.
    """
    h = max(t.shape[0] for t in tiles)
    padded = [np.pad(t, ((0, h - t.shape[0]), (0, 4), (0, 0))) for t in tiles]
    panel = np.concatenate(padded, axis=1)
    if labels:
        band = np.zeros((LABEL_BAND, panel.shape[1], 3), np.uint8)
        x = 0
        for t, lab in zip(padded, labels):
            cv2.putText(
                band, lab, (x + 3, LABEL_BAND - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (255, 255, 255), 1, cv2.LINE_AA
            )
            x += t.shape[1]
        panel = np.concatenate([band, panel], axis=0)
    write_image(path, panel)
    return Path(path)


def plots_available() -> bool:
    """Whether matplotlib (the ``plots`` extra) is installed.

    Returns:
        True when :func:`plot_curves` can run.
    """
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def plot_curves(
    path: Path,
    series: dict[str, tuple[np.ndarray, np.ndarray]],
    title: str,
    xlabel: str,
    ylabel: str,
    log_y: bool = False,
    size: tuple[int, int] = (640, 400),
) -> Path:
    """Line plot of named (x, y) series to a PNG, written atomically.

    Args:
        path: the PNG to write.
        series: name -> (x [N], y [N]); non-finite y values are left out of the line.
        title, xlabel, ylabel: the labels.
        log_y: a logarithmic y axis (values <= 0 are left out).
        size: (width, height) in pixels.

    Returns:
        ``path``, as a Path.

    Raises:
        MissingDependencyError: without matplotlib (``PLOTS_EXTRA``).
    """
    if not plots_available():
        raise MissingDependencyError(f"{Path(path).name}: line plots need matplotlib: {PLOTS_EXTRA}")
    import matplotlib

    matplotlib.use("Agg", force=False)  # files only, never a window
    from matplotlib.figure import Figure

    dpi = 100
    fig = Figure(figsize=(size[0] / dpi, size[1] / dpi), dpi=dpi, layout="constrained")
    ax = fig.add_subplot()
    for name, (x, y) in series.items():
        x, y = np.asarray(x, float), np.asarray(y, float)
        ok = np.isfinite(x) & np.isfinite(y) & ((y > 0) if log_y else True)
        style = "-" if ok.sum() > 1 else "o"
        ax.plot(x[ok], y[ok], style, label=name, linewidth=1.2, markersize=3)
    if log_y:
        ax.set_yscale("log")
    ax.set_title(title)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(True, which="both", alpha=0.3)
    if series:
        ax.legend(fontsize="small")
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return Path(path)
