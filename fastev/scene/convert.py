"""Turn a recording in any supported format into a fastev scene (or another writable format).

``read_scene`` reads and assembles a Scene in memory; ``convert`` also writes it (atomically).
Poses and intrinsics come from the recording when its format has them, or from files given here
(they take precedence); a recording without poses becomes a valid events-only scene, which
training refuses later (``Scene.require_poses``).
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np

from ..errors import InputError
from .events import EventStream
from .formats import WRITABLE, ReadOptions, detect_format, read_recording, write_scene
from .formats.base import nominal_camera
from .formats.poses import read_intrinsics, read_poses
from .hot_pixels import drop_hot_pixels, find_hot_pixels
from .noise_filter import filter_background_activity
from .scene import Scene, SceneMeta
from .trajectory import Trajectory

__all__ = ["read_scene", "convert"]


def _say(progress: bool, msg: str) -> None:
    if progress:
        print(f"fastev: {msg}", file=sys.stderr, flush=True)


def _trim(events: EventStream, traj: Trajectory) -> tuple[EventStream, int]:
    """The events inside the trajectory's span (to within its tolerance), and how many were dropped."""
    i0 = int(np.searchsorted(events.t, traj.t_start - traj.tolerance, side="left"))
    i1 = int(np.searchsorted(events.t, traj.t_end + traj.tolerance, side="right"))
    kept = events.slice_index(i0, max(i0, i1))
    return kept, len(events) - len(kept)


def _colour_images(intensity: np.ndarray | None) -> bool:  # [V, H, W] or [V, H, W, 3] ground-truth views
    """Whether ground-truth views hold colour: three channels, not all equal."""
    return (
        intensity is not None
        and intensity.ndim == 4
        and not (
            np.array_equal(intensity[..., 0], intensity[..., 1])
            and np.array_equal(intensity[..., 0], intensity[..., 2])
        )
    )


def read_scene(
    src: str | Path,
    *,
    format: str | None = None,
    poses: str | Path | None = None,
    intrinsics: str | Path | None = None,
    width: int | None = None,
    height: int | None = None,
    contrast_threshold: float | None = None,
    aabb: tuple[float, ...] | None = None,
    color: str | None = None,
    name: str | None = None,
    time_unit: str = "auto",
    h5_dataset: str | None = None,
    sort: bool = False,
    trim_to_poses: bool = False,
    hot_pixel_factor: float | None = None,
    noise_filter_s: float | None = None,
    progress: bool = True,
) -> Scene:
    """Read ``src`` and assemble a validated Scene (nothing is written).

    Args:
        src: the recording: a file or folder in one of ``formats.READABLE``.
        format: a name of ``formats.READABLE`` (None: detected).
        poses: a pose file (text ``t px py pz qx qy qz qw`` or npz, see ``formats.poses``) in the
            recording's own clock, seconds; it replaces the recording's poses.
        intrinsics: an intrinsics file (see ``formats.poses``); without one and without intrinsics in
            the recording, a nominal camera stands in (``extra.intrinsics: nominal``).
        width, height: sensor size in pixels for formats that do not record it.
        contrast_threshold, aabb, color, name: override the recording's: the contrast threshold C (log
            intensity per event), aabb (xmin ymin zmin xmax ymax zmax, metres), color ("mono" |
            "bayer_rggb"), the scene's name (None: the recording's, else the file's stem).
        time_unit: "auto" or s/ms/us/ns for formats whose unit is not fixed.
        h5_dataset: PAEv3d's dataset name.
        sort: sort events by time instead of refusing unsorted input.
        trim_to_poses: drop events outside the trajectory's span instead of refusing them.
        hot_pixel_factor: drop the events of hot pixels found with this factor (``hot_pixels``; None
            keeps every event); what was dropped is recorded in ``meta.extra["hot_pixels_dropped"]``.
        noise_filter_s: drop the events no neighbour supports within this many seconds
            (``noise_filter``, after the hot pixels; None keeps every event); recorded in
            ``meta.extra["noise_filter"]``.
        progress: say what is read and dropped on stderr.

    Returns:
        The validated :class:`fastev.scene.scene.Scene` (``meta.source`` names the format and file,
        ``meta.extra`` where the intrinsics and poses came from and what was dropped).

    Raises:
        InputError: naming the file and field, for a bad recording or option, or poses that do not
            cover the events' span (``trim_to_poses`` drops the events outside instead).
    """
    src = Path(src)
    if hot_pixel_factor is not None and not (np.isfinite(hot_pixel_factor) and hot_pixel_factor > 1.0):
        raise InputError("options", "hot_pixel_factor (--drop-hot-pixels)", "a number > 1", repr(hot_pixel_factor))
    if noise_filter_s is not None and not (np.isfinite(noise_filter_s) and noise_filter_s > 0):
        raise InputError(
            "options",
            "noise_filter_s (--filter-noise)",
            "a time window > 0 (milliseconds on the command line)",
            repr(noise_filter_s),
        )
    fmt = format or detect_format(src)
    t0 = time.perf_counter()
    _say(progress, f"reading {src} ({fmt})")
    opts = ReadOptions(width=width, height=height, time_unit=time_unit, dataset=h5_dataset, sort=sort)
    rec = read_recording(src, fmt, opts)
    events = rec.events
    extra = dict(rec.extra)
    extra["time_origin_s"] = rec.time_origin_s
    _say(
        progress,
        f"read {len(events):,} events ({events.width} x {events.height}, {events.duration:.3f} s) "
        f"in {time.perf_counter() - t0:.2f} s",
    )
    if hot_pixel_factor is not None:
        hot = find_hot_pixels(events, hot_pixel_factor)
        events = drop_hot_pixels(events, hot)
        extra["hot_pixels_dropped"] = hot.to_dict()
        _say(
            progress,
            f"dropped {int(hot.counts.sum()):,} events ({100 * hot.event_share:.1f} %) of {len(hot)} hot "
            f"pixels (factor {hot_pixel_factor:g})",
        )
    if noise_filter_s is not None:
        n_in = len(events)
        events, dropped = filter_background_activity(events, noise_filter_s)
        extra["noise_filter"] = {
            "model": "background activity (8 neighbours)",
            "dt_s": float(noise_filter_s),
            "events_in": n_in,
            "dropped": dropped,
        }
        _say(
            progress,
            f"dropped {dropped:,} events ({100 * dropped / max(n_in, 1):.1f} %) that no neighbour "
            f"supports within {1e3 * noise_filter_s:g} ms",
        )

    if intrinsics is not None:
        camera = read_intrinsics(intrinsics, events.width, events.height)
        extra["intrinsics"] = f"file {intrinsics}"
    elif rec.camera is not None:
        camera = rec.camera
        extra.setdefault("intrinsics", "recording")
    else:
        camera = nominal_camera(events.width, events.height)
        extra["intrinsics"] = "nominal"

    trajectory = rec.trajectory
    if poses is not None:
        trajectory = read_poses(poses, rec.time_origin_s)
        extra["poses"] = f"file {poses}"
    if trajectory is not None and len(events):
        if trim_to_poses:
            events, dropped = _trim(events, trajectory)
            extra["trimmed_events"] = dropped
            _say(progress and dropped > 0, f"dropped {dropped:,} events outside the poses' span")
        if not trajectory.covers(events.t_start, events.t_end):
            raise InputError(
                trajectory.source,
                "timestamps",
                f"poses covering the events' span [{events.t_start:.6f}, {events.t_end:.6f}] s "
                f"(scene clock; source clock minus {rec.time_origin_s:.6f} s), or --trim-to-poses "
                "to drop the events outside them",
                f"[{trajectory.t_start:.6f}, {trajectory.t_end:.6f}] s",
            )

    meta_kwargs = {}
    if aabb is not None or rec.aabb is not None:
        meta_kwargs["aabb"] = tuple(aabb if aabb is not None else rec.aabb)
    c = contrast_threshold if contrast_threshold is not None else rec.contrast_threshold
    if color is None and rec.color == "mono" and rec.gt is not None and _colour_images(rec.gt.intensity):
        warnings.warn(
            f"{src}: the ground-truth images are in colour, but the events are read as mono (the {fmt} "
            "recording names no colour filter; EventNeRF flags its colour datasets only in its training "
            "configs, is_colored = True): pass --color bayer_rggb for an RGGB colour event camera "
            "(--color mono keeps mono without this warning)",
            stacklevel=2,
        )
    meta = SceneMeta(
        name=name or rec.name or src.stem,
        contrast_threshold=c,
        color=color or rec.color,
        source=f"{fmt}:{src}",
        extra=extra,
        **meta_kwargs,
    )
    return Scene(events=events, camera=camera, trajectory=trajectory, meta=meta, gt=rec.gt)


