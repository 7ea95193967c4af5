"""EventNeRF's dataset layout: read it, and write a fastev scene in it so that EventNeRF runs on it.

Layout (one folder per split; EventNeRF trains on ``train`` and always loads ``validation``)::

    <scene>/<split>/intrinsics/NNNNNN.txt   4 x 4 K (fx 0 cx 0 / 0 fy cy 0 / 0 0 1 0 / 0 0 0 1), optional
                                            5th row "k1 k2 0 0"; one file per pose
    <scene>/<split>/pose/NNNNNN.txt         4 x 4 camera-to-world, OpenCV axes (x right, y down, z forward)
    <scene>/<split>/events/*.npz            x, y, t, p (p in {-1, +1}); EventNeRF's loader takes exactly
                                            one file; several (chunks in name order) are read and joined
    <scene>/<split>/rgb/NNNNNN.png          one image per pose (EventNeRF uses the names as camera keys; zero-byte
                                            placeholder files, or all-black frames, mean no ground truth)

Conventions of EventNeRF's loader (data_loader_split.py, nerf_sample_ray_split.py), and their mapping:
  * Pose i of F is at time ``i / (F - 1) * max(t)``: poses are evenly spaced from t = 0 to the last event.
  * A pixel's ray passes through (u + 0.5, v + 0.5): fastev's principal point is EventNeRF's minus 0.5.
  * Distortion: EventNeRF maps a pixel's normalised coordinates x_d to x_d / (1 + k1 r_d^2 + k2 r_d^4)
    (r_d measured on the distorted point), the reverse direction of OpenCV's model. Reading fits OpenCV
    (k1, k2, k3) to it over the sensor; writing fits EventNeRF's (k1, k2) to fastev's camera. The largest
    disagreement in pixels is kept in the scene's ``extra`` (reading) or returned (writing).
  * The sensor size is not in the files; the loader hard-codes 346 x 260 (DAVIS346). Reading takes
    --width/--height, else the size of the first rgb image that is not a placeholder (training split,
    then test, validation), else 346 x 260. Writing another size warns.
  * Ground-truth images (8-bit PNG): display values v / 255, as fastev's renders and its simulator hold
    intensity and as EventNeRF's metric reads its PNGs (it applies the gamma itself, log(v^2.2 + eps));
    writing stores 255 * I as 3-channel PNGs.
"""

from __future__ import annotations

import os
import shutil
import warnings
from pathlib import Path

import cv2
import numpy as np

from ...errors import InputError
from ..camera import PinholeCamera
from ..scene import GroundTruth, Scene
from ..trajectory import Trajectory, check_rigid
from .base import Clock, ReadOptions, Recording, atomic_folder, read_events, resolve_clock, sensor_size
from .poses import load_npz_any, read_numeric_text

__all__ = [
    "NAME",
    "detect",
    "read",
    "write",
    "parse_intrinsics",
    "intrinsics_rows",
    "EVENTNERF_POSES",
    "EVENTNERF_SENSOR",
]

NAME = "eventnerf"
#: EventNeRF's datasets hold 1001 poses evenly spaced over the recording; writing uses it by default
EVENTNERF_POSES = 1001
#: (width, height) that EventNeRF's loader hard-codes (DAVIS346)
EVENTNERF_SENSOR = (346, 260)
#: views written to "validation" when the scene has no ground truth (EventNeRF always loads that split)
VALIDATION_VIEWS_WITHOUT_GT = 10
#: largest disagreement (pixels) between fastev's camera and the EventNeRF intrinsics written for it
WRITE_TOLERANCE_PX = 0.5
GT_SPLITS = ("test", "validation")
#: reweighting rounds of the minimax distortion fits
MINIMAX_ITERATIONS = 60


# ---------------------------------------------------------------------------------------------- detection
def _split_dir(path: Path, split: str = "train") -> Path | None:
    if (path / split / "pose").is_dir():
        return path / split
    if (path / "pose").is_dir() and (path / "events").is_dir():
        return path
    return None


