"""Readers and writers of event datasets, a registry of them, and format detection.

Each format module has ``NAME``, ``detect(path) -> bool``, ``read(path, ReadOptions) -> Recording``
and, where writing makes sense, ``write(scene, dst, *, overwrite=False, ...) -> dict``.

    fastev        fastev's scene folder (scene.yaml)                        read, write
    eventnerf     EventNeRF's <scene>/<split>/{intrinsics,pose,events,rgb}  read, write
    robust_enerf  Robust e-NeRF's raw_events / camera_poses / camera_calibration npz trio   read
    ecd           Event Camera Dataset / ESIM text (events.txt, calib.txt, groundtruth.txt) read, write
    dsec          DSEC h5 (events/{x,y,t,p}, ms_to_idx, t_offset)             read
    paev3d        PAEv3d's event.h5 (N x 4 [t, x, y, p])                      read, write
    aedat4        DV / DVXplorer aedat4 (needs dv-processing)                 read
    prophesee     Prophesee RAW EVT 2.0/3.0, DAT (needs fastev[prophesee])    read
    npz           plain npz of x, y, t, p (+ width, height)                   read, write

Detection tries the formats in that order; see docs/SCENE_FORMAT.md for each format's rules.
``read_poses`` / ``read_intrinsics`` read the stand-alone pose and intrinsics files that
``fastev convert --poses / --intrinsics`` (and ``fastev render --poses``) accept.
"""

from __future__ import annotations

from pathlib import Path
from types import ModuleType

from ...errors import InputError
from ..scene import Scene
from . import aedat4, dsec, ecd, eventnerf, fastev_scene, npz, paev3d, prophesee, robust_enerf
from .base import MissingDependencyError, ReadOptions, Recording
from .poses import read_intrinsics, read_poses

__all__ = [
    "FORMATS",
    "READABLE",
    "WRITABLE",
    "detect_format",
    "read_recording",
    "write_scene",
    "read_poses",
    "read_intrinsics",
    "ReadOptions",
    "Recording",
    "MissingDependencyError",
]

FORMATS: dict[str, ModuleType] = {
    m.NAME: m for m in (fastev_scene, eventnerf, robust_enerf, ecd, dsec, paev3d, aedat4, prophesee, npz)
}
READABLE = tuple(FORMATS)
WRITABLE = tuple(name for name, m in FORMATS.items() if hasattr(m, "write"))


def detect_format(path: str | Path) -> str:
    """Which format a recording is in: the formats are tried in the order of the module docstring.

    Args:
        path: the recording: a file or a folder.

    Returns:
        The name of the first format whose ``detect`` accepts ``path`` (a key of ``FORMATS``).

    Raises:
        InputError: if none does (the message says to name it with ``--format``), or ``path`` does not
            exist.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(path, "path", "an existing file or folder", "no such file or folder")
    for name, module in FORMATS.items():
        if module.detect(path):
            return name
    raise InputError(
        path,
        "format",
        f"a recognised dataset ({', '.join(READABLE)}); name it with --format",
        "no format recognises it",
    )


def read_recording(path: str | Path, format: str | None = None, options: ReadOptions | None = None) -> Recording:
    """Read ``path`` (format detected unless given) into a Recording.

    Args:
        path: the recording: a file or a folder, as its format lays it out (docs/SCENE_FORMAT.md).
        format: a name of ``READABLE``; None: :func:`detect_format` decides.
        options: what the readers need beyond the file (sensor size, time unit, h5 dataset, sorting);
            None: the defaults of :class:`ReadOptions`.

    Returns:
        The :class:`Recording`, in fastev's units (pixels, seconds, camera-to-world with OpenCV axes);
        ``extra["format"]`` names the format read.

    Raises:
        InputError: naming the file and field, for a missing path, an unknown format or bad contents;
            MissingDependencyError when the format needs an extra that is not installed.
    """
    path = Path(path)
    name = format or detect_format(path)
    if name not in FORMATS:
        raise InputError("options", "format", f"one of {', '.join(READABLE)}", repr(name))
    if not path.exists():
        raise InputError(path, "path", "an existing file or folder", "no such file or folder")
    rec = FORMATS[name].read(path, options or ReadOptions())
    rec.extra.setdefault("format", name)
    return rec


def write_scene(scene: Scene, dst: str | Path, format: str = "fastev", *, overwrite: bool = False, **options) -> dict:
    """Write ``scene`` to ``dst`` in ``format`` (one of WRITABLE).

    Args:
        scene: the scene to write.
        dst: the folder (or file) to write, as the format lays it out.
        format: a name of ``WRITABLE`` (``"fastev"``: fastev's scene folder).
        overwrite: replace an existing ``dst``; False: an existing one is an error.
        **options: the writer's own settings (e.g. ``n_poses`` for ``"eventnerf"``).

    Returns:
        What the writer reports: a dict of facts about what it wrote (its ``"path"``, counts).

    Raises:
        InputError: for a format that cannot be written.
    """
    if format not in WRITABLE:
        raise InputError("options", "to", f"a writable format ({', '.join(WRITABLE)})", repr(format))
    return FORMATS[format].write(scene, dst, overwrite=overwrite, **options)
