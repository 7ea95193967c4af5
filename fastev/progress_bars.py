"""Progress of fastev's long stages (simulate, priors, train, eval, render, bench), in one style.

A tqdm bar on stderr: where stderr is a terminal, a bar rewritten in place with the count, the elapsed
time, the time left and the rate; elsewhere (a log file, a pipe, CI) the same figures as a plain line
every ``LOG_INTERVAL_S`` seconds, since a log shows tqdm's carriage returns as one ever-growing line.

    >>> bar = progress_bar(3, "eval", "view")   # writes to stderr; enabled=False: nothing, no count
    >>> for _ in range(3):
    ...     bar.update()
    >>> bar.n
    3
    >>> bar.close()
"""

from __future__ import annotations

import sys
from typing import TextIO

from tqdm import tqdm

__all__ = ["LOG_INTERVAL_S", "TERMINAL_INTERVAL_S", "advance_to", "progress_bar"]

TERMINAL_INTERVAL_S = 0.5  # a bar redrawn faster than this costs time and shows nothing new
LOG_INTERVAL_S = 10.0  # a log line per 10 s: a few minutes of training is a screenful, not thousands of lines

# a log line: the count, elapsed < left and rate, without the bar's block characters
_LOG_FORMAT = "{desc}: {n_fmt}/{total_fmt} {unit} [{elapsed}<{remaining}, {rate_fmt}{postfix}]"
_LOG_FORMAT_NO_TOTAL = "{desc}: {n_fmt} {unit} [{elapsed}, {rate_fmt}{postfix}]"


class _Lines:
    """The stream a bar writes to where stderr is not a terminal: each redraw becomes a line of its own."""

    def __init__(self, stream: TextIO):
        self.stream = stream
        self.last = ""

    def write(self, text: str) -> int:
        for part in text.split("\r"):
            part = part.rstrip()
            if part and part != self.last:  # the redraw that closes a bar repeats the last line when nothing moved
                self.stream.write(part + "\n")
                self.last = part
        return len(text)

    def flush(self) -> None:
        self.stream.flush()


def progress_bar(total: int | None, desc: str, unit: str, enabled: bool = True, initial: int = 0) -> tqdm:
    """A progress bar on stderr (see the module docstring); a silent one when ``enabled`` is False.

    Args:
        total: the count at the end (None: unknown, no time estimate).
        desc: what the stage is, e.g. "train", "eval".
        unit: what is counted, e.g. "step", "view".
        enabled: False for ``--quiet`` / ``progress=False``: nothing is written.
        initial: the count it starts from (a resumed run's step).

    Returns:
        a ``tqdm`` object: ``update(n)``, ``set_postfix_str(text)``, ``close()``.
    """
    stream = sys.stderr  # looked up per bar: a caller (or a test) may have replaced it
    terminal = enabled and stream.isatty()
    fmt = None if terminal else (_LOG_FORMAT if total is not None else _LOG_FORMAT_NO_TOTAL)
    return tqdm(
        total=total,
        desc=desc,
        unit=unit,
        initial=initial,
        disable=not enabled,
        leave=True,
        file=stream if terminal else _Lines(stream),
        dynamic_ncols=terminal,
        bar_format=fmt,
        mininterval=TERMINAL_INTERVAL_S if terminal else LOG_INTERVAL_S,
        miniters=1,
    )  # redrawn by time alone


def advance_to(bar: tqdm, n: int) -> None:
    """Set ``bar``'s count to ``n`` (which may go back, e.g. after a training rollback)."""
    if n != bar.n:
        bar.update(n - bar.n)
