"""Typed readers for the values of a scene.yaml (see docs/SCENE_FORMAT.md): each returns the value
as Python's type or raises ``InputError(where, field, expected, got)`` naming the file and the field.

YAML 1.1 reads ``1e-3`` (no dot) as text; as fastev's config does, text that reads as a number is
that number. ``true`` / ``false`` are never numbers.

>>> integer(32.0, "s/scene.yaml", "sensor.width", minimum=1)
32
>>> number("1e-3", "s/scene.yaml", "contrast_threshold", above=0)
0.001
>>> integer(True, "s/scene.yaml", "sensor.width")
Traceback (most recent call last):
...
fastev.errors.InputError: s/scene.yaml: field sensor.width: expected an integer; got True
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from ..errors import InputError

__all__ = ["integer", "number", "numbers", "text", "mapping", "data_file"]

_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?|[+-]?(nan|inf|infinity)", re.IGNORECASE)


def _as_number(v: Any) -> Any:
    if isinstance(v, str) and _NUMBER.fullmatch(v.strip()):
        return float(v)
    return v


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def integer(v: Any, where, field: str, *, minimum: int | None = None) -> int:
    """An integer (a float without a fractional part counts; true / false do not)."""
    want = "an integer" if minimum is None else f"an integer >= {minimum}"
    v = _as_number(v)
    if not _is_number(v) or (isinstance(v, float) and not (math.isfinite(v) and v.is_integer())):
        raise InputError(where, field, want, repr(v))
    v = int(v)
    if minimum is not None and v < minimum:
        raise InputError(where, field, want, repr(v))
    return v


def number(
    v: Any, where, field: str, *, above: float | None = None, minimum: float | None = None, maximum: float | None = None
) -> float:
    """A finite number; ``above``: it must be > above; ``minimum`` / ``maximum``: inclusive bounds."""
    parts = []
    if above is not None:
        parts.append(f"> {above:g}")
    if minimum is not None:
        parts.append(f">= {minimum:g}")
    if maximum is not None:
        parts.append(f"<= {maximum:g}")
    want = "a finite number" + (" " + " and ".join(parts) if parts else "")
    v = _as_number(v)
    if not _is_number(v) or not math.isfinite(float(v)):
        raise InputError(where, field, want, repr(v))
    v = float(v)
    if (
        (above is not None and not v > above)
        or (minimum is not None and v < minimum)
        or (maximum is not None and v > maximum)
    ):
        raise InputError(where, field, want, repr(v))
    return v


def numbers(v: Any, where, field: str, count: int, what: str) -> tuple[float, ...]:
    """A list of ``count`` finite numbers (``what`` names them in the message)."""
    want = f"a list of {count} finite numbers {what}"
    if not isinstance(v, (list, tuple)) or len(v) != count:
        raise InputError(where, field, want, repr(v))
    out = []
    for i, x in enumerate(v):
        x = _as_number(x)
        if not _is_number(x) or not math.isfinite(float(x)):
            raise InputError(where, field, want, f"{field}[{i}] = {x!r}")
        out.append(float(x))
    return tuple(out)


def text(v: Any, where, field: str) -> str:
    if not isinstance(v, str):
        raise InputError(where, field, "text", repr(v))
    return v


def mapping(v: Any, where, field: str, allowed: Iterable[str], required: Iterable[str] = ()) -> dict:
    """A mapping whose keys are all in ``allowed`` and hold every key of ``required`` (not null)."""
    allowed = tuple(allowed)
    if not isinstance(v, dict):
        raise InputError(where, field, f"a mapping with keys {', '.join(allowed)}", repr(v))
    for k in v:
        if k not in allowed:
            raise InputError(
                where, f"{field}.{k}", f"one of the keys of {field}: {', '.join(allowed)}", "an unknown key"
            )
    for k in required:
        if v.get(k) is None:
            raise InputError(where, f"{field}.{k}", "a value", "nothing" if k not in v else "null")
    return v


def data_file(v: Any, root: Path, where, field: str) -> Path:
    """A data file named in scene.yaml: a relative path inside the scene folder ``root``, which exists.

    The path is checked as written (``..`` and absolute paths are refused); a symbolic link inside
    the folder may point elsewhere on purpose and is followed."""
    want = "a file name relative to the scene folder, inside it (e.g. events.npz)"
    if not isinstance(v, str) or not v.strip():
        raise InputError(where, field, want, repr(v))
    rel = Path(v)
    norm = os.path.normpath(v)
    if rel.is_absolute() or rel.drive or norm == ".." or norm.startswith(".." + os.sep) or norm == ".":
        raise InputError(where, field, want, f"{v!r}, which leaves the scene folder")
    path = root / norm
    if not path.is_file():
        raise InputError(
            where, field, f"the file it names to exist ({path})", "a folder" if path.is_dir() else "no such file"
        )
    return path
