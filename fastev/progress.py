"""A run's live progress as a small JSON file in its run folder (``RUN/progress.json``).

The task that runs an entry (on any node of a cluster) rewrites the file atomically at each stage and,
during training, from the trainer's callback; the batch driver reads it from the shared run folder to
print one line per running task. A file, not a message channel: it needs nothing but the shared
folder the runs are written to, and outlives a killed worker (its pid and host are in it).
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

from .io_utils import write_json

__all__ = ["PROGRESS_FILE", "PROGRESS_EVERY_S", "ProgressFile", "read_progress", "progress_line", "tail_record"]

PROGRESS_FILE = "progress.json"
PROGRESS_EVERY_S = 1.0  # seconds between a training task's progress writes


def tail_record(path: Path, max_bytes: int = 8192) -> dict | None:
    """The last complete JSON line of a JSON-lines file (read from its end), or None."""
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            size = f.tell()
            f.seek(max(0, size - max_bytes))
            lines = f.read().splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        try:
            rec = json.loads(line)
        except ValueError:
            continue  # a line cut by the window's start, or one being written
        if isinstance(rec, dict):
            return rec
    return None


class ProgressFile:
    """Writes ``run_dir/progress.json``: the stage, and while training the step, loss and ETA.

    Called as the trainer's callback (``Trainer.run(callback=pf, callback_every=1)``) it rewrites the
    file at most every ``min_interval_s`` seconds (and always on the first call of a stage)."""

    def __init__(self, run_dir: str | Path, name: str, min_interval_s: float = PROGRESS_EVERY_S):
        self.path = Path(run_dir) / PROGRESS_FILE
        self.name, self.min_interval_s = name, float(min_interval_s)
        self.fields: dict = {}
        self._last_write = float("-inf")
        self._start: tuple[int, float] | None = None  # (step, seconds) at this call's first training callback

    def stage(self, stage: str, **fields) -> None:
        """Enter ``stage`` (convert, priors, train, eval, render, done, failed) and write at once."""
        self.fields = {"stage": stage, **fields}
        self._write()

    def __call__(self, trainer) -> None:
        now = time.monotonic()
        if now - self._last_write < self.min_interval_s:
            return
        from .train.checkpoint import latest_checkpoint

        tcfg = trainer.tcfg
        steps, budget, step, elapsed = tcfg.steps, tcfg.time_budget_s, trainer.step, trainer.elapsed
        if self._start is None:
            self._start = (step, elapsed)
        # the rate of this call's steps (a resumed run's earlier ones may have run elsewhere)
        rate = (step - self._start[0]) / max(elapsed - self._start[1], 1e-9)
        eta = (steps - step) / rate if rate > 0 else None
        if budget is not None:
            left = max(0.0, float(budget) - elapsed)
            eta = left if eta is None else min(eta, left)
        last = tail_record(trainer.run_dir / "log.jsonl") or {}
        ck = latest_checkpoint(trainer.run_dir)
        self.fields.update(
            step=step,
            steps=steps,
            time_budget_s=budget,
            elapsed_s=round(elapsed, 2),
            eta_s=None if eta is None else round(eta, 1),
            loss=last.get("total"),
            checkpoint_step=int(ck.stem.split("_")[1]) if ck is not None else None,
        )
        self._write()

    def _write(self) -> None:
        write_json(
            self.path,
            {
                "name": self.name,
                "pid": os.getpid(),
                "host": socket.gethostname(),
                "updated": time.time(),
                **self.fields,
            },
        )
        self._last_write = time.monotonic()


def read_progress(run_dir: str | Path) -> dict | None:
    """The run's progress record, or None where there is none (yet) or it cannot be read."""
    try:
        doc = json.loads((Path(run_dir) / PROGRESS_FILE).read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def _duration(s: float | None) -> str:
    if s is None:
        return "?"
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def progress_line(name: str, doc: dict | None) -> str:
    """One line for a running task: ``lego  train  step 1200/5000  loss 0.0123  ETA 2m10s  (host)``."""
    if not doc:
        return f"{name}  starting"
    parts = [name, str(doc.get("stage", "?"))]
    if doc.get("stage") == "train" and doc.get("step") is not None:
        parts.append(f"step {doc['step']}/{doc.get('steps', '?')}")
        if doc.get("loss") is not None:
            parts.append(f"loss {doc['loss']:.4g}")
        parts.append(f"ETA {_duration(doc.get('eta_s'))}")
    if doc.get("resumed_from_step"):
        parts.append(f"resumed at step {doc['resumed_from_step']}")
    if doc.get("host"):
        parts.append(f"({doc['host']})")
    return "  ".join(parts)
