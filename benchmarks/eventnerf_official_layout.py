"""A fastev scene laid out for EventNeRF's released code, and the config file it reads.

Used by benchmarks/eventnerf_official.py. The scene is exported with fastev's EventNeRF writer (what
``fastev convert SCENE DST --to eventnerf`` runs), then fitted to what EventNeRF's loader assumes:

* its data_loader_split.py hard-codes the sensor (``H, W = 260, 346``): a scene of another size is
  refused, naming that line;
* every camera lies inside the unit sphere (NeRF++'s normalisation, which its datasets come with;
  ``intersect_sphere`` raises otherwise): the poses are moved into the sphere fastev's MLP baseline
  uses (``fastev.sphere.scene_sphere``), a translation and a scale, so the images are the same;
* "validation" holds at least 3 views (the loader drops the first 1 + winsize views of a split that
  is not cycled, and training renders one validation view at its first step);
* two more splits, "curve" and "eval", hold the ground-truth views that ``fastev bench speed`` scores
  (its curve views and its evaluation views), named by their index in the scene's gt.npz.

The config file is the user's own template (configs/nerf/lego.txt of their checkout) with the keys
of this run replaced: nothing of EventNeRF's is copied into fastev.
"""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import numpy as np

from fastev.errors import InputError
from fastev.scene import Scene
from fastev.scene.formats.eventnerf import VALIDATION_VIEWS_WITHOUT_GT
from fastev.sphere import scene_sphere

__all__ = [
    "LOADER_FILE",
    "MIN_VALIDATION_VIEWS",
    "checkout_sensor",
    "check_sensor",
    "curve_views",
    "eval_views",
    "lay_out",
    "config_text",
    "parse_config",
]

#: the file of EventNeRF's checkout that hard-codes the sensor size
LOADER_FILE = "data_loader_split.py"
#: views the loader needs in "validation": it drops the first 1 + winsize (1 there) and renders one
MIN_VALIDATION_VIEWS = 3
_SENSOR_LINE = re.compile(r"^\s*H\s*,\s*W\s*=\s*(\d+)\s*,\s*(\d+)\s*$", re.MULTILINE)
_CONFIG_LINE = re.compile(r"^(\s*)([A-Za-z_]\w*)(\s*[=:]\s*)(.*?)\s*$")


def checkout_sensor(checkout: Path) -> tuple[int, int]:
    """(width, height) that ``checkout``'s data_loader_split.py hard-codes (its ``H, W = 260, 346``)."""
    path = checkout / LOADER_FILE
    if not path.is_file():
        raise InputError(checkout, LOADER_FILE, "a checkout of EventNeRF's code (its data_loader_split.py)", "absent")
    found = _SENSOR_LINE.findall(path.read_text())
    if len(found) != 1:
        raise InputError(path, "H, W", "one line 'H, W = <height>, <width>' (the sensor size)", f"{len(found)} lines")
    h, w = (int(v) for v in found[0])
    return w, h


def check_sensor(checkout: Path, scene: Scene) -> None:
    """An InputError when the scene's sensor is not the size ``checkout``'s loader hard-codes."""
    w, h = checkout_sensor(checkout)
    if (scene.camera.width, scene.camera.height) != (w, h):
        raise InputError(
            scene.root,
            "sensor",
            f"{w} x {h} pixels, the size {checkout / LOADER_FILE} hard-codes (H, W = {h}, {w}); for another "
            f"sensor that line of a checkout of one's own must read H, W = {scene.camera.height}, "
            f"{scene.camera.width}",
            f"{scene.camera.width} x {scene.camera.height}",
        )


def curve_views(n_gt: int, count: int) -> list[int]:
    """The ground-truth views of ``fastev bench speed``'s curve points (evenly spaced, as its _Curve)."""
    return [int(i) for i in np.linspace(0, n_gt - 1, min(count, n_gt)).round().astype(int)]


def eval_views(n_gt: int, count: int | None) -> list[int]:
    """The ground-truth views of its final evaluation (the first ``count``, as evaluate_run's max_views)."""
    return list(range(n_gt if count is None else min(n_gt, int(count))))