def convert(
    src: str | Path,
    dst: str | Path,
    *,
    to: str = "fastev",
    overwrite: bool = False,
    n_poses: int | None = None,
    progress: bool = True,
    **options,
) -> Scene:
    """Read ``src`` (see ``read_scene`` for ``options``) and write it to ``dst`` in format ``to``.

    Nothing is half-written: a failure leaves ``dst`` as it was.

    Args:
        src: the recording, as :func:`read_scene` takes it.
        dst: where to write (a folder for "fastev" and "eventnerf").
        to: "fastev" (a scene folder) or another writable format (``formats.WRITABLE``: e.g.
            "eventnerf" writes EventNeRF's layout).
        overwrite: replace an existing ``dst``; False: an existing one is an error.
        n_poses: ``to="eventnerf"`` only: its number of training poses (None: the writer's default).
        progress: say what is read and written on stderr.
        **options: :func:`read_scene`'s keyword arguments (``poses``, ``intrinsics``, ``time_unit``, ...).

    Returns:
        The Scene, as written.

    Raises:
        FileExistsError: ``dst`` exists and ``overwrite`` is False.
        InputError: for a format that cannot be written, ``n_poses`` with another format, and whatever
            :func:`read_scene` refuses.
    """
    dst = Path(dst)
    if to not in WRITABLE:
        raise InputError("options", "to", f"a writable format ({', '.join(WRITABLE)})", repr(to))
    if dst.exists() and not overwrite:
        raise FileExistsError(f"{dst} exists (pass overwrite=True / --overwrite to replace it)")
    writer_opts = {}
    if n_poses is not None:
        if to != "eventnerf":
            raise InputError(
                "options", "n_poses", "--to eventnerf (only EventNeRF's layout takes a pose count)", f"--to {to}"
            )
        writer_opts["n_poses"] = n_poses
    scene = read_scene(src, progress=progress, **options)
    t0 = time.perf_counter()
    report = write_scene(scene, dst, to, overwrite=overwrite, **writer_opts)
    facts = ", ".join(f"{k} {v}" for k, v in report.items() if k != "path")
    _say(progress, f"wrote {dst} ({to}: {facts}) in {time.perf_counter() - t0:.2f} s")
    return scene
