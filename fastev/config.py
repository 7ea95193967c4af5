"""Configuration: every default lives once, in the YAML files of ``configs/``.

``configs/<stage>.yaml`` holds the defaults of one stage (``simulate``, ``priors``, ``train``, ...)
and is loaded under that key. ``configs/presets/<name>.yaml`` holds partial overrides (a preset:
``synthetic``, ``real``, ``mlp``, the ablations); a user's YAML file works the same way. Command
line overrides are ``key.sub=value`` strings, the value parsed as YAML. A key that no default
file defines is an error (a typo never passes silently). Each stage's settings are typed
(``fastev.settings``: :class:`Config`), checked once where they are built, and every value's source (a
YAML file, "command line") is recorded so that an error names it.
"""

from __future__ import annotations

import copy
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from .errors import InputError
from .settings.core import _where, build, to_dict
from .settings.priors import CMaxSettings
from .settings.stages import BenchSettings, EvalSettings, RenderSettings
from .settings.train import TrainSettings

__all__ = [
    "Config",
    "ConfigDict",
    "load_config",
    "load_settings",
    "load_defaults",
    "merge",
    "merged_config",
    "apply_overrides",
    "preset_names",
    "config_dir",
    "stage_settings",
]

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


class ConfigDict(dict):
    """The merged configuration ({stage: settings mapping}) and, in ``sources``, where each value came from:
    dotted key ("train.sampling.rays_per_step") -> a YAML file's path or "command line"."""

    def __init__(self, data: dict = (), sources: dict[str, str] | None = None):
        super().__init__(data)
        self.sources: dict[str, str] = dict(sources or {})


# written as the plain mapping it is (RUN/config.yaml, a scene's recorded config)
yaml.SafeDumper.add_representer(ConfigDict, lambda dumper, d: dumper.represent_dict(dict(d)))


def merge(base: dict, update: dict, where: str, path: str = "", sources: dict[str, str] | None = None) -> dict:
    """Deep-merge ``update`` into a copy of ``base``; keys absent from ``base`` are an error.

    Keys whose default is an empty mapping ``{}`` accept any sub-keys (free-form sections). ``sources``:
    gets ``where`` for the dotted key of every value ``update`` sets. The values' kinds and ranges are the
    typed settings' to check (:func:`load_settings`).
    """
    out = copy.deepcopy(dict(base))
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
            out[k] = merge(out[k], v, where, full + ".", sources)
        else:
            out[k] = copy.deepcopy(v)
            if sources is not None:
                for old in [s for s in sources if s.startswith(full + ".")]:
                    del sources[old]  # a mapping set whole: its old entries' sources go with them
                sources[full] = where
    return out


def apply_overrides(cfg: dict, overrides: Iterable[str]) -> dict:
    """Apply ``a.b.c=value`` overrides (value parsed as YAML: true, [1, 2], text; numbers such as 1e-3 that
    YAML 1.1 leaves as text become numbers where the setting is one)."""
    sources = dict(getattr(cfg, "sources", {}))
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
        cfg = merge(cfg, nested, "command line", sources=sources)
    return ConfigDict(cfg, sources)


def merged_config(presets: Iterable[str | Path] = (), overrides: Iterable[str] = ()) -> ConfigDict:
    """Defaults, then each preset (a name in ``configs/presets`` or a YAML path), then overrides, merged,
    the source of each value a preset or override set recorded (a default's is "config"); not yet checked
    (:func:`load_config` checks)."""
    cfg = load_defaults()
    sources: dict[str, str] = {}
    for preset in presets:
        p = Path(preset)
        if not p.suffix:
            p = config_dir() / "presets" / f"{preset}.yaml"
            if not p.is_file():
                raise InputError(p, "preset", f"one of {preset_names()}", repr(str(preset)))
        cfg = merge(cfg, _read_yaml(p), str(p), sources=sources)
    return apply_overrides(ConfigDict(cfg, sources), overrides)


def load_config(presets: Iterable[str | Path] = (), overrides: Iterable[str] = ()) -> ConfigDict:
    """Defaults, then each preset (a name in ``configs/presets`` or a YAML path), then overrides; every
    stage's settings checked (an InputError naming the setting and the file or "command line" its value
    came from) and their values as the typed settings hold them (``1e-3`` a number, ``5e3`` an int where
    the setting is one). The typed stages of it: :func:`load_settings` / :meth:`Config.from_dict`."""
    return load_settings(presets, overrides).to_dict()


def load_settings(presets: Iterable[str | Path] = (), overrides: Iterable[str] = ()) -> Config:
    """The typed settings of every stage (:class:`Config`) of defaults, presets and overrides."""
    cfg = merged_config(presets, overrides)
    return Config.from_dict(cfg, cfg.sources)


@dataclass(frozen=True)
class Config:
    """Every stage's settings, typed (``simulate`` stays a mapping: ``fastev.sim.settings`` reads it)."""

    simulate: dict
    priors: CMaxSettings
    train: TrainSettings
    eval: EvalSettings
    render: RenderSettings
    bench: BenchSettings
    sources: Mapping[str, str] = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def from_dict(cls, cfg: Mapping, sources: Mapping[str, str] | None = None) -> Config:
        """The typed stages of a merged configuration (every stage present, as the defaults hold them);
        ``sources`` (default: ``cfg.sources`` where ``cfg`` records them) names where values came from."""
        if isinstance(cfg, Config):
            return cfg
        if sources is None:
            sources = getattr(cfg, "sources", None) or {}
        for stage in STAGES:
            if stage not in cfg:
                raise InputError(_where(sources, stage), stage, "the stage's settings", "missing")
        return cls(
            simulate=dict(cfg["simulate"]),
            priors=build(CMaxSettings, cfg["priors"], "priors", sources),
            train=build(TrainSettings, cfg["train"], "train", sources),
            eval=build(EvalSettings, cfg["eval"], "eval", sources),
            render=build(RenderSettings, cfg["render"], "render", sources),
            bench=build(BenchSettings, cfg["bench"], "bench", sources),
            sources=dict(sources),
        )

    def to_dict(self) -> ConfigDict:
        """The configuration as the YAML files hold it ({stage: mapping}; RUN/config.yaml), with its sources."""
        out = {"simulate": copy.deepcopy(self.simulate)}
        out.update({stage: to_dict(getattr(self, stage)) for stage in STAGES if stage != "simulate"})
        return ConfigDict({stage: out[stage] for stage in STAGES}, dict(self.sources))


def stage_settings(cls: type, value: Any, stage: str) -> Any:
    """``value`` as the settings ``cls`` of ``stage``: itself when it is one, else built from its mapping."""
    if isinstance(value, cls):
        return value
    return build(cls, value, stage, getattr(value, "sources", None))
