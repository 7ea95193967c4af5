"""Per-phase timing of training steps, for the benchmarks (off by default: no cost then).

    from fastev.timing import PHASES
    PHASES.enable(cuda=True)
    with PHASES("march"): ...
    PHASES.report()  # {phase: total ms}, and PHASES.reset()

When enabled each phase is bracketed by CUDA synchronisations, so GPU work is charged to the
phase that launched it (this slows the step a little: benchmark totals are timed separately).
"""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict


class PhaseTimer:
    def __init__(self) -> None:
        self.enabled = False
        self._cuda = False
        self.totals: dict[str, float] = defaultdict(float)

    def enable(self, cuda: bool) -> None:
        self.enabled, self._cuda = True, cuda
        self.reset()

    def disable(self) -> None:
        self.enabled = False

    def reset(self) -> None:
        self.totals = defaultdict(float)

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
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self._sync()
            self.totals[name] += (time.perf_counter() - t0) * 1e3

    def report(self) -> dict[str, float]:
        return dict(self.totals)


PHASES = PhaseTimer()