def detect(path: Path) -> bool:
    return path.is_dir() and _split_dir(path) is not None


# ---------------------------------------------------------------------------------------------- intrinsics
def _sensor_radii(cam: PinholeCamera, step: int = 4) -> np.ndarray:
    """[M] normalised radii of a grid of the sensor's pixels (every ``step`` pixels, plus the corners)."""
    v, u = (a.ravel().astype(np.float64) for a in np.mgrid[0 : cam.height : step, 0 : cam.width : step])
    u = np.concatenate([u, [0, cam.width - 1, 0, cam.width - 1]])
    v = np.concatenate([v, [0, 0, cam.height - 1, cam.height - 1]])
    r = np.sqrt(((u - cam.cx) / cam.fx) ** 2 + ((v - cam.cy) / cam.fy) ** 2)
    return r[r > 1e-9]


def _fit_opencv_radial(k1: float, k2: float, base: PinholeCamera) -> tuple[tuple[float, ...], float]:
    """OpenCV (k1, k2, 0, 0, k3) matching EventNeRF's (k1, k2) over the sensor's pixels (minimax fit
    of the distorted radius); returns it and the worst disagreement in pixels."""
    if k1 == 0 and k2 == 0:
        return (0.0,) * 5, 0.0
    r_d = _sensor_radii(base)
    r_u = r_d / (1 + k1 * r_d**2 + k2 * r_d**4)
    A = r_u[:, None] * np.stack([r_u**2, r_u**4, r_u**6], 1)
    b = r_d - r_u
    w = np.full(len(b), 1.0 / len(b))
    for _ in range(MINIMAX_ITERATIONS):
        c, *_ = np.linalg.lstsq(A * np.sqrt(w)[:, None], b * np.sqrt(w), rcond=None)
        w = _lawson_update(w, A @ c - b)
    err = np.abs(A @ c - b).max() * max(base.fx, base.fy)
    return (float(c[0]), float(c[1]), 0.0, 0.0, float(c[2])), float(err)


def _lawson_update(
    w: np.ndarray,  # [M] current weights, summing to 1
    residual: np.ndarray,  # [M] residuals of the weighted fit
) -> np.ndarray:
    """Lawson's reweighting: iterated weighted least squares converges to the minimax fit."""
    w = w * np.abs(residual)
    total = w.sum()
    return np.maximum(w / total, 1e-15) if total > 0 else np.full(len(w), 1.0 / len(w))


def parse_intrinsics(
    rows: np.ndarray,  # [4, 4] or [5, 4] as in an EventNeRF intrinsics file
    width: int,
    height: int,
    where: str | Path,
) -> PinholeCamera:
    """EventNeRF's K (+ distortion row) -> fastev camera (principal point - 0.5, OpenCV distortion fit)."""
    camera, _ = _parse_intrinsics(rows, width, height, where)
    return camera


def _parse_intrinsics(rows: np.ndarray, width: int, height: int, where: str | Path) -> tuple[PinholeCamera, float]:
    rows = np.asarray(rows, np.float64)
    if rows.shape not in ((4, 4), (5, 4)) or not np.all(np.isfinite(rows)):
        raise InputError(
            where, "intrinsics", "a finite 4 x 4 K, optionally with a 5th row k1 k2 0 0", f"shape {list(rows.shape)}"
        )
    K = rows[:3, :3]
    if abs(K[2, 2] - 1) > 1e-9 or np.any(K[2, :2] != 0) or K[1, 0] != 0 or K[0, 1] != 0:
        raise InputError(where, "intrinsics", "K of the form fx 0 cx / 0 fy cy / 0 0 1", np.array2string(K.ravel()))
    try:
        base = PinholeCamera(K[0, 0], K[1, 1], K[0, 2] - 0.5, K[1, 2] - 0.5, int(width), int(height))
    except InputError as e:
        raise InputError(where, e.field, e.expected, e.got) from None
    k1, k2 = (float(rows[4, 0]), float(rows[4, 1])) if rows.shape[0] == 5 else (0.0, 0.0)
    dist, err = _fit_opencv_radial(k1, k2, base)
    return PinholeCamera(base.fx, base.fy, base.cx, base.cy, base.width, base.height, dist), err


