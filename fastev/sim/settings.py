"""Typed, validated access to the ``simulate`` config section.

Every bad value raises :class:`~fastev.errors.InputError` naming the full config key
(``simulate.events.contrast_threshold``) and what was expected, before any work starts.
The defaults themselves live only in ``configs/simulate.yaml``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..settings.core import _number

__all__ = ["Section", "WHERE"]

WHERE = "simulate config"


class Section:
    """A mapping of settings under ``prefix`` (e.g. ``simulate.events``), read with type checks."""

    def __init__(self, d: Any, prefix: str = "simulate"):
        if not isinstance(d, dict):
            raise InputError(WHERE, prefix, "a mapping of settings (see configs/simulate.yaml)", type(d).__name__)
        self.d = d
        self.prefix = prefix

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}"

    def raw(self, name: str) -> Any:
        if name not in self.d:
            raise InputError(WHERE, self.key(name), "a value (every default is in configs/simulate.yaml)", "missing")
        return self.d[name]

    def _numeric(self, name: str) -> Any:
        """The value, numbers that YAML 1.1 leaves as text (1e-3, 5e3) as numbers."""
        return _number(self.raw(name))

    def fail(self, name: str, expected: str, got: Any = None) -> InputError:
        return InputError(WHERE, self.key(name), expected, None if got is None else repr(got))

    def section(self, name: str) -> "Section":
        return Section(self.raw(name), self.key(name))

    def number(
        self, name: str, *, lo: float | None = None, hi: float | None = None, lo_open: bool = False, none: bool = False
    ) -> float | None:
        """A finite float with optional bounds ``lo`` (<=, or < if ``lo_open``) and ``hi`` (<=)."""
        v = self._numeric(name)
        if v is None and none:
            return None
        want = _bounds_text("a finite number", lo, hi, lo_open) + (" or null" if none else "")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.fail(name, want, v)
        if (lo is not None and (v <= lo if lo_open else v < lo)) or (hi is not None and v > hi):
            raise self.fail(name, want, v)
        return float(v)

    def integer(self, name: str, *, lo: int | None = None, hi: int | None = None) -> int:
        v = self._numeric(name)
        if isinstance(v, float) and v.is_integer():
            v = int(v)
        want = _bounds_text("an integer", lo, hi, False)
        if isinstance(v, bool) or not isinstance(v, int) or (lo is not None and v < lo) or (hi is not None and v > hi):
            raise self.fail(name, want, v)
        return int(v)

    def flag(self, name: str) -> bool:
        v = self.raw(name)
        if not isinstance(v, bool):
            raise self.fail(name, "true or false", v)
        return v

    def choice(self, name: str, options: tuple[str, ...]) -> str:
        v = self.raw(name)
        if v not in options:
            raise self.fail(name, "one of " + ", ".join(options), v)
        return str(v)

    def vector(self, name: str, n: int, *, lo: float | None = None, hi: float | None = None) -> tuple[float, ...]:
        v = self.raw(name)
        want = _bounds_text(f"a list of {n} finite numbers", lo, hi, False)
        if not isinstance(v, (list, tuple)) or len(v) != n:
            raise self.fail(name, want, v)
        v = [_number(x) for x in v]
        for x in v:
            if (
                isinstance(x, bool)
                or not isinstance(x, (int, float))
                or not math.isfinite(x)
                or (lo is not None and x < lo)
                or (hi is not None and x > hi)
            ):
                raise self.fail(name, want, v)
        return tuple(float(x) for x in v)

    def text(self, name: str, *, none: bool = False) -> str | None:
        v = self.raw(name)
        if v is None and none:
            return None
        if not isinstance(v, str) or not v:
            raise self.fail(name, "a non-empty string" + (" or null" if none else ""), v)
        return v

    def path(self, name: str, *, none: bool = False, what: str = "file") -> Path | None:
        """An existing file, or None when allowed and null."""
        v = self.raw(name)
        if v is None and none:
            return None
        if not isinstance(v, (str, Path)) or not str(v):
            raise self.fail(name, f"the path of an existing {what}", v)
        p = Path(v).expanduser()
        if not p.is_file():
            raise InputError(WHERE, self.key(name), f"the path of an existing {what}", f"{str(p)!r} (no such file)")
        return p

    def items(self, name: str) -> list["Section"]:
        """A non-empty list of mappings, each as a Section named ``name[i]``."""
        v = self.raw(name)
        if not isinstance(v, list) or not v:
            raise self.fail(name, "a non-empty list of mappings", v)
        return [Section(x, f"{self.key(name)}[{i}]") for i, x in enumerate(v)]


def _bounds_text(base: str, lo, hi, lo_open: bool) -> str:
    if lo is not None and hi is not None:
        return f"{base} in {'(' if lo_open else '['}{lo}, {hi}]"
    if lo is not None:
        return f"{base} {'>' if lo_open else '>='} {lo}"
    if hi is not None:
        return f"{base} <= {hi}"
    return base
