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
from .trajectory import Trajectory

__all__ = ["Scene", "SceneMeta", "GroundTruth", "FORMAT_VERSION", "COLOR_LAYOUTS"]

FORMAT_VERSION = 1
COLOR_LAYOUTS = ("mono", "bayer_rggb")


@dataclass
class SceneMeta:
    """Facts about a recording that are not arrays.

    aabb: (xmin, ymin, zmin, xmax, ymax, zmax) metres, the box the object lies in.
    contrast_threshold: C of the sensor if known (None: unknown; the trainer's config decides).
    color: "mono" or "bayer_rggb" (colour events through an RGGB mosaic, as EventNeRF).
    """

    name: str = "scene"
    aabb: tuple[float, ...] = (-1.0, -1.0, -1.0, 1.0, 1.0, 1.0)
    contrast_threshold: float | None = None
    color: str = "mono"
    source: str = ""
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        a = tuple(float(v) for v in self.aabb)
        if len(a) != 6 or not all(np.isfinite(a)) or not all(a[i] < a[i + 3] for i in range(3)):
            raise InputError("scene.yaml", "bounds.aabb", "6 finite numbers xmin ymin zmin xmax ymax zmax with min < max",
                             str(self.aabb))
        self.aabb = a
        if self.color not in COLOR_LAYOUTS:
            raise InputError("scene.yaml", "color", f"one of {COLOR_LAYOUTS}", repr(self.color))
        if self.contrast_threshold is not None:
            c = float(self.contrast_threshold)
            if not np.isfinite(c) or c <= 0:
                raise InputError("scene.yaml", "contrast_threshold", "a positive number or null", str(c))
            self.contrast_threshold = c


@dataclass
class GroundTruth:
    """Ground truth at V test views (simulated scenes, or datasets that carry frames)."""

    times: np.ndarray                    # [V] float64 seconds
    poses: np.ndarray                    # [V, 4, 4] float64 camera-to-world
    intensity: np.ndarray | None = None  # [V, H, W] or [V, H, W, 3] float32 display values in [0, 1]
    depth: np.ndarray | None = None      # [V, H, W] float32 metres along the optical axis, 0 = background
    mask: np.ndarray | None = None       # [V, H, W] bool foreground
    flow: np.ndarray | None = None       # [V, H, W, 2] float32 optical flow, pixels per second

    def __len__(self) -> int:
        return len(self.times)

    def validate(self, where: str, height: int, width: int) -> None:
        v = len(self.times)
        if self.poses.shape != (v, 4, 4):
            raise InputError(where, "poses", f"shape [{v}, 4, 4]", str(list(self.poses.shape)))
        Trajectory(np.arange(v, dtype=np.float64), self.poses, source=where)  # rigid, finite
        specs = {"intensity": ((v, height, width), (v, height, width, 3)), "depth": ((v, height, width),),
                 "mask": ((v, height, width),), "flow": ((v, height, width, 2),)}
        for name, shapes in specs.items():
            a = getattr(self, name)
            if a is None:
                continue
            if a.shape not in shapes:
                raise InputError(where, name, " or ".join(str(list(s)) for s in shapes), str(list(a.shape)))
            if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
                raise InputError(where, name, "finite values", "NaN or inf")
        if self.intensity is not None and (self.intensity.min() < 0 or self.intensity.max() > 1):
            raise InputError(where, "intensity", "values in [0, 1]",
                             f"[{self.intensity.min():.3g}, {self.intensity.max():.3g}]")


