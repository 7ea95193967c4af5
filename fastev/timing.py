"""Per-phase timing of training steps, for the benchmarks (off by default: no cost then).

    from fastev.timing import PHASES
    PHASES.enable(cuda=True)
    with PHASES("march"): ...
    PHASES.report()  # {phase: total ms}, and PHASES.reset()

When enabled each phase is bracketed by CUDA synchronisations, so GPU work is charged to the
phase that launched it (this slows the step a little: benchmark totals are timed separately).
``PHASES.enable(cuda, count=True)`` also counts each phase's kernel launches and host syncs
(``fastev_kernels.testing``; ``PHASES.counts()``); counting slows the phases, so their times are then not
the step's. ``PHASES.watch(callback)`` tells a profiler which phase runs (``tools/profile_step.py --ops``).
"""

from __future__ import annotations

import contextlib
import time
from collections import Counter, defaultdict


class PhaseTimer:
    def __init__(self) -> None:
        self.enabled = False
        self._cuda = self._count = False
        self.totals: dict[str, float] = defaultdict(float)
        self.launches: dict[str, Counter] = defaultdict(Counter)
        self.syncs: dict[str, Counter] = defaultdict(Counter)
        self._open: list[str] = []  # the phases open now, innermost last (while enabled)
        self._watchers: tuple = ()

    def enable(self, cuda: bool, count: bool = False) -> None:
        self.enabled, self._cuda, self._count = True, cuda, count
        self.reset()

    def disable(self) -> None:
        self.enabled = False

    def reset(self) -> None:
        self.totals = defaultdict(float)
        self.launches, self.syncs = defaultdict(Counter), defaultdict(Counter)

    def _sync(self) -> None:
        if self._cuda:
            import torch

            torch.cuda.synchronize()

    @contextlib.contextmanager
    def __call__(self, name: str):
        if not self.enabled:
            yield
            return
        self._sync()
        self._open.append(name)
        self._notify()
        t0 = time.perf_counter()
        with contextlib.ExitStack() as stack:
            if self._count:
                from fastev_kernels import testing

                launches = stack.enter_context(testing.count_launches())
                syncs = stack.enter_context(testing.count_host_syncs())
            try:
                yield
            finally:
                self._sync()
                self.totals[name] += (time.perf_counter() - t0) * 1e3
                if self._count:
                    self.launches[name].update(launches)
                    self.syncs[name].update(syncs)
                self._open.pop()
                self._notify()

    def _notify(self) -> None:
        for callback in self._watchers:
            callback(self._open[-1] if self._open else None)

    @contextlib.contextmanager
    def watch(self, callback):
        """Call ``callback(name)`` in the ``with`` block whenever the running phase changes while enabled: with
        the phase's name on entering it, with the enclosing phase's (None: outside every phase) on leaving it.

        Args:
            callback: a function of the phase's name (str or None).

        Yields:
            Nothing.
        """
        self._watchers = self._watchers + (callback,)
        try:
            yield
        finally:
            self._watchers = tuple(c for c in self._watchers if c is not callback)

    def report(self) -> dict[str, float]:
        return dict(self.totals)

    def counts(self) -> dict[str, dict[str, Counter]]:
        """Per phase, ``{"launches": Counter, "syncs": Counter}`` since the last reset (when counting)."""
        return {n: {"launches": self.launches[n], "syncs": self.syncs[n]} for n in self.totals}


PHASES = PhaseTimer()
