"""The viewer during training: a ``Trainer.run`` callback that renders between steps within a share of
the training time (``budget``), so that watching costs training at most that share."""

from __future__ import annotations

import time

from .server import Viewer, ViewerSettings

__all__ = ["LiveViewer"]


class LiveViewer:
    """Serve ``trainer``'s current model; call as ``trainer.run(callback=live, callback_every=1)``.

    Args:
        trainer: a fastev Trainer (its model, scene and training windows are shown).
        settings: where to serve and how large to render.
        budget: the most rendering may take, as a share of the wall time since training started (0.05:
            training at least 95 % of the time).
    """

    def __init__(self, trainer, settings: ViewerSettings | None = None, budget: float = 0.05):
        self.trainer, self.budget = trainer, float(budget)
        self.viewer = Viewer(trainer.model, trainer.scene, trainer.data.windows, settings, training=True)
        self.t0 = time.perf_counter()
        self.spent = 0.0  # seconds rendering
        self.loss: list[tuple[int, float]] = []
        self._last_step = -1

    def __call__(self, trainer) -> None:
        s = trainer.step
        if s != self._last_step:
            self._last_step = s
            last = getattr(trainer, "last_scalars", None) or {}
            if "total" in last:
                self.loss.append((s, float(last["total"])))
            if s % 10 == 0:
                self.viewer.bump(s, self.loss[-2000:])
            else:
                self.viewer.version += 1
        allowed = self.budget * (time.perf_counter() - self.t0) - self.spent
        if allowed <= 0:
            return
        t = time.perf_counter()
        self.viewer.step(budget_s=allowed)
        self.spent += time.perf_counter() - t

    def share(self) -> float:
        """The share of wall time spent rendering so far."""
        return self.spent / max(time.perf_counter() - self.t0, 1e-9)

    def close(self) -> None:
        self.viewer.close()
