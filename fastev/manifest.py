"""A batch manifest (``fastev batch MANIFEST``): a YAML list of entries, one scene's pipeline each.

Each entry is a mapping::

    - name: lego                       # the run folder's name under OUT/runs (letters, digits, . _ -)
      scene: scenes/lego               # a fastev scene folder ...
      presets: [synthetic]             # presets as `fastev train --preset` takes them (optional)
      overrides: [train.steps=3000]    # KEY=VALUE as `fastev train` takes them (optional; `steps=3000`
                                       # means train.steps=3000)
    - name: rec1
      source: recordings/rec1.aedat4   # ... or a recording, converted into OUT/scenes/NAME first
      convert: {poses: rec1_poses.txt, intrinsics: rec1_K.txt}   # `fastev convert` options (optional)

Relative paths are relative to the manifest's folder. Every entry is checked before any work starts
(:func:`read_manifest`); all the problems found are raised together as one :class:`ManifestError`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from .config import load_config
from .errors import InputError

__all__ = ["BatchEntry", "ManifestError", "read_manifest", "entry_config", "CONVERT_OPTIONS"]

ENTRY_KEYS = ("name", "scene", "source", "convert", "presets", "overrides")
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")

# `fastev convert` options an entry's `convert` mapping takes: name -> what it must be
CONVERT_OPTIONS = {
    "format": "a readable format name",
    "poses": "a pose file",
    "intrinsics": "an intrinsics file",
    "width": "an integer >= 1 (pixels)",
    "height": "an integer >= 1 (pixels)",
    "contrast_threshold": "a number > 0",
    "aabb": "six finite numbers XMIN YMIN ZMIN XMAX YMAX ZMAX, each min below its max",
    "color": "mono or bayer_rggb",
    "scene_name": "text (the scene's name; default: from the input)",
    "time_unit": "auto, s, ms, us or ns",
    "h5_dataset": "text (a dataset of a PAEv3d event.h5)",
    "sort": "true or false",
    "trim_to_poses": "true or false",
    "drop_hot_pixels": "true (the default factor) or a factor > 1",
    "filter_noise_ms": "a time window in ms > 0",
}


class ManifestError(InputError):
    """Every problem of a manifest at once (``errors``, each an InputError naming the manifest, the
    entry and the field); its own where / field / expected are the first one's."""

    def __init__(self, errors: list[InputError]):
        first = errors[0]
        super().__init__(first.where, first.field, first.expected, first.got)
        self.errors = errors
        self.args = ("\n".join(str(e) for e in errors) + (f"\n({len(errors)} problems)" if len(errors) > 1 else ""),)

    def __reduce__(self):
        return type(self), (self.errors,)


@dataclass(frozen=True)
class BatchEntry:
    """One checked manifest entry: a scene folder (``scene``) or a recording to convert (``source``
    with ``convert`` keyword arguments of :func:`fastev.scene.convert.convert`), and its settings."""

    index: int
    name: str
    scene: str | None  # absolute path of a scene folder, or None with a source
    source: str | None  # absolute path of a recording, or None
    convert: dict = field(default_factory=dict)  # convert() keyword arguments (absolute paths)
    presets: tuple[str, ...] = ()
    overrides: tuple[str, ...] = ()

    def label(self) -> str:
        """How errors name the entry: ``entries[3] (lego)``."""
        return f"entries[{self.index}] ({self.name})"

    def settings(self) -> dict:
        """What defines the entry's results (a finished run is kept only while these stay the same)."""
        return {
            "scene": self.scene,
            "source": self.source,
            "convert": dict(self.convert),
            "presets": list(self.presets),
            "overrides": list(self.overrides),
        }


def entry_config(entry: BatchEntry) -> dict:
    """The full config of an entry's run (defaults, its presets, its overrides), as `fastev train` builds it."""
    return load_config(entry.presets, entry.overrides)