def _pose_files(split: Path) -> list[Path]:
    return sorted((split / "pose").glob("*.txt"))


def _normalise_poses(
    split: Path,
    centre: np.ndarray,  # [3] metres, the sphere's centre
    radius: float,  # metres
) -> None:
    """Rewrite the split's camera-to-world poses in the unit sphere's frame (x -> (x - centre) / radius)."""
    for f in _pose_files(split):
        P = np.loadtxt(f).reshape(4, 4)
        P[:3, 3] = (P[:3, 3] - centre) / radius
        inside = float(np.linalg.norm(P[:3, 3]))
        if inside >= 1.0:
            raise InputError(
                f,
                "pose",
                "a camera inside the scene's sphere (EventNeRF's rays start at the camera and end where they "
                "leave it; set train.mlp.sphere to one holding every view)",
                f"{inside:.4g} radii from its centre",
            )
        f.write_text("\n".join(" ".join(f"{v:.17g}" for v in r) for r in P) + "\n")


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def _subset_split(src: Path, dst: Path, views: list[int]) -> None:
    """Split ``dst`` holding ``views`` of ``src`` (files of the same names) and its events file."""
    names = {sub: sorted((src / sub).iterdir()) for sub in ("pose", "intrinsics", "rgb")}
    for sub, files in names.items():
        for i in views:
            _link(files[i], dst / sub / files[i].name)
    (events,) = sorted((src / "events").glob("*.npz"))
    _link(events, dst / "events" / events.name)


def lay_out(
    exported: Path,
    scene: Scene,
    sphere_setting,  # train.mlp.sphere: None or [cx, cy, cz, radius] metres
    curve: list[int],
    final: list[int],
) -> dict:
    """Fit the EventNeRF export ``exported`` (its train / validation / test splits) to EventNeRF's loader,
    in place. Returns what was done: the sphere, the views of each split."""
    centre, radius = scene_sphere(scene.meta.aabb, scene.require_poses().centres, sphere_setting)
    splits = [d for d in sorted(exported.iterdir()) if (d / "pose").is_dir()]
    for split in splits:
        _normalise_poses(split, np.asarray(centre), radius)
    validation = exported / "validation"
    if len(_pose_files(validation)) < MIN_VALIDATION_VIEWS:
        shutil.rmtree(validation)
        n = len(_pose_files(exported / "train"))
        pick = np.unique(np.linspace(0, n - 1, VALIDATION_VIEWS_WITHOUT_GT).round().astype(int))
        _subset_split(exported / "train", validation, [int(i) for i in pick])
    _subset_split(exported / "test", exported / "curve", curve)
    _subset_split(exported / "test", exported / "eval", final)
    return {
        "sphere": {"centre": list(centre), "radius": radius},
        "validation_views": len(_pose_files(validation)),
        "curve_views": curve,
        "eval_views": final,
    }


def parse_config(text: str) -> dict[str, str]:
    """The ``key = value`` lines of a configargparse file (later lines win, as there)."""
    out = {}
    for line in text.splitlines():
        m = _CONFIG_LINE.match(line)
        if m and not line.lstrip().startswith("#"):
            out[m.group(2)] = m.group(4)
    return out


def config_text(template: str, settings: dict[str, object]) -> str:
    """``template`` (a configargparse file) with each key of ``settings`` set: its line replaced where the
    template has the key, appended otherwise. Booleans are written True / False, as EventNeRF's str2bool
    reads them."""
    values = {k: ("True" if v else "False") if isinstance(v, bool) else str(v) for k, v in settings.items()}
    lines, done = [], set()
    for line in template.splitlines():
        m = _CONFIG_LINE.match(line)
        if m and not line.lstrip().startswith("#") and m.group(2) in values:
            lines.append(f"{m.group(1)}{m.group(2)}{m.group(3)}{values[m.group(2)]}")
            done.add(m.group(2))
        else:
            lines.append(line)
    rest = [f"{k} = {v}" for k, v in values.items() if k not in done]
    if rest:
        lines += ["", "### SET BY benchmarks/eventnerf_official.py", *rest]
    return "\n".join(lines) + "\n"
