"""Errors that fastev raises for bad input: each names the file, the field and what was expected."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path


class FastevError(Exception):
    """Base of every error fastev raises on purpose."""


class InputError(FastevError, ValueError):
    """Bad input data: says which file (or object), which field, and what was expected.

    >>> str(InputError("scene/events.npz", "t", "sorted timestamps", "t[5] < t[4]"))
    'scene/events.npz: field t: expected sorted timestamps; got t[5] < t[4]'
    """

    def __init__(self, where: str | Path | None, field: str, expected: str, got: str | None = None):
        self.where = str(where) if where is not None else None
        self.field = field
        self.expected = expected
        self.got = got
        head = f"{self.where}: " if self.where else ""
        tail = f"; got {got}" if got else ""
        super().__init__(f"{head}field {field}: expected {expected}{tail}")

    def __reduce__(self):
        # pickled with its four parts (a task on another process or node raises it to the driver)
        return type(self), (self.where, self.field, self.expected, self.got)


class MissingDependencyError(FastevError, ImportError):
    """An optional package that this input or output needs is not installed (the message says which
    extra to install)."""


class TrainingError(FastevError, RuntimeError):
    """Training cannot go on (e.g. divergence with no good checkpoint to roll back to)."""


def run_reporting_errors(name: str, main: Callable[[], int | None]) -> int:
    """Run a command's ``main`` and return its exit status; fastev's own errors (and a refused
    overwrite) become one line ``NAME: error: ...`` on stderr with status 2 instead of a traceback,
    Ctrl-C status 130. Used by ``fastev`` and by the scripts under ``tools/``."""
    try:
        return int(main() or 0)
    except (FastevError, FileExistsError) as e:
        print(f"{name}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130
