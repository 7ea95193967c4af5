"""Configuration: every default lives once, in the YAML files of ``configs/``.

``configs/<stage>.yaml`` holds the defaults of one stage (``simulate``, ``priors``, ``train``, ...)
and is loaded under that key. ``configs/presets/<name>.yaml`` holds partial overrides (a preset:
``synthetic``, ``real``, ``mlp``, the ablations); a user's YAML file works the same way. Command
line overrides are ``key.sub=value`` strings, the value parsed as YAML. A key that no default
file defines is an error (a typo never passes silently).
"""

from __future__ import annotations

import copy
import math
import re
from collections.abc import Iterable
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from .errors import InputError

__all__ = ["check_ranges", "load_config", "load_defaults", "merge", "apply_overrides", "preset_names", "config_dir"]

STAGES = ("simulate", "priors", "train", "eval", "render", "bench")


def config_dir() -> Path:
    """The folder holding the default YAML files (``configs/`` of the repository / package)."""
    return Path(str(resources.files("fastev.configs")))


def _read_yaml(path: Path) -> dict:
    try:
        doc = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise InputError(path, "yaml", "valid YAML", str(e).splitlines()[0]) from None
    except OSError as e:
        raise InputError(path, "file", "a readable YAML file", str(e)) from None
    if not isinstance(doc, dict):
        raise InputError(path, "top level", "a mapping of stage -> settings", type(doc).__name__)
    return doc


def load_defaults() -> dict:
    """All stages' defaults: {stage: settings} for each ``configs/<stage>.yaml`` that exists."""
    out = {}
    for stage in STAGES:
        p = config_dir() / f"{stage}.yaml"
        if p.is_file():
            out[stage] = _read_yaml(p)
    return out


def preset_names() -> list[str]:
    d = config_dir() / "presets"
    return sorted(p.stem for p in d.glob("*.yaml")) if d.is_dir() else []


def merge(base: dict, update: dict, where: str, path: str = "") -> dict:
    """Deep-merge ``update`` into a copy of ``base``; keys absent from ``base`` are an error.

    Keys whose default is an empty mapping ``{}`` accept any sub-keys (free-form sections).
    """
    out = copy.deepcopy(base)
    for k, v in update.items():
        full = f"{path}{k}"
        if k not in out:
            near = ", ".join(sorted(map(str, out))[:12])
            raise InputError(where, full, f"a known setting (known here: {near})", "unknown key")
        if isinstance(out[k], dict) and out[k]:
            if not isinstance(v, dict):
                raise InputError(
                    where, full, f"a mapping of settings ({', '.join(sorted(map(str, out[k]))[:8])})", repr(v)
                )
            out[k] = merge(out[k], v, where, full + ".")
        else:
            out[k] = _checked_leaf(out[k], copy.deepcopy(v), where, full)
    return out


def _checked_leaf(default: Any, value: Any, where: str, key: str) -> Any:
    """``value`` for a setting whose default is ``default``, checked against the default's kind: a
    number for a number (an integral float becomes an int where the default is one; seconds, keys
    ending in ``_s``, may be fractional), a bool for a bool, text (or true / false) for text, a list
    for a list; null anywhere (the stage says whether it may be null); never NaN or infinity.
    A default of null (or an empty mapping) takes any kind; text that reads as a number is one
    unless the default is text."""
    if isinstance(value, str) and not isinstance(default, str) and _NUMBER.fullmatch(value.strip()):
        value = float(value)  # 1e-3, 5e3, nan: YAML 1.1 reads them as text (command line and files alike)
    if isinstance(value, float) and not math.isfinite(value):
        raise InputError(where, key, "a finite number", repr(value))
    if value is None or default is None or (isinstance(default, dict) and not default):
        return value
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    if isinstance(default, bool):
        ok, want = isinstance(value, bool), "true or false"
    elif isinstance(default, int):
        if number and isinstance(value, float) and value.is_integer():
            value = int(value)
        ok = number and (isinstance(value, int) or key.endswith("_s"))
        want = "a number of seconds" if key.endswith("_s") else "an integer"
    elif isinstance(default, float):
        ok, want = number, "a number"
        value = float(value) if ok else value
    elif isinstance(default, str):
        ok, want = isinstance(value, (str, bool)), f"text (the default is {default!r})"
    elif isinstance(default, list):
        ok, want = isinstance(value, list), f"a list (the default is {default!r})"
    else:
        ok, want = True, ""
    if not ok:
        raise InputError(where, key, want, repr(value))
    return value


_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?|[+-]?(nan|inf|infinity)", re.IGNORECASE)


def apply_overrides(cfg: dict, overrides: Iterable[str]) -> dict:
    """Apply ``a.b.c=value`` overrides (value parsed as YAML, numbers such as 1e-3 as numbers: true, [1, 2], text)."""
    for item in overrides:
        if "=" not in item:
            raise InputError("command line", item, "an override of the form key.sub=value")
        key, raw = item.split("=", 1)
        try:
            value = yaml.safe_load(raw)  # numbers YAML leaves as text become numbers in merge
        except yaml.YAMLError:
            value = raw
        nested: Any = value
        for part in reversed(key.strip().split(".")):
            nested = {part: nested}
        cfg = merge(cfg, nested, "command line")
    return cfg


def load_config(presets: Iterable[str | Path] = (), overrides: Iterable[str] = ()) -> dict:
    """Defaults, then each preset (a name in ``configs/presets`` or a YAML path), then overrides."""
    cfg = load_defaults()
    for preset in presets:
        p = Path(preset)
        if not p.suffix:
            p = config_dir() / "presets" / f"{preset}.yaml"
            if not p.is_file():
                raise InputError(p, "preset", f"one of {preset_names()}", repr(str(preset)))
        cfg = merge(cfg, _read_yaml(p), str(p))
    return apply_overrides(cfg, overrides)


def check_ranges(settings: dict, stage: str, ranges: Iterable[tuple[str, float, bool, bool]]) -> None:
    """An InputError naming the first of ``ranges`` that ``settings`` (one stage's) breaks. Each range is
    (dotted key under the stage, smallest allowed value, whether that value itself is allowed, whether
    null is allowed)."""
    for key, low, inclusive, nullable in ranges:
        v: Any = settings
        for part in key.split("."):
            v = v[part]
        if v is None and nullable:
            continue
        number = isinstance(v, (int, float)) and not isinstance(v, bool)
        if not number or not (v >= low if inclusive else v > low):
            want = f"a number {'>=' if inclusive else '>'} {low}" + (" or null" if nullable else "")
            raise InputError("config", f"{stage}.{key}", want, repr(v))