def intrinsics_rows(camera: PinholeCamera) -> tuple[np.ndarray, float]:
    """fastev camera -> ([5, 4] EventNeRF intrinsics, worst disagreement in pixels over the sensor).

    EventNeRF's k1, k2 are fitted to fastev's distortion over a grid of the sensor's pixels
    (Gauss-Newton with Lawson's reweighting: the worst disagreement in pixels is minimised).
    """
    rows = np.zeros((5, 4))
    rows[:4, :4] = np.eye(4)
    rows[0, 0], rows[1, 1] = camera.fx, camera.fy
    rows[0, 2], rows[1, 2] = camera.cx + 0.5, camera.cy + 0.5
    if not camera.distorted:
        return rows, 0.0
    v, u = (a.ravel().astype(np.float64) for a in np.mgrid[0 : camera.height : 4, 0 : camera.width : 4])
    u = np.concatenate([u, [0, camera.width - 1, 0, camera.width - 1]])
    v = np.concatenate([v, [0, 0, camera.height - 1, camera.height - 1]])
    xu, yu = camera.undistort_points(u, v, iterations=50)
    xd, yd = (u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy
    r2 = xd**2 + yd**2
    B = np.stack([r2, r2**2], 1)
    target = np.concatenate([xu * camera.fx, yu * camera.fy])
    k = np.zeros(2)
    w = np.full(len(target), 1.0 / len(target))
    for _ in range(MINIMAX_ITERATIONS):
        scale = 1 + B @ k
        model = np.concatenate([xd / scale * camera.fx, yd / scale * camera.fy])
        J = -np.concatenate([(xd * camera.fx / scale**2)[:, None] * B, (yd * camera.fy / scale**2)[:, None] * B])
        step, *_ = np.linalg.lstsq(J * np.sqrt(w)[:, None], (target - model) * np.sqrt(w), rcond=None)
        k += step
        scale = 1 + B @ k
        w = _lawson_update(w, np.concatenate([xd / scale * camera.fx, yd / scale * camera.fy]) - target)
    scale = 1 + B @ k
    rows[4, 0], rows[4, 1] = k
    err = np.sqrt((xd / scale * camera.fx - xu * camera.fx) ** 2 + (yd / scale * camera.fy - yu * camera.fy) ** 2).max()
    return rows, float(err)


# ---------------------------------------------------------------------------------------------- reading
def _files(d: Path, patterns: tuple[str, ...]) -> list[Path]:
    out: list[Path] = []
    for pat in patterns:
        out.extend(d.glob(pat))
    return sorted(out)


def _read_poses(split: Path) -> tuple[np.ndarray, list[Path]]:
    files = _files(split / "pose", ("*.txt",))
    if not files:
        raise InputError(split / "pose", "pose/*.txt", "one 4 x 4 camera-to-world text file per pose", "no files")
    poses = np.empty((len(files), 4, 4))
    for k, f in enumerate(files):
        rows = read_numeric_text(f, None, "a 4 x 4 camera-to-world matrix")
        if rows.shape != (4, 4):
            raise InputError(f, "pose", "a 4 x 4 camera-to-world matrix", f"{rows.shape[0]} x {rows.shape[1]} numbers")
        poses[k] = rows
        if not np.all(np.isfinite(rows)):
            raise InputError(f, "pose", "finite values", "NaN or inf")
        check_rigid(rows[None], str(f))
    return poses, files


def _read_camera(split: Path, count: int, width: int, height: int) -> tuple[PinholeCamera, float]:
    files = _files(split / "intrinsics", ("*.txt",))
    if len(files) not in (1, count):
        raise InputError(
            split / "intrinsics",
            "intrinsics/*.txt",
            f"one file per pose ({count}) or a single one",
            f"{len(files)} files",
        )
    first = read_numeric_text(files[0], 4, "EventNeRF intrinsics (4 numbers a line)")
    camera, err = _parse_intrinsics(first, width, height, files[0])
    for f in files[1:]:
        rows = read_numeric_text(f, 4, "EventNeRF intrinsics (4 numbers a line)")
        if rows.shape != first.shape or not np.allclose(rows, first, rtol=1e-6, atol=1e-9):
            raise InputError(
                f,
                "intrinsics",
                f"the same intrinsics as {files[0].name} (fastev has one camera per scene)",
                "different values",
            )
    return camera, err


def _read_events(split: Path) -> tuple[dict[str, np.ndarray], Path]:
    files = _files(split / "events", ("*.npz",))
    if not files:
        raise InputError(split / "events", "events/*.npz", "an npz of x, y, t, p", "no files")
    parts = []
    for f in files:
        z = load_npz_any(f)
        missing = [k for k in ("x", "y", "t", "p") if k not in z]
        if missing:
            raise InputError(f, missing[0], "arrays x, y, t, p", f"arrays {sorted(z)}")
        n = len(z["t"])
        for k in ("x", "y", "t", "p"):
            if z[k].ndim != 1 or len(z[k]) != n:
                raise InputError(f, k, f"a 1-D array of length {n} (as t)", f"shape {z[k].shape}")
        parts.append(z)
    where = files[0] if len(files) == 1 else split / "events"
    return {k: np.concatenate([z[k] for z in parts]) for k in ("x", "y", "t", "p")}, where


def _images(split: Path) -> list[Path]:
    return _files(split / "rgb", ("*.png", "*.jpg", "*.PNG", "*.JPG"))


def _placeholder(f: Path) -> bool:
    """An empty image file: EventNeRF's loader reads the rgb folder only for its file names, so
    datasets without frames often hold zero-byte files there."""
    return f.stat().st_size == 0


def _image_size(split: Path) -> tuple[int, int] | None:
    """(width, height) of the first image of ``split``, else of the ground-truth splits beside it (the
    training split often holds placeholders); None if every split holds placeholders only."""
    imgs = [f for d in (split, *(split.parent / n for n in GT_SPLITS)) for f in _images(d) if not _placeholder(f)]
    if not imgs:
        return None
    img = cv2.imread(str(imgs[0]), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(imgs[0], "image", "a readable PNG/JPEG", "unreadable")
    return int(img.shape[1]), int(img.shape[0])


def _read_image(f: Path, width: int, height: int) -> tuple[np.ndarray, np.ndarray | None]:
    """-> ([H, W] or [H, W, 3] float32 linear RGB in [0, 1], [H, W] bool mask from alpha or None)."""
    img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f, "image", "a readable PNG/JPEG", "unreadable")
    if img.shape[:2] != (height, width):
        raise InputError(f, "image", f"{width} x {height} pixels (the sensor)", f"{img.shape[1]} x {img.shape[0]}")
    if img.dtype != np.uint8:
        raise InputError(f, "image", "8-bit pixels", str(img.dtype))
    mask = None
    if img.ndim == 3 and img.shape[2] == 4:
        mask = img[..., 3] >= 128
        img = img[..., :3]
    if img.ndim == 3:
        img = img[..., ::-1]
        if np.array_equal(img[..., 0], img[..., 1]) and np.array_equal(img[..., 0], img[..., 2]):
            img = img[..., 0]
    return (img.astype(np.float32) / 255.0).astype(np.float32), mask


def _read_gt(
    root: Path, camera: PinholeCamera, t_end_raw: float, clock: Clock, width: int, height: int
) -> tuple[GroundTruth | None, str | None]:
    """Ground truth from the first of GT_SPLITS with images that are not all black; view i of V at
    i / (V - 1) * max(t)."""
    for name in GT_SPLITS:
        split = root / name
        imgs = _images(split)
        if not (split / "pose").is_dir() or not imgs:
            continue
        poses, _ = _read_poses(split)
        if len(imgs) != len(poses):
            raise InputError(split / "rgb", "rgb/*.png", f"one image per pose ({len(poses)})", f"{len(imgs)} images")
        empty = [f for f in imgs if _placeholder(f)]
        if len(empty) == len(imgs):
            continue  # zero-byte placeholders: names only, no ground truth
        if empty:
            raise InputError(
                empty[0],
                "image",
                f"images in every file of {split / 'rgb'} or placeholders (zero-byte files) in all of them",
                "an empty file among images",
            )
        if (split / "intrinsics").is_dir():
            other, _ = _read_camera(split, len(poses), width, height)
            if not np.allclose(other.K, camera.K) or not np.allclose(other.distortion, camera.distortion):
                raise InputError(
                    split / "intrinsics", "intrinsics", "the training split's intrinsics", "different values"
                )
        read = [_read_image(f, width, height) for f in imgs]
        if not any(im.any() for im, _ in read):
            continue  # the black stand-in frames written without ground truth carry none
        shapes = {im.shape for im, _ in read}
        if len(shapes) > 1:
            read = [(np.repeat(im[..., None], 3, -1) if im.ndim == 2 else im, m) for im, m in read]
        masks = [m for _, m in read]
        v = len(poses)
        raw = np.linspace(0.0, t_end_raw, v) if v > 1 else np.array([t_end_raw])
        gt = GroundTruth(
            times=clock.seconds(raw),
            poses=poses,
            intensity=np.stack([im for im, _ in read]),
            mask=np.stack(masks) if all(m is not None for m in masks) else None,
        )
        gt.validate(str(split), height, width)
        return gt, name
    return None, None


def read(path: Path, opts: ReadOptions) -> Recording:
    split = _split_dir(path)
    if split is None:
        raise InputError(
            path, "layout", "an EventNeRF scene folder (<scene>/train/{pose,intrinsics,events,rgb}) or one split folder"
        )
    root = split.parent if split != path else path.parent
    poses, _ = _read_poses(split)
    width, height = sensor_size(opts, split, _image_size(split) or EVENTNERF_SENSOR)
    camera, fit_err = _read_camera(split, len(poses), width, height)
    arr, ev_where = _read_events(split)
    clock = resolve_clock(arr["t"], opts.time_unit, ev_where)
    events = read_events(arr["x"], arr["y"], clock.seconds(arr["t"]), arr["p"], width, height, ev_where, opts)
    t_end_raw = float(np.max(arr["t"])) if len(arr["t"]) else 0.0
    f = len(poses)
    if f > 1 and t_end_raw <= 0:
        raise InputError(
            ev_where, "t", "events after t = 0 (EventNeRF spaces poses over [0, max t])", f"max t = {t_end_raw}"
        )
    raw_times = np.linspace(0.0, t_end_raw, f) if f > 1 else np.array([t_end_raw])
    trajectory = Trajectory(clock.seconds(raw_times), poses, source=str(split / "pose"))
    gt, gt_split = _read_gt(root, camera, t_end_raw, clock, width, height)
    extra = {"time_unit": clock.unit, "eventnerf_split": split.name, "eventnerf_distortion_fit_px": fit_err}
    if gt_split:
        extra["eventnerf_gt_split"] = gt_split
    return Recording(
        events=events,
        camera=camera,
        trajectory=trajectory,
        gt=gt,
        time_origin_s=clock.origin_s,
        name=root.name,
        extra=extra,
    )


# ---------------------------------------------------------------------------------------------- writing
def _write_split(
    d: Path,
    poses: np.ndarray,
    rows: np.ndarray,
    images: np.ndarray | None,
    events_file: Path | None,
    events: dict[str, np.ndarray] | None,
    height: int,
    width: int,
) -> Path:
    """One split folder; ``images`` [V, H, W, 3] uint8 RGB (None: black frames, names only)."""
    for sub in ("intrinsics", "pose", "events", "rgb"):
        (d / sub).mkdir(parents=True)
    text_k = "\n".join(" ".join(f"{v:.10g}" for v in r) for r in rows) + "\n"
    black = np.zeros((height, width, 3), np.uint8)
    for i, P in enumerate(poses):
        (d / "intrinsics" / f"{i:06d}.txt").write_text(text_k)
        (d / "pose" / f"{i:06d}.txt").write_text("\n".join(" ".join(f"{v:.17g}" for v in r) for r in P) + "\n")
        img = black if images is None else images[i][..., ::-1]
        if not cv2.imwrite(str(d / "rgb" / f"{i:06d}.png"), img):
            raise OSError(f"{d / 'rgb'}: OpenCV could not write image {i}")
    target = d / "events" / "events.npz"
    if events is not None:
        np.savez(target, **events)
    else:
        try:
            os.link(events_file, target)
        except OSError:
            shutil.copyfile(events_file, target)
    return target


def _gt_images(gt: GroundTruth) -> np.ndarray:
    """[V, H, W, 3] uint8 RGB from the ground truth's display values."""
    im = np.clip(gt.intensity, 0.0, 1.0)
    im = np.round(im * 255.0).astype(np.uint8)
    return np.repeat(im[..., None], 3, -1) if im.ndim == 3 else im


def write(scene: Scene, dst: str | Path, *, n_poses: int | None = None, overwrite: bool = False) -> dict:
    """Write ``scene`` as an EventNeRF dataset folder ``dst`` (atomically). Returns what was written.

    ``n_poses``: poses of the training split, evenly spaced from the first to the last event
    (None: EVENTNERF_POSES). "validation" and "test" hold the ground-truth views with their images
    when the scene has ground-truth intensity; without it, "validation" holds
    VALIDATION_VIEWS_WITHOUT_GT of the training poses (black images) and "test" is left out.
    """
    traj = scene.require_poses("EventNeRF export")
    ev = scene.events
    f = EVENTNERF_POSES if n_poses is None else int(n_poses)
    if f < 2:
        raise InputError("options", "n_poses", "at least 2 poses", str(f))
    if len(ev) < 2 or ev.duration <= 0:
        raise InputError(
            ev.source,
            "t",
            "events spanning a positive time (EventNeRF spaces poses over it)",
            f"{len(ev)} events over {ev.duration} s",
        )
    rows, err = intrinsics_rows(scene.camera)
    if err > WRITE_TOLERANCE_PX:
        raise InputError(
            "camera",
            "distortion",
            f"a distortion that EventNeRF's k1, k2 reproduce within {WRITE_TOLERANCE_PX} px",
            f"{err:.3f} px worst disagreement",
        )
    if (ev.width, ev.height) != EVENTNERF_SENSOR:
        warnings.warn(
            f"EventNeRF's loader hard-codes a {EVENTNERF_SENSOR[0]} x {EVENTNERF_SENSOR[1]} sensor "
            f"(data_loader_split.py: H, W = 260, 346); this scene is {ev.width} x {ev.height}: "
            "set H, W there to match",
            stacklevel=2,
        )
    t0 = ev.t_start
    times = t0 + np.linspace(0.0, 1.0, f) * ev.duration
    poses = traj.interpolate(times)
    events = {"x": ev.x, "y": ev.y, "t": ev.t - t0, "p": ev.p}
    gt = scene.gt if scene.gt is not None and scene.gt.intensity is not None else None
    with atomic_folder(dst, overwrite) as tmp:
        ev_file = _write_split(tmp / "train", poses, rows, None, None, events, ev.height, ev.width)
        if gt is not None:
            images = _gt_images(gt)
            for split in GT_SPLITS:
                _write_split(tmp / split, gt.poses, rows, images, ev_file, None, ev.height, ev.width)
        else:
            pick = np.unique(np.linspace(0, f - 1, VALIDATION_VIEWS_WITHOUT_GT).round().astype(int))
            _write_split(tmp / "validation", poses[pick], rows, None, ev_file, None, ev.height, ev.width)
    return {
        "path": str(dst),
        "poses": f,
        "t0_s": t0,
        "span_s": ev.duration,
        "events": len(ev),
        "gt_views": 0 if gt is None else len(gt),
        "distortion_fit_px": err,
    }