def read_manifest(path: str | Path) -> list[BatchEntry]:
    """The checked entries of the manifest at ``path``; a ManifestError listing every problem (the
    file, the entry's index and name, the field, what was expected) when there is any."""
    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise InputError(path, "yaml", "valid YAML (a list of entries)", " ".join(str(e).split())) from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(path, "file", "a readable manifest file (YAML)", str(e)) from None
    if not isinstance(doc, list) or not doc:
        raise InputError(
            path,
            "top level",
            "a non-empty YAML list of entries (each with a name and a scene or source)",
            "an empty file" if doc is None else type(doc).__name__,
        )
    entries, errors, seen = [], [], {}
    for i, raw in enumerate(doc):
        try:
            entry = _read_entry(raw, i, path)
        except InputError as e:
            errors.append(e)
            continue
        if entry.name in seen:
            errors.append(
                InputError(
                    path,
                    f"{entry.label()}.name",
                    f"a name no other entry has (entries[{seen[entry.name]}] has it; it names the run folder)",
                    repr(entry.name),
                )
            )
            continue
        seen[entry.name] = i
        entries.append(entry)
    if errors:
        raise ManifestError(errors)
    return entries


def _read_entry(raw: Any, i: int, manifest: Path) -> BatchEntry:
    where = f"entries[{i}]"
    if not isinstance(raw, dict):
        raise InputError(manifest, where, f"a mapping with {', '.join(ENTRY_KEYS)}", repr(raw))
    name = raw.get("name")
    if isinstance(name, str) and _NAME.fullmatch(name):
        where = f"entries[{i}] ({name})"
    else:
        raise InputError(
            manifest,
            f"{where}.name",
            "a name of letters, digits, '.', '_' and '-' (the run folder's name), starting with a letter or digit",
            repr(name),
        )
    for k in raw:
        if k not in ENTRY_KEYS:
            raise InputError(
                manifest, f"{where}.{k}", f"one of the entry keys {', '.join(ENTRY_KEYS)}", "an unknown key"
            )
    root = manifest.resolve().parent
    if (raw.get("scene") is None) == (raw.get("source") is None):
        raise InputError(
            manifest,
            f"{where}.scene/source",
            "exactly one of scene (a fastev scene folder) and source (a recording to convert)",
            "both" if raw.get("scene") is not None else "neither",
        )
    scene = source = None
    convert: dict = {}
    if raw.get("scene") is not None:
        if raw.get("convert") is not None:
            raise InputError(
                manifest,
                f"{where}.convert",
                "no convert options with a scene folder (they go with source)",
                repr(raw["convert"]),
            )
        scene = _path(raw["scene"], root, manifest, f"{where}.scene")
        _check_scene_folder(Path(scene), manifest, f"{where}.scene")
    else:
        source = _path(raw["source"], root, manifest, f"{where}.source")
        if not Path(source).exists():
            raise InputError(manifest, f"{where}.source", "an existing recording (file or folder)", source)
        convert = _convert_options(raw.get("convert"), root, manifest, f"{where}.convert")
    presets = _texts(raw.get("presets"), manifest, f"{where}.presets", "preset names (or YAML files)")
    presets = tuple(p if not Path(p).suffix else _path(p, root, manifest, f"{where}.presets") for p in presets)
    overrides = _texts(raw.get("overrides"), manifest, f"{where}.overrides", "KEY=VALUE overrides")
    for o in overrides:
        if "=" not in o:
            raise InputError(manifest, f"{where}.overrides", "KEY=VALUE overrides, e.g. train.steps=2000", repr(o))
    # as `fastev train`: a key without a stage is a train setting
    overrides = tuple(o if "." in o.split("=", 1)[0] else f"train.{o}" for o in overrides)
    entry = BatchEntry(i, name, scene, source, convert, presets, overrides)
    _check_settings(entry, manifest)
    return entry


def _path(v: Any, root: Path, manifest: Path, where: str) -> str:
    if not isinstance(v, str) or not v.strip():
        raise InputError(manifest, where, "a path (relative to the manifest's folder, or absolute)", repr(v))
    p = Path(v).expanduser()
    return str((p if p.is_absolute() else root / p).resolve())


def _check_scene_folder(path: Path, manifest: Path, where: str) -> None:
    """A fastev scene folder's scene.yaml is there and says so (the full checks run in the entry's task,
    where a bad scene fails that entry only)."""
    meta = path / "scene.yaml"
    try:
        doc = yaml.safe_load(meta.read_text()) if meta.is_file() else None
    except (yaml.YAMLError, OSError, UnicodeDecodeError):
        doc = None
    if not isinstance(doc, dict) or doc.get("format") != "fastev-scene":
        got = (
            "no such folder"
            if not path.exists()
            else ("no scene.yaml in it" if not meta.is_file() else "a scene.yaml that is not a fastev scene's")
        )
        raise InputError(
            manifest,
            where,
            "a fastev scene folder (fastev simulate / fastev convert; a recording goes under source)",
            f"{path}: {got}",
        )


