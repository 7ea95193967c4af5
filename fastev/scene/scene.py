"""A scene: events + camera + trajectory (+ ground truth), and fastev's scene folder format.

Folder layout (format version 1; see docs/SCENE_FORMAT.md):

    scene.yaml        metadata: sensor, camera intrinsics, colour layout, contrast threshold,
                      scene bounds, provenance
    events.npz        x [N] int16, y [N] int16, t [N] float64 s, p [N] int8 (+1/-1)
    trajectory.npz    timestamps [F] float64 s, poses [F, 4, 4] float64 camera-to-world (OpenCV)
                      (absent for an events-only recording)
    gt.npz            optional ground truth at V views: times [V], poses [V, 4, 4], intensity
                      [V, H, W] or [V, H, W, 3] float32 in [0, 1], depth [V, H, W] float32 metres
                      along z (0 where nothing is hit), mask [V, H, W] bool, flow [V, H, W, 2]
                      float32 pixels per second
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from ..errors import InputError
from ..io_utils import atomic_folder, write_npz, write_text
from .camera import PinholeCamera
from .events import EventStream
from .fields import data_file, integer, mapping, number, numbers, text
from .trajectory import Trajectory

__all__ = ["Scene", "SceneMeta", "GroundTruth", "FORMAT_VERSION", "COLOR_LAYOUTS"]

FORMAT_VERSION = 1
COLOR_LAYOUTS = ("mono", "bayer_rggb")


@dataclass
class SceneMeta:
    """Facts about a recording that are not arrays.

    Attributes:
        name: the scene's name.
        aabb: (xmin, ymin, zmin, xmax, ymax, zmax) metres, the box the object lies in.
        contrast_threshold: C of the sensor if known (None: unknown; the trainer's config decides).
        color: "mono" or "bayer_rggb" (colour events through an RGGB mosaic, as EventNeRF).
        source: where the scene came from (e.g. ``"ecd:path/to/recording"``), for provenance.
        extra: further facts kept in scene.yaml (the reader's, convert's, the simulator's settings).

    Raises:
        InputError: for an aabb that is not 6 finite numbers with min < max, an unknown colour layout
            or a contrast threshold <= 0.
    """

    name: str = "scene"
    aabb: tuple[float, ...] = (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0)
    contrast_threshold: float | None = None
    color: str = "mono"
    source: str = ""
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        where = "scene.yaml"
        self.aabb = _aabb(self.aabb, where)
        if not isinstance(self.color, str) or self.color not in COLOR_LAYOUTS:
            raise InputError(where, "color", f"one of {', '.join(COLOR_LAYOUTS)}", repr(self.color))
        if self.contrast_threshold is not None:
            self.contrast_threshold = number(self.contrast_threshold, where, "contrast_threshold", above=0)


def _aabb(v, where) -> tuple[float, ...]:
    a = numbers(v, where, "bounds.aabb", 6, "xmin ymin zmin xmax ymax zmax with min < max")
    if not all(a[i] < a[i + 3] for i in range(3)):
        raise InputError(
            where, "bounds.aabb", "6 finite numbers xmin ymin zmin xmax ymax zmax with min < max", str(list(v))
        )
    return a


@dataclass
class GroundTruth:
    """Ground truth at V test views (simulated scenes, or datasets that carry frames).

    Attributes:
        times: [V] float64 seconds.
        poses: [V, 4, 4] float64 camera-to-world (OpenCV axes, metres).
        intensity: [V, H, W] or [V, H, W, 3] float32 display values in [0, 1], or None.
        depth: [V, H, W] float32 metres along the optical axis, 0 = background, or None.
        mask: [V, H, W] bool foreground, or None.
        flow: [V, H, W, 2] float32 optical flow, pixels per second, or None.
    """

    times: np.ndarray  # [V] float64 seconds
    poses: np.ndarray  # [V, 4, 4] float64 camera-to-world
    intensity: np.ndarray | None = None  # [V, H, W] or [V, H, W, 3] float32 display values in [0, 1]
    depth: np.ndarray | None = None  # [V, H, W] float32 metres along the optical axis, 0 = background
    mask: np.ndarray | None = None  # [V, H, W] bool foreground
    flow: np.ndarray | None = None  # [V, H, W, 2] float32 optical flow, pixels per second

    def __len__(self) -> int:
        return len(self.times)

    def validate(self, where: str, height: int, width: int, trajectory: Trajectory | None = None) -> None:
        """Shapes, dtypes and values as docs/SCENE_FORMAT.md gives them; with ``trajectory``, the
        views' times must lie inside its span.

        Args:
            where: the file the ground truth came from, named in errors.
            height: sensor rows, pixels.
            width: sensor columns, pixels.
            trajectory: the scene's trajectory, or None (events-only: no span to check).

        Raises:
            InputError: naming ``where`` and the field, for the first thing that does not match.
        """
        times = np.asarray(self.times)
        if times.ndim != 1 or times.dtype.kind != "f":
            raise InputError(
                where, "times", "a 1-D array of float64 seconds", f"shape {list(times.shape)}, dtype {times.dtype}"
            )
        if not np.all(np.isfinite(times)):
            raise InputError(where, "times", "finite values", "NaN or inf")
        v = len(times)
        if self.poses.shape != (v, 4, 4):
            raise InputError(where, "poses", f"shape [{v}, 4, 4]", str(list(self.poses.shape)))
        Trajectory(np.arange(v, dtype=np.float64), self.poses, source=where)  # rigid, finite
        specs = {
            "intensity": ((v, height, width), (v, height, width, 3)),
            "depth": ((v, height, width),),
            "mask": ((v, height, width),),
            "flow": ((v, height, width, 2),),
        }
        for name, shapes in specs.items():
            a = getattr(self, name)
            if a is None:
                continue
            if a.shape not in shapes:
                raise InputError(where, name, " or ".join(str(list(s)) for s in shapes), str(list(a.shape)))
            if name == "mask":
                if a.dtype != np.bool_:
                    raise InputError(where, name, "a bool array (True = foreground)", f"dtype {a.dtype}")
                continue
            if a.dtype.kind != "f":
                raise InputError(where, name, "a float32 array", f"dtype {a.dtype}")
            if not np.all(np.isfinite(a)):
                raise InputError(where, name, "finite values", "NaN or inf")
        if self.intensity is not None and (self.intensity.min() < 0 or self.intensity.max() > 1):
            raise InputError(
                where, "intensity", "values in [0, 1]", f"[{self.intensity.min():.3g}, {self.intensity.max():.3g}]"
            )
        if self.depth is not None and self.depth.min() < 0:
            bad = np.unravel_index(int(np.argmin(self.depth)), self.depth.shape)
            raise InputError(
                where,
                "depth",
                "metres along the optical axis, >= 0 (0 where nothing is hit)",
                f"depth{list(map(int, bad))} = {float(self.depth[bad]):.4g}",
            )
        if trajectory is not None and v:
            tol = trajectory.tolerance
            out = np.flatnonzero((times < trajectory.t_start - tol) | (times > trajectory.t_end + tol))
            if len(out):
                k = int(out[0])
                raise InputError(
                    where,
                    "times",
                    f"view times inside the trajectory's span [{trajectory.t_start:.6f}, "
                    f"{trajectory.t_end:.6f}] s ({trajectory.source})",
                    f"times[{k}] = {times[k]:.6f} s",
                )


@dataclass
class Scene:
    """A recording as fastev trains on it: events, camera, trajectory and facts (+ ground truth).

    Made by :func:`fastev.scene.convert.read_scene` or :func:`fastev.sim.simulate.simulate`, saved and
    loaded as a scene folder (the module docstring gives its layout).

    Attributes:
        events: the event stream.
        camera: the pinhole camera; its width and height must be the events' sensor size.
        trajectory: camera-to-world poses over time, or None for an events-only recording.
        meta: the facts that are not arrays (name, bounds, contrast threshold, colour layout).
        gt: ground truth at the test views, or None.
        root: the folder it was loaded from or saved to (None: in memory only).

    Raises:
        InputError: when the camera's size is not the events' sensor size.
    """

    events: EventStream
    camera: PinholeCamera
    trajectory: Trajectory | None
    meta: SceneMeta
    gt: GroundTruth | None = None
    root: Path | None = None

    def __post_init__(self) -> None:
        if (self.events.width, self.events.height) != (self.camera.width, self.camera.height):
            raise InputError(
                self.events.source,
                "sensor size",
                f"{self.camera.width} x {self.camera.height} (the camera's)",
                f"{self.events.width} x {self.events.height}",
            )

    @property
    def has_poses(self) -> bool:
        """Whether the scene has a trajectory (False: an events-only scene)."""
        return self.trajectory is not None

    def require_poses(self, purpose: str = "training") -> Trajectory:
        """The trajectory, or a clear error saying that ``purpose`` needs camera poses.

        Args:
            purpose: what needs the poses, named in the error (e.g. ``"training"``, ``"rendering"``).

        Returns:
            The trajectory, which covers the events' span.

        Raises:
            InputError: for an events-only scene (the message says how to convert it with poses), or a
                trajectory that does not cover the events' span.
        """
        if self.trajectory is None:
            where = self.root or self.meta.name
            raise InputError(
                where,
                "trajectory",
                f"camera poses (trajectory.npz) for {purpose}: this is an "
                "events-only scene; convert it again with poses (fastev convert --poses FILE)",
            )
        if len(self.events) and not self.trajectory.covers(self.events.t_start, self.events.t_end):
            raise InputError(
                self.trajectory.source,
                "timestamps",
                f"a trajectory covering the events' span [{self.events.t_start:.6f}, {self.events.t_end:.6f}] s",
                f"[{self.trajectory.t_start:.6f}, {self.trajectory.t_end:.6f}] s",
            )
        return self.trajectory

    # ------------------------------------------------------------------ save
    def save(self, path: str | Path, overwrite: bool = False) -> Path:
        """Write the scene folder. Written into a temporary folder beside ``path`` and renamed,
        so a failure leaves nothing half-written.

        Args:
            path: the scene folder to write.
            overwrite: replaces an existing scene; False: an existing folder is an error.

        Returns:
            ``path`` (also kept as ``root``).

        Raises:
            FileExistsError: ``path`` exists and ``overwrite`` is False.
            InputError: for a scene that :meth:`load` would refuse (no events, a one-pose trajectory).
        """
        path = Path(path)
        # what load refuses is never written (a convert of an empty or one-pose recording stops here)
        if len(self.events) == 0:
            raise InputError(self.events.source, "events", "at least one event for a scene", "none")
        if self.trajectory is not None and len(self.trajectory) < 2:
            raise InputError(
                path,
                "trajectory",
                "at least two poses (or no trajectory: an events-only scene)",
                f"{len(self.trajectory)} pose",
            )
        with atomic_folder(path, overwrite) as tmp:
            self._write_into(tmp)
        self.root = path
        return path

    def _write_into(self, d: Path) -> None:
        ev = self.events
        write_npz(d / "events.npz", x=ev.x, y=ev.y, t=ev.t, p=ev.p)
        if self.trajectory is not None:
            write_npz(d / "trajectory.npz", timestamps=self.trajectory.timestamps, poses=self.trajectory.poses)
        if self.gt is not None:
            gt = {k: v for k, v in vars(self.gt).items() if v is not None}
            write_npz(d / "gt.npz", compressed=True, **gt)
        m = self.meta
        doc = {
            "format": "fastev-scene",
            "format_version": FORMAT_VERSION,
            "name": m.name,
            "sensor": {"width": ev.width, "height": ev.height},
            "camera": self.camera.to_dict(),
            "color": m.color,
            "contrast_threshold": m.contrast_threshold,
            "bounds": {"aabb": list(m.aabb)},
            "source": m.source,
            "events": {"file": "events.npz", "count": len(ev), "t_start": ev.t_start, "t_end": ev.t_end},
            "trajectory": {"file": "trajectory.npz", "count": len(self.trajectory)} if self.trajectory else None,
            "ground_truth": {"file": "gt.npz", "views": len(self.gt)} if self.gt is not None else None,
            "extra": m.extra,
        }
        write_text(d / "scene.yaml", yaml.safe_dump(_plain(doc), sort_keys=False))

    # ------------------------------------------------------------------ load
    @classmethod
    def load(cls, path: str | Path, load_gt: bool = True) -> "Scene":
        """Load and validate a scene folder; every problem is an InputError naming the file and field
        (docs/SCENE_FORMAT.md, "Validation").

        Args:
            path: the scene folder (holding scene.yaml).
            load_gt: read gt.npz; ``load_gt=False`` checks the ``ground_truth`` entry of scene.yaml but
                does not read gt.npz.

        Returns:
            The validated Scene, ``root`` set to ``path``.

        Raises:
            InputError: naming the file and field, for the first problem found.
        """
        path = Path(path)
        meta_path = path / "scene.yaml"
        if not meta_path.is_file():
            raise InputError(
                path,
                "scene.yaml",
                "a fastev scene folder containing scene.yaml (make one with `fastev simulate` or `fastev convert`)",
            )
        try:
            doc = yaml.safe_load(meta_path.read_text())
        except yaml.YAMLError as e:
            raise InputError(meta_path, "yaml", "valid YAML", str(e).splitlines()[0]) from None
        except UnicodeDecodeError as e:
            raise InputError(meta_path, "yaml", "a UTF-8 text file", str(e)) from None
        if not isinstance(doc, dict) or doc.get("format") != "fastev-scene":
            raise InputError(
                meta_path, "format", "'fastev-scene'", repr(doc.get("format") if isinstance(doc, dict) else doc)
            )
        version = doc.get("format_version")
        if isinstance(version, bool) or version != FORMAT_VERSION:
            raise InputError(meta_path, "format_version", str(FORMAT_VERSION), repr(version))
        for k in doc:
            if k not in TOP_KEYS:
                raise InputError(
                    meta_path, str(k), f"one of the scene.yaml keys {', '.join(TOP_KEYS)}", "an unknown key"
                )
        for k in REQUIRED_KEYS:
            if doc.get(k) is None:
                raise InputError(meta_path, k, "a value", "nothing" if k not in doc else "null")
        meta, width, height, camera = _read_meta(doc, meta_path, path.name)

        # events
        block = mapping(doc["events"], meta_path, "events", EVENTS_KEYS, EVENTS_KEYS)
        ev_file = data_file(block["file"], path, meta_path, "events.file")
        count = integer(block["count"], meta_path, "events.count", minimum=0)
        t_first = number(block["t_start"], meta_path, "events.t_start")
        t_last = number(block["t_end"], meta_path, "events.t_end")
        arr = load_npz(ev_file, ("x", "y", "t", "p"))
        _check_seconds(
            arr["t"],
            ev_file,
            "t",
            "event",
            f"`fastev convert {ev_file} NEW_SCENE --format npz "
            f"--time-unit us --width {width} --height {height}` (plus --intrinsics / --poses)",
        )
        events = EventStream.from_arrays(
            arr["x"], arr["y"], arr["t"], arr["p"], width=width, height=height, source=str(ev_file)
        )
        if len(events) == 0:
            raise InputError(ev_file, "x/y/t/p", "at least one event", "0 events")
        if count != len(events):
            raise InputError(ev_file, "x/y/t/p", f"{count} events (scene.yaml events.count)", f"{len(events)}")
        for key, said, actual, which in (
            ("t_start", t_first, events.t_start, "first"),
            ("t_end", t_last, events.t_end, "last"),
        ):
            if abs(said - actual) > TIME_TOLERANCE_S:
                raise InputError(
                    meta_path,
                    f"events.{key}",
                    f"the time of the {which} event in {ev_file.name}, {actual!r} s (to within {TIME_TOLERANCE_S:g} s)",
                    f"{said!r}",
                )

        # trajectory
        trajectory = None
        if doc.get("trajectory") is not None:
            block = mapping(doc["trajectory"], meta_path, "trajectory", TRAJECTORY_KEYS, TRAJECTORY_KEYS)
            tr_file = data_file(block["file"], path, meta_path, "trajectory.file")
            count = integer(block["count"], meta_path, "trajectory.count", minimum=0)
            tr = load_npz(tr_file, ("timestamps", "poses"))
            _check_seconds(
                tr["timestamps"],
                tr_file,
                "timestamps",
                "pose",
                "by rebuilding the scene with `fastev convert SRC NEW_SCENE --poses FILE` from a pose file in seconds",
            )
            trajectory = Trajectory(tr["timestamps"], tr["poses"], source=str(tr_file))
            if len(trajectory) < 2:
                raise InputError(
                    tr_file,
                    "timestamps",
                    "at least two poses (a trajectory to interpolate; "
                    "trajectory: null in scene.yaml for an events-only scene)",
                    f"{len(trajectory)} pose",
                )
            if count != len(trajectory):
                raise InputError(
                    tr_file, "timestamps/poses", f"{count} poses (scene.yaml trajectory.count)", f"{len(trajectory)}"
                )

        # ground truth
        gt = None
        if doc.get("ground_truth") is not None:
            block = mapping(doc["ground_truth"], meta_path, "ground_truth", GT_KEYS, GT_KEYS)
            views = integer(block["views"], meta_path, "ground_truth.views", minimum=1)
            gt_file = data_file(block["file"], path, meta_path, "ground_truth.file")
            if load_gt:
                g = load_npz(gt_file, ("times", "poses"), optional=("intensity", "depth", "mask", "flow"))
                gt = GroundTruth(**g)
                gt.validate(str(gt_file), height, width, trajectory)
                if views != len(gt):
                    raise InputError(gt_file, "times", f"{views} views (scene.yaml ground_truth.views)", f"{len(gt)}")
        return cls(events=events, camera=camera, trajectory=trajectory, meta=meta, gt=gt, root=path)


# scene.yaml's keys (docs/SCENE_FORMAT.md); REQUIRED_KEYS must be there, the others default: name (the
# folder's name), color (mono), contrast_threshold (null), source (''), trajectory, ground_truth (null), extra ({})
TOP_KEYS = (
    "format",
    "format_version",
    "name",
    "sensor",
    "camera",
    "color",
    "contrast_threshold",
    "bounds",
    "source",
    "events",
    "trajectory",
    "ground_truth",
    "extra",
)
REQUIRED_KEYS = ("sensor", "camera", "bounds", "events")
CAMERA_KEYS = ("fx", "fy", "cx", "cy", "width", "height", "distortion")
EVENTS_KEYS = ("file", "count", "t_start", "t_end")
TRAJECTORY_KEYS = ("file", "count")
GT_KEYS = ("file", "views")
TIME_TOLERANCE_S = 1e-6  # events.t_start / t_end against events.npz


def _read_meta(doc: dict, where: Path, default_name: str) -> tuple[SceneMeta, int, int, PinholeCamera]:
    """scene.yaml's sensor, camera, colour, threshold, bounds, name, source and extra, each checked."""
    sensor = mapping(doc["sensor"], where, "sensor", ("width", "height"), ("width", "height"))
    width = integer(sensor["width"], where, "sensor.width", minimum=1)
    height = integer(sensor["height"], where, "sensor.height", minimum=1)
    cam = mapping(doc["camera"], where, "camera", CAMERA_KEYS, CAMERA_KEYS)
    camera = PinholeCamera.from_dict(cam, where=str(where))
    for key, want, got in (("width", width, camera.width), ("height", height, camera.height)):
        if got != want:
            raise InputError(where, f"camera.{key}", f"the sensor's {key}, {want} (sensor.{key})", str(got))
    bounds = mapping(doc["bounds"], where, "bounds", ("aabb",), ("aabb",))
    name = default_name if doc.get("name") is None else text(doc["name"], where, "name")
    if not name.strip():
        raise InputError(where, "name", "a non-empty name", repr(name))
    source = "" if doc.get("source") is None else text(doc["source"], where, "source")
    extra = _read_extra(doc.get("extra"), where)
    try:  # SceneMeta checks colour, threshold and box; its errors name scene.yaml without the folder
        meta = SceneMeta(
            name=name,
            aabb=bounds["aabb"],
            contrast_threshold=doc.get("contrast_threshold"),
            color=doc.get("color", "mono"),
            source=source,
            extra=extra,
        )
    except InputError as e:
        raise InputError(where, e.field, e.expected, e.got) from None
    return meta, width, height, camera


def _read_extra(extra, where: Path) -> dict:
    """``extra`` is free-form, but the entries fastev reads back are checked (and numbers kept as
    numbers): log_eps and gamma (the trainer's event model), background (a display value),
    time_origin_s (convert), refractory_period_s (train.event.refractory_s=scene), intrinsics and
    hot_pixels_dropped (inspect)."""
    if extra is None:
        return {}
    if not isinstance(extra, dict):
        raise InputError(where, "extra", "a mapping of free-form facts (or nothing)", repr(extra))
    out = dict(extra)
    for key, kw in (
        ("log_eps", dict(above=0)),
        ("gamma", dict(above=0)),
        ("background", dict(minimum=0, maximum=1)),
        ("time_origin_s", {}),
        ("refractory_period_s", dict(minimum=0)),
    ):
        if out.get(key) is not None:
            out[key] = number(out[key], where, f"extra.{key}", **kw)
    if out.get("intrinsics") is not None:
        text(out["intrinsics"], where, "extra.intrinsics")
    hot = out.get("hot_pixels_dropped")
    if hot is not None:
        if not isinstance(hot, dict) or hot.get("pixels") is None or hot.get("event_share") is None:
            raise InputError(
                where,
                "extra.hot_pixels_dropped",
                "a mapping with pixels and event_share (as `fastev convert --drop-hot-pixels` writes it)",
                repr(hot),
            )
        hot = dict(hot)
        hot["pixels"] = integer(hot["pixels"], where, "extra.hot_pixels_dropped.pixels", minimum=0)
        hot["event_share"] = number(
            hot["event_share"], where, "extra.hot_pixels_dropped.event_share", minimum=0, maximum=1
        )
        out["hot_pixels_dropped"] = hot
    return out


def _check_seconds(t: np.ndarray, where: Path, field: str, what: str, fix: str) -> None:
    """The scene format's times are float64 seconds: an integer array (microseconds? nanoseconds?)
    is refused rather than read as seconds."""
    if t.dtype.kind == "f":
        return
    got = f"dtype {t.dtype}"
    if t.dtype.kind in "iu" and t.size:
        got += f", values {t.min()} .. {t.max()} (whole numbers such as microseconds are not read as seconds)"
    raise InputError(where, field, f"float64 seconds; convert integer {what} times to seconds, e.g. {fix}", got)


def load_npz(path: Path, required: tuple[str, ...], optional: tuple[str, ...] | None = ()) -> dict[str, np.ndarray]:
    """Read named arrays from an .npz, with errors naming the file and the missing/corrupt field
    (``optional`` None: every array of the file besides the required ones)."""
    if not path.is_file():
        raise InputError(path, "file", "an existing .npz file", "a folder" if path.is_dir() else "no such file")
    if not zipfile.is_zipfile(path):
        raise InputError(
            path,
            "file",
            "a valid .npz archive (a zip of .npy arrays, as numpy.savez writes)",
            "not a zip archive (not an npz file, or truncated)",
        )
    try:
        with np.load(path, allow_pickle=False) as z:
            names = set(z.files)
            missing = [k for k in required if k not in names]
            if missing:
                raise InputError(path, missing[0], f"arrays {', '.join(required)}", f"arrays {sorted(names)}")
            out = {}
            for k in (*required, *(sorted(names - set(required)) if optional is None else optional)):
                if k not in names:
                    continue
                try:
                    out[k] = z[k]
                except ValueError as e:
                    if "allow_pickle" not in str(e):
                        raise
                    raise InputError(
                        path,
                        k,
                        "an array of numbers",
                        "an array of Python objects (dtype object, which fastev does not unpickle)",
                    ) from None
            return out
    except InputError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise InputError(path, "file", "a readable .npz archive (truncated or corrupt?)", str(e)) from None


def _plain(o):
    """numpy scalars and tuples -> plain Python, so safe_dump can write them."""
    if isinstance(o, dict):
        return {k: _plain(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_plain(v) for v in o]
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return o
