"""A simulated scene's per-pixel contrast thresholds (``sensor_thresholds.npz`` in the scene folder:
``threshold_pos`` and ``threshold_neg``, [H, W] float32 log-intensity units): the simulator writes them, a
run's learned thresholds are judged against them (``fastev.train.pixel_thresholds``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError

__all__ = ["THRESHOLDS_FILE", "read_sensor_thresholds"]

THRESHOLDS_FILE = "sensor_thresholds.npz"


def read_sensor_thresholds(scene_dir: str | Path, shape: tuple[int, int]) -> np.ndarray | None:
    """[2, H, W] float64 true C+ / C- of a simulated scene, or None when the scene has no such file.
    A file that is there but unreadable, of another size or not positive is an InputError."""
    path = Path(scene_dir) / THRESHOLDS_FILE
    if not path.is_file():
        return None
    try:
        with np.load(path) as f:
            arrays = {k: np.asarray(f[k], np.float64) for k in ("threshold_pos", "threshold_neg") if k in f}
    except Exception as e:  # not a zip, truncated, ...
        raise InputError(path, "file", "an .npz of threshold_pos and threshold_neg", f"unreadable ({e})") from None
    for key in ("threshold_pos", "threshold_neg"):
        a = arrays.get(key)
        if a is None:
            raise InputError(path, key, f"an [{shape[0]}, {shape[1]}] array of thresholds", "missing")
        if a.shape != tuple(shape):
            raise InputError(path, key, f"shape {tuple(shape)} (the sensor's height, width)", str(a.shape))
        if not np.all(np.isfinite(a)) or not np.all(a > 0):
            raise InputError(path, key, "finite thresholds > 0 (log-intensity units)", "a value <= 0 or not finite")
    return np.stack([arrays["threshold_pos"], arrays["threshold_neg"]])
