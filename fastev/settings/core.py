"""Typed settings: dataclasses built from the merged YAML configuration, checked once where they are built.

Each stage's settings are a dataclass whose fields carry no defaults: every default lives once, in
``configs/<stage>.yaml``, and the merged configuration always holds every key. ``build`` turns one
stage's mapping into its dataclass, checking each value against the field's annotation (bool, int,
float, str, ``Literal[...]``, ``X | None``, ``tuple[int, int]``, ``list[...]``, a nested settings
dataclass, a free-form ``dict``) and the range in its metadata (``setting(ge=..., gt=..., le=...)``),
and names the setting and where its value came from (a preset file, ``command line``, a run's
config.yaml) when it is wrong. Checks that involve several settings live in ``__post_init__``, as
``Settings.check`` calls, which name the setting the same way.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from typing import Any, Literal

from ..errors import InputError

__all__ = ["setting", "build", "Settings", "to_dict", "Sources"]

#: dotted key ("train.sampling.rays_per_step") -> where its value came from
Sources = Mapping[str, str]


def setting(
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    what: str = "",
) -> Any:
    """A field with a range (inclusive ``ge``/``le``, exclusive ``gt``/``lt``) and, optionally, words for
    what it holds (used in the error); no default: the YAML defaults hold every value."""
    return dataclasses.field(metadata={"ge": ge, "gt": gt, "le": le, "lt": lt, "what": what})


class Settings:
    """Base of every settings dataclass: where it came from, for the errors of ``check``."""

    _prefix: str = ""
    _sources: Sources | None = None

    def check(self, name: str, ok: bool, expected: str) -> None:
        """An InputError naming setting ``name`` (relative to this object) unless ``ok``."""
        if not ok:
            key = f"{self._prefix}{name}"
            raise InputError(_where(self._sources, key), key, expected, repr(_get(self, name)))


def _get(obj: Any, dotted: str) -> Any:
    for part in dotted.split("."):
        obj = getattr(obj, part)
    return obj


def _where(sources: Sources | None, key: str) -> str:
    """The most specific source recorded for ``key`` (or a mapping above it), else "config"."""
    if sources:
        parts = key.split("[")[0].split(".")
        for k in range(len(parts), 0, -1):
            hit = sources.get(".".join(parts[:k]))
            if hit:
                return hit
    return "config"


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls, include_extras=False)


def build(cls: type, data: Mapping, prefix: str, sources: Sources | None = None) -> Any:
    """``cls`` (a settings dataclass) from ``data``, the mapping of its stage or section.

    Args:
        cls: the dataclass; its fields are the keys ``data`` must hold, no more, no fewer.
        data: the mapping (as the merged YAML configuration holds it).
        prefix: the dotted key of ``data`` ("train", "train.sampling"), for the errors.
        sources: where each dotted key's value came from (``config.load_config`` records it).
    Returns:
        the dataclass, every value checked and converted (an integral float to int where the field is
        an int, a list to a tuple where it is a tuple).
    """
    if not isinstance(data, Mapping):
        raise InputError(_where(sources, prefix), prefix, "a mapping of settings", repr(data))
    hints = _hints(cls)
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    unknown = sorted(set(map(str, data)) - set(names))
    if unknown:
        key = f"{prefix}.{unknown[0]}"
        raise InputError(
            _where(sources, key), key, f"a known setting (known here: {', '.join(names[:12])})", "unknown key"
        )
    values = {}
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        key = f"{prefix}.{f.name}"
        if f.name not in data:
            raise InputError(_where(sources, key), key, "a value (every setting has one in configs/)", "none")
        values[f.name] = _value(hints[f.name], data[f.name], key, sources, f.metadata)
    obj = cls.__new__(cls)
    object.__setattr__(obj, "_prefix", prefix + ".")
    object.__setattr__(obj, "_sources", sources)
    obj.__init__(**values)
    return obj


def _value(tp: Any, v: Any, key: str, sources: Sources | None, meta: Mapping) -> Any:
    where = _where(sources, key)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin in (typing.Union, types.UnionType):
        if v is None and type(None) in args:
            return None
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1:
            return _value(rest[0], v, key, sources, meta)
        for a in rest:  # e.g. float | Literal["scene"]: the first kind that takes the value
            try:
                return _value(a, v, key, sources, meta)
            except InputError:
                continue
        raise InputError(where, key, " or ".join(_describe(a) for a in args), repr(v))
    if v is None:
        raise InputError(where, key, _describe(tp, meta), "null")
    if isinstance(v, float) and not math.isfinite(v):
        raise InputError(where, key, "a finite number", repr(v))
    if origin is Literal:
        if isinstance(v, bool) or v not in args:
            raise InputError(where, key, f"one of {', '.join(map(str, args))}", repr(v))
        return v
    if dataclasses.is_dataclass(tp):
        return build(tp, v, key, sources)
    if tp is bool:
        if not isinstance(v, bool):
            raise InputError(where, key, "true or false", repr(v))
        return v
    if tp in (int, float):
        v = _number(v)
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            raise InputError(where, key, _describe(tp, meta), repr(v))
        if isinstance(v, float) and not math.isfinite(v):  # "nan", "inf" as text
            raise InputError(where, key, "a finite number", repr(v))
        if tp is int:
            if isinstance(v, float) and not v.is_integer():
                raise InputError(where, key, _describe(tp, meta), repr(v))
            v = int(v)
        else:
            v = float(v)
        _range(v, key, where, meta, tp)
        return v
    if tp is str:
        if not isinstance(v, str):
            raise InputError(where, key, "text", repr(v))
        return v
    if origin in (tuple, list):
        if not isinstance(v, (list, tuple)):
            raise InputError(where, key, _describe(tp, meta), repr(v))
        if origin is tuple and args and args[-1] is not Ellipsis and len(v) != len(args):
            raise InputError(where, key, _describe(tp, meta), repr(v))
        kinds = args if origin is tuple and args and args[-1] is not Ellipsis else [args[0] if args else Any] * len(v)
        out = [x if k is Any else _value(k, x, f"{key}[{i}]", sources, meta) for i, (k, x) in enumerate(zip(kinds, v))]
        return tuple(out) if origin is tuple else out
    if origin is dict or tp is dict:
        if not isinstance(v, Mapping):
            raise InputError(where, key, "a mapping", repr(v))
        return dict(v)
    if tp is Any:
        return v
    raise TypeError(f"settings: {key}: unsupported annotation {tp!r}")


def _number(v: Any) -> Any:
    """Numbers that YAML 1.1 leaves as text (1e-3, 5e3) become numbers."""
    if isinstance(v, str):
        try:
            return float(v) if any(c in v.lower() for c in ".e") or not v.strip().lstrip("+-").isdigit() else int(v)
        except ValueError:
            return v
    return v


def _range(v: float, key: str, where: str, meta: Mapping, tp: type) -> None:
    ge, gt, le, lt = meta.get("ge"), meta.get("gt"), meta.get("le"), meta.get("lt")
    if (
        (ge is not None and v < ge)
        or (gt is not None and v <= gt)
        or (le is not None and v > le)
        or (lt is not None and v >= lt)
    ):
        raise InputError(where, key, _describe(tp, meta), repr(v))


def _describe(tp: Any, meta: Mapping | None = None) -> str:
    meta = meta or {}
    if meta.get("what"):
        return meta["what"]
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is type(None):
        return "null"
    if origin is Literal:
        return f"one of {', '.join(map(str, args))}"
    if tp in (int, float):
        word = "an integer" if tp is int else "a number"
        bounds = [
            f"{op} {b:g}"
            for op, b in ((">=", meta.get("ge")), (">", meta.get("gt")), ("<=", meta.get("le")), ("<", meta.get("lt")))
            if b is not None
        ]
        return f"{word} {' and '.join(bounds)}" if bounds else word
    if tp is bool:
        return "true or false"
    if tp is str:
        return "text"
    if origin in (tuple, list):
        inner = ", ".join(_describe(a, meta) for a in args if a is not Ellipsis)
        n = f"{len(args)} " if origin is tuple and args and args[-1] is not Ellipsis else ""
        return f"a list of {n}values ({inner})"
    return getattr(tp, "__name__", str(tp))


def to_dict(obj: Any) -> Any:
    """A settings dataclass as the plain mapping the YAML files hold (tuples as lists)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.init}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj
