"""Configuration: every default lives once, in the YAML files of ``configs/``.

``configs/<stage>.yaml`` holds the defaults of one stage (``simulate``, ``priors``, ``train``, ...)
and is loaded under that key. ``configs/presets/<name>.yaml`` holds partial overrides (a preset:
``synthetic``, ``real``, ``mlp``, the ablations); a user's YAML file works the same way. Command
line overrides are ``key.sub=value`` strings, the value parsed as YAML. A key that no default
file defines is an error (a typo never passes silently).
"""
from __future__ import annotations

import copy
from importlib import resources
from pathlib import Path
from typing import Any, Iterable

import yaml

from .errors import InputError

__all__ = ["load_config", "load_defaults", "merge", "apply_overrides", "preset_names", "config_dir"]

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
        if isinstance(out[k], dict) and out[k] and isinstance(v, dict):
            out[k] = merge(out[k], v, where, full + ".")
        else:
            out[k] = copy.deepcopy(v)
    return out


def apply_overrides(cfg: dict, overrides: Iterable[str]) -> dict:
    """Apply ``a.b.c=value`` overrides (value parsed as YAML: 1e-3, true, [1, 2], text)."""
    for item in overrides:
        if "=" not in item:
            raise InputError("command line", item, "an override of the form key.sub=value")
        key, raw = item.split("=", 1)
        try:
            value = yaml.safe_load(raw)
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
