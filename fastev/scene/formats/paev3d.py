"""PAEv3d's ``event.h5``: one N x 4 dataset of events, columns [t, x, y, p], p in {0, 1}.

The dataset is ``events`` when present; otherwise the only 2-D dataset with 4 columns anywhere in
the file (ReadOptions.dataset / --h5-dataset names another). Timestamps follow ReadOptions.time_unit
(default "auto": whole numbers are microseconds, fractional values seconds; see
``base.resolve_clock``). The file holds no sensor size (PAEv3d's own data: DVXplorer, 640 x 480),
no intrinsics and no poses: give --width/--height, --intrinsics and --poses.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ...errors import InputError
from ...io_utils import write_with
from ..scene import Scene
from .base import ReadOptions, Recording, read_events, resolve_clock, sensor_size
from .h5 import H5_SUFFIXES, _h5py, open_h5, read_dataset

__all__ = ["NAME", "detect", "read", "write", "DEFAULT_DATASET"]

NAME = "paev3d"
DEFAULT_DATASET = "events"


def _candidates(f) -> list[str]:
    h5py = _h5py()
    found: list[str] = []
    f.visititems(
        lambda name, obj: (
            found.append(name) if isinstance(obj, h5py.Dataset) and obj.ndim == 2 and obj.shape[1] == 4 else None
        )
    )
    return found


def detect(path: Path) -> bool:
    if not (path.is_file() and path.suffix.lower() in H5_SUFFIXES):
        return False
    with open_h5(path) as f:
        return bool(_candidates(f))


def _dataset_name(f, path: Path, wanted: str | None) -> str:
    if wanted is not None:
        return wanted
    if DEFAULT_DATASET in f and getattr(f[DEFAULT_DATASET], "ndim", 0) == 2:
        return DEFAULT_DATASET
    found = _candidates(f)
    if len(found) == 1:
        return found[0]
    raise InputError(
        path,
        "dataset",
        "one N x 4 dataset [t, x, y, p] (name it with --h5-dataset)",
        f"candidates {found}" if found else f"top-level keys {sorted(f.keys())}",
    )


def read(path: Path, opts: ReadOptions) -> Recording:
    with open_h5(path) as f:
        name = _dataset_name(f, path, opts.dataset)
        a = read_dataset(f, name, path, ndim=2)
    if a.shape[1] != 4:
        raise InputError(path, name, "an N x 4 array of [t, x, y, p]", f"shape {list(a.shape)}")
    width, height = sensor_size(opts, path, rule="PAEv3d's DVXplorer data is 640 x 480")
    t_raw = a[:, 0]
    clock = resolve_clock(t_raw, opts.time_unit, path, f"{name}[:, 0] (t)")
    where = f"{path}:{name}"
    events = read_events(a[:, 1], a[:, 2], clock.seconds(t_raw), a[:, 3], width, height, where, opts)
    return Recording(
        events=events, time_origin_s=clock.origin_s, name=path.stem, extra={"time_unit": clock.unit, "h5_dataset": name}
    )


def write(scene: Scene, dst: str | Path, *, overwrite: bool = False) -> dict:
    """Write the scene's events as PAEv3d's event.h5: dataset ``events`` [N, 4] float64
    [t seconds, x, y, p in {0, 1}] (atomically). Poses and intrinsics are not part of this format.
    """
    h5py = _h5py()
    dst = Path(dst)
    if dst.exists() and not overwrite:
        raise FileExistsError(f"{dst} exists (pass overwrite=True / --overwrite to replace it)")
    ev = scene.events
    table = np.stack([ev.t, ev.x, ev.y, ev.p > 0], 1).astype(np.float64)

    def _write(tmp: Path) -> None:
        with h5py.File(tmp, "w") as f:
            f.create_dataset(DEFAULT_DATASET, data=table)

    write_with(dst, _write)
    return {"path": str(dst), "events": len(ev)}
