"""A training run's folder: its config, checkpoints, scalar log, summary and plots, and the clean-up of a
new run that failed before it saved anything worth keeping.

``RUN/config.yaml`` (the scene path and the full merged config), ``log.jsonl`` (one JSON object of
scalars per logged step, and TensorBoard where chosen), ``checkpoints/step_<7-digit step>.pt``
(atomic), ``val/`` (validation renders), ``summary.json``, ``loss.png``.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import yaml

from ..errors import InputError
from ..io_utils import write_json, write_text
from .checkpoint import latest_checkpoint, list_checkpoints, save_checkpoint
from .run_folder import check_output_folder, read_run_config, same_path
from .scalar_log import ScalarLog

__all__ = ["RunFolder"]


class RunFolder:
    """The folder ``path`` of one run (``--out``) and what a training call writes into it."""

    def __init__(self, path: str | Path, tensorboard: bool | str):
        self.path = Path(path)
        self.tensorboard = tensorboard
        self.scalar_log: ScalarLog | None = None  # opened at the first record
        self.fresh = True  # a new run (not a resumed one)
        self.created = False  # this call made the folder
        self.entries_before: set[str] = set()

    def checkpoint_to_resume(self, resume: bool, scene_path: Path) -> Path | None:
        """The checkpoint to resume from (None for a new run), after the checks that need no scene: a new
        run needs an --out without checkpoints, a resumed one a checkpoint, a readable config.yaml and the
        scene it was trained on."""
        check_output_folder(self.path, "--out")
        existing = latest_checkpoint(self.path)
        if not resume:
            if existing is not None:
                raise FileExistsError(
                    f"{self.path} already holds checkpoints; pass --resume to continue it or choose another --out"
                )
            return None
        if existing is None:
            raise InputError(
                self.path,
                "--resume",
                "a run folder holding a checkpoint to continue (leave out --resume to start a new run)",
                f"nothing to resume: no checkpoint under {self.path / 'checkpoints'}",
            )
        old_scene, _ = read_run_config(self.path, check=False)  # the config it is about to replace
        if not same_path(old_scene, scene_path):
            raise InputError(
                self.path / "config.yaml",
                "scene",
                f"the scene the run was trained on ({old_scene}) to resume it (start a new run for another scene)",
                f"SCENE {scene_path}",
            )
        return existing

    def open(self, scene_path: Path, cfg: dict, fresh: bool) -> None:
        """Make the folder (noting what was there, for :meth:`discard`) and write its ``config.yaml``."""
        self.fresh = fresh
        self.created = not self.path.exists()
        self.entries_before = set() if self.created else {p.name for p in self.path.iterdir()}
        self.path.mkdir(parents=True, exist_ok=True)
        doc = {"scene": str(scene_path), "config": cfg}
        write_text(self.path / "config.yaml", yaml.safe_dump(doc, sort_keys=False))

    def latest_checkpoint(self) -> Path | None:
        return latest_checkpoint(self.path)

    def save_checkpoint(self, step: int, state: dict, keep: int) -> Path:
        return save_checkpoint(self.path, step, state, keep)

    def log(self, record: dict) -> None:
        """One record of scalars (log.jsonl, and TensorBoard where chosen)."""
        if self.scalar_log is None:
            self.scalar_log = ScalarLog(self.path, self.tensorboard)
        self.scalar_log.write(record)

    def close_log(self) -> None:
        if self.scalar_log is not None:
            self.scalar_log.close()
            self.scalar_log = None

    def val_path(self, step: int, view: int) -> Path:
        return self.path / "val" / f"step_{step:07d}_view{view}.png"

    def write_summary(self, summary: dict) -> None:
        write_json(self.path / "summary.json", summary)

    def discard(self) -> str | None:
        """For a new run with no checkpoint past step 0: remove the run folder this call created (or, in a
        folder that was there before, the entries this call added) and say so; else None (a resumed run, or
        one with a later checkpoint, keeps its folder)."""
        self.close_log()
        if not self.fresh or any(p.name != "step_0000000.pt" for p in list_checkpoints(self.path)):
            return None
        if self.created:
            shutil.rmtree(self.path, ignore_errors=True)
            return f"removed the run folder {self.path} (no checkpoint past step 0 was saved)"
        for p in self.path.iterdir():
            if p.name in self.entries_before:
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
        return f"removed what this call wrote in {self.path} (no checkpoint past step 0 was saved)"

    def plot_losses(self, progress: bool) -> None:
        """``loss.png`` of the logged losses (a note on stderr, with ``progress``, when plots are not installed)."""
        from ..plots import PLOTS_EXTRA, plot_curves, plots_available

        log = self.path / "log.jsonl"
        if not log.is_file():
            return
        if not plots_available():
            if progress:
                print(f"fastev train: no loss.png (the losses are in log.jsonl): {PLOTS_EXTRA}", file=sys.stderr)
            return
        rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
        rows = [r for r in rows if "step" in r and "event" in r]
        if not rows:
            return
        keys = [k for k in ("total", "event", "grad", "geo") if k in rows[-1]]
        series = {
            k: (
                np.array([r["step"] for r in rows if k in r]),  # a non-finite value is logged as null
                np.array([np.nan if r[k] is None else r[k] for r in rows if k in r], dtype=float),
            )
            for k in keys
        }
        plot_curves(self.path / "loss.png", series, "training losses", "step", "loss", log_y=True)
