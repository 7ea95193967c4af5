"""The next step's pixel batch, drawn on a worker thread while this step's backward and optimiser are queued.

A GPU training step is bound by its host, and the sampler's draws (``fastev.sampling``, on the CPU) are host
work that needs nothing of the step before but its pixel count. Every draw is seeded by its step
(``draw(step, n_pixels)``), so a batch drawn ahead is the batch the step would have drawn itself: training is the
same bit for bit with or without the worker (``train.sampling.prefetch``).
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

from ..sampling import PixelBatch

__all__ = ["BatchPrefetcher"]


class BatchPrefetcher:
    """Draws batches with ``draw(step, n_pixels)``, ahead on one worker thread when ``enabled``.

    ``prepare(step, n)`` starts the draw for a later ``batch(step, n)``; a ``batch`` call for anything else
    (a rollback's step, another pixel count) waits for the draw in flight, drops it and draws in the caller's
    thread. Only one draw runs at a time: the sampler's generator is never shared between two.
    """

    def __init__(self, draw: Callable[[int, int], PixelBatch], enabled: bool):
        self._draw = draw
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="fastev-sampler") if enabled else None
        self._pending: tuple[tuple[int, int], Future] | None = None

    @property
    def enabled(self) -> bool:
        return self._pool is not None

    def prepare(self, step: int, n_pixels: int) -> None:
        """Start drawing step ``step``'s batch of ``n_pixels`` pixels (nothing without the worker)."""
        if self._pool is None:
            return
        self._settle()
        self._pending = ((step, n_pixels), self._pool.submit(self._draw, step, n_pixels))

    def batch(self, step: int, n_pixels: int) -> PixelBatch:
        """Step ``step``'s batch of ``n_pixels`` pixels: the one prepared for it, or drawn now."""
        ahead = self._settle()
        if ahead is not None and ahead[0] == (step, n_pixels):
            return ahead[1]
        return self._draw(step, n_pixels)

    def drop(self) -> None:
        """Wait for the draw in flight and forget it (the worker stays, idle, for a later ``prepare``)."""
        self._settle()

    def _settle(self) -> tuple[tuple[int, int], PixelBatch] | None:
        """The draw in flight, finished ((step, n_pixels), batch), or None; its error is raised here."""
        pending, self._pending = self._pending, None
        if pending is None:
            return None
        return pending[0], pending[1].result()