def _texts(v: Any, manifest: Path, where: str, what: str) -> tuple[str, ...]:
    if v is None:
        return ()
    if isinstance(v, str):
        v = [v]
    if not isinstance(v, list) or not all(isinstance(x, str) and x.strip() for x in v):
        raise InputError(manifest, where, f"a list of {what}", repr(v))
    return tuple(x.strip() for x in v)


def _convert_options(v: Any, root: Path, manifest: Path, where: str) -> dict:
    """``convert`` of an entry -> keyword arguments of :func:`fastev.scene.convert.convert`."""
    from .scene.formats import READABLE
    from .scene.formats.base import TIME_UNITS
    from .scene.hot_pixels import DEFAULT_FACTOR

    if v is None:
        return {}
    if not isinstance(v, dict):
        raise InputError(manifest, where, f"a mapping of convert options ({', '.join(CONVERT_OPTIONS)})", repr(v))
    out: dict = {}
    for k, val in v.items():
        key = f"{where}.{k}"
        if k not in CONVERT_OPTIONS:
            raise InputError(
                manifest, key, f"one of the convert options {', '.join(CONVERT_OPTIONS)}", "an unknown key"
            )
        want = CONVERT_OPTIONS[k]
        number = isinstance(val, (int, float)) and not isinstance(val, bool) and math.isfinite(val)
        if k in ("poses", "intrinsics"):
            p = _path(val, root, manifest, key)
            if not Path(p).is_file():
                raise InputError(manifest, key, f"{want} that exists", p)
            out[k] = p
        elif k == "format":
            if val not in READABLE:
                raise InputError(manifest, key, f"one of {', '.join(READABLE)}", repr(val))
            out[k] = val
        elif k in ("width", "height"):
            if not (number and float(val).is_integer() and val >= 1):
                raise InputError(manifest, key, want, repr(val))
            out[k] = int(val)
        elif k == "contrast_threshold":
            if not (number and val > 0):
                raise InputError(manifest, key, want, repr(val))
            out[k] = float(val)
        elif k == "aabb":
            ok = (
                isinstance(val, list)
                and len(val) == 6
                and all(isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a) for a in val)
                and all(a < b for a, b in zip(val[:3], val[3:]))
            )
            if not ok:
                raise InputError(manifest, key, want, repr(val))
            out[k] = tuple(float(a) for a in val)
        elif k == "color":
            if val not in ("mono", "bayer_rggb"):
                raise InputError(manifest, key, want, repr(val))
            out[k] = val
        elif k == "time_unit":
            if val != "auto" and val not in TIME_UNITS:
                raise InputError(manifest, key, want, repr(val))
            out[k] = val
        elif k in ("scene_name", "h5_dataset"):
            if not isinstance(val, str) or not val:
                raise InputError(manifest, key, want, repr(val))
            out["name" if k == "scene_name" else k] = val
        elif k in ("sort", "trim_to_poses"):
            if not isinstance(val, bool):
                raise InputError(manifest, key, want, repr(val))
            out[k] = val
        elif k == "drop_hot_pixels":
            if val is True:
                out["hot_pixel_factor"] = DEFAULT_FACTOR
            elif number and val > 1:
                out["hot_pixel_factor"] = float(val)
            elif val is not False:
                raise InputError(manifest, key, want, repr(val))
        elif k == "filter_noise_ms":
            if not (number and val > 0):
                raise InputError(manifest, key, want, repr(val))
            out["noise_filter_s"] = float(val) / 1e3
    return out


def _check_settings(entry: BatchEntry, manifest: Path) -> None:
    """The checks `fastev train`, `eval` and `render` apply to their settings, for this entry's config,
    re-raised naming the manifest and the entry."""
    from .train.run_folder import check_train_config

    try:
        cfg = entry_config(entry)  # every stage's settings checked (load_config)
        check_train_config(cfg["train"], "config")
    except InputError as e:
        part = "presets" if e.field == "preset" or (e.where not in (None, "config", "command line")) else "overrides"
        raise InputError(
            manifest,
            f"{entry.label()}.{part}: {e.field}",
            e.expected,
            e.got if e.where in (None, "config", "command line") else f"{e.got} ({e.where})",
        ) from None