@dataclass
class Scene:
    events: EventStream
    camera: PinholeCamera
    trajectory: Trajectory | None
    meta: SceneMeta
    gt: GroundTruth | None = None
    root: Path | None = None

    def __post_init__(self) -> None:
        if (self.events.width, self.events.height) != (self.camera.width, self.camera.height):
            raise InputError(self.events.source, "sensor size",
                             f"{self.camera.width} x {self.camera.height} (the camera's)",
                             f"{self.events.width} x {self.events.height}")

    @property
    def has_poses(self) -> bool:
        return self.trajectory is not None

    def require_poses(self, purpose: str = "training") -> Trajectory:
        """The trajectory, or a clear error saying that ``purpose`` needs camera poses."""
        if self.trajectory is None:
            where = self.root or self.meta.name
            raise InputError(where, "trajectory", f"camera poses (trajectory.npz) for {purpose}: this is an "
                             "events-only scene; convert it again with poses (fastev convert --poses FILE)")
        if len(self.events) and not self.trajectory.covers(self.events.t_start, self.events.t_end):
            raise InputError(self.trajectory.source, "timestamps",
                             f"a trajectory covering the events' span [{self.events.t_start:.6f}, "
                             f"{self.events.t_end:.6f}] s",
                             f"[{self.trajectory.t_start:.6f}, {self.trajectory.t_end:.6f}] s")
        return self.trajectory

    # ------------------------------------------------------------------ save
    def save(self, path: str | Path, overwrite: bool = False) -> Path:
        """Write the scene folder. Written into a temporary folder beside ``path`` and renamed,
        so a failure leaves nothing half-written. ``overwrite`` replaces an existing scene."""
        path = Path(path)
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
            "format": "fastev-scene", "format_version": FORMAT_VERSION, "name": m.name,
            "sensor": {"width": ev.width, "height": ev.height}, "camera": self.camera.to_dict(),
            "color": m.color, "contrast_threshold": m.contrast_threshold,
            "bounds": {"aabb": list(m.aabb)}, "source": m.source,
            "events": {"file": "events.npz", "count": len(ev), "t_start": ev.t_start, "t_end": ev.t_end},
            "trajectory": {"file": "trajectory.npz", "count": len(self.trajectory)} if self.trajectory else None,
            "ground_truth": {"file": "gt.npz", "views": len(self.gt)} if self.gt is not None else None,
            "extra": m.extra,
        }
        write_text(d / "scene.yaml", yaml.safe_dump(_plain(doc), sort_keys=False))

    # ------------------------------------------------------------------ load
    @classmethod
    def load(cls, path: str | Path, load_gt: bool = True) -> "Scene":
        """Load and validate a scene folder; every problem names the file and field."""
        path = Path(path)
        meta_path = path / "scene.yaml"
        if not meta_path.is_file():
            raise InputError(path, "scene.yaml", "a fastev scene folder containing scene.yaml "
                             "(make one with `fastev simulate` or `fastev convert`)")
        try:
            doc = yaml.safe_load(meta_path.read_text())
        except yaml.YAMLError as e:
            raise InputError(meta_path, "yaml", "valid YAML", str(e).splitlines()[0]) from None
        if not isinstance(doc, dict) or doc.get("format") != "fastev-scene":
            raise InputError(meta_path, "format", "'fastev-scene'", repr(doc.get("format") if isinstance(doc, dict) else doc))
        if doc.get("format_version") != FORMAT_VERSION:
            raise InputError(meta_path, "format_version", str(FORMAT_VERSION), repr(doc.get("format_version")))
        sensor = _need(doc, "sensor", meta_path)
        width, height = int(_need(sensor, "width", meta_path, "sensor.")), int(_need(sensor, "height", meta_path, "sensor."))
        camera = PinholeCamera.from_dict(_need(doc, "camera", meta_path), where=str(meta_path))
        bounds = _need(doc, "bounds", meta_path)
        meta = SceneMeta(name=str(doc.get("name", path.name)), aabb=tuple(_need(bounds, "aabb", meta_path, "bounds.")),
                         contrast_threshold=doc.get("contrast_threshold"), color=doc.get("color", "mono"),
                         source=str(doc.get("source", "")), extra=doc.get("extra") or {})
        ev_file = path / (doc.get("events") or {}).get("file", "events.npz")
        arr = load_npz(ev_file, ("x", "y", "t", "p"))
        events = EventStream.from_arrays(arr["x"], arr["y"], arr["t"], arr["p"], width=width, height=height,
                                         source=str(ev_file))
        expected = (doc.get("events") or {}).get("count")
        if expected is not None and int(expected) != len(events):
            raise InputError(ev_file, "x/y/t/p", f"{expected} events (scene.yaml events.count)", f"{len(events)}")
        trajectory = None
        if doc.get("trajectory"):
            tr_file = path / doc["trajectory"].get("file", "trajectory.npz")
            tr = load_npz(tr_file, ("timestamps", "poses"))
            trajectory = Trajectory(tr["timestamps"], tr["poses"], source=str(tr_file))
        gt = None
        if load_gt and doc.get("ground_truth"):
            gt_file = path / doc["ground_truth"].get("file", "gt.npz")
            g = load_npz(gt_file, ("times", "poses"), optional=("intensity", "depth", "mask", "flow"))
            gt = GroundTruth(**g)
            gt.validate(str(gt_file), height, width)
        return cls(events=events, camera=camera, trajectory=trajectory, meta=meta, gt=gt, root=path)


def load_npz(path: Path, required: tuple[str, ...], optional: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Read named arrays from an .npz, with errors naming the file and the missing/corrupt field."""
    if not path.is_file():
        raise InputError(path, required[0], "an existing .npz file", "no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            names = set(z.files)
            missing = [k for k in required if k not in names]
            if missing:
                raise InputError(path, missing[0], f"arrays {', '.join(required)}", f"arrays {sorted(names)}")
            return {k: z[k] for k in (*required, *optional) if k in names}
    except InputError:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as e:
        raise InputError(path, "file", "a readable .npz archive (truncated or corrupt?)", str(e)) from None


def _need(d: dict, key: str, where: Path, prefix: str = ""):
    if not isinstance(d, dict) or key not in d or d[key] is None:
        raise InputError(where, prefix + key, "a value")
    return d[key]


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
