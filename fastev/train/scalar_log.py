"""The scalar log of a run: JSON lines in ``RUN/log.jsonl``, and TensorBoard scalars when asked for.

``tensorboard`` (config ``train.tensorboard``): ``"auto"`` writes ``RUN/tensorboard/`` when the
``tensorboard`` package is installed, ``true`` requires it (a clear error if it is missing),
``false`` never. Each numeric entry of a record with a ``step`` becomes the scalar ``train/<name>``
(the numbers of an event record, e.g. a rollback, become ``event/<name>`` at its ``bad_step``);
the JSON lines hold every record as it is, except that a NaN or infinite number is written as
``null`` (JSON has no NaN: a line stays valid JSON, and TensorBoard skips such a value).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from ..errors import InputError
from ..io_utils import finite_or_null

__all__ = ["ScalarLog", "tensorboard_writer", "tensorboard_writer_class"]


def tensorboard_writer_class(setting):
    """``torch.utils.tensorboard.SummaryWriter`` when ``setting`` ("auto", True or False) asks for
    TensorBoard and the package is there, else None; a bad setting, or True without the package,
    is an InputError (checked when a run is set up, before any training)."""
    if setting not in ("auto", True, False):
        raise InputError("train config", "tensorboard", "auto, true or false", repr(setting))
    if setting is False:
        return None
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as err:  # torch raises ImportError when the tensorboard package is absent
        if setting is True:
            raise InputError(
                "train config",
                "tensorboard",
                "the tensorboard package installed (pip install tensorboard), or auto / false",
                f"true ({err})",
            ) from None
        return None
    return SummaryWriter


def tensorboard_writer(setting, log_dir: Path):
    """A ``SummaryWriter`` on ``log_dir``, or None (see :func:`tensorboard_writer_class`)."""
    cls = tensorboard_writer_class(setting)
    return None if cls is None else cls(log_dir=str(log_dir))


class ScalarLog:
    """Append-only scalar records of a run (JSON lines; optional TensorBoard mirror)."""

    def __init__(self, run_dir: Path, tensorboard="auto", writer=None):
        self.path = Path(run_dir) / "log.jsonl"
        self.writer = writer if writer is not None else tensorboard_writer(tensorboard, Path(run_dir) / "tensorboard")

    def write(self, record: dict) -> None:
        line = json.dumps(finite_or_null(record), allow_nan=False)
        with open(self.path, "a") as f:
            f.write(line + "\n")
        if self.writer is None or "step" not in record and "bad_step" not in record:
            return
        step = int(record.get("step", record.get("bad_step", 0)))
        kind = record.get("event")
        prefix = "event" if isinstance(kind, str) else "train"  # "event" is also the event loss of a step
        for name, value in record.items():
            if name == "step" or isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            if math.isfinite(value):
                self.writer.add_scalar(f"{prefix}/{name}", value, step)
        self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None
