"""Checkpoints: written atomically, the newest kept, loaded for --resume and rollback."""
from __future__ import annotations

import re
from pathlib import Path

import torch

from ..errors import InputError
from ..io_utils import atomic_path

__all__ = ["save_checkpoint", "latest_checkpoint", "load_checkpoint", "list_checkpoints"]

_NAME = re.compile(r"step_(\d{7})\.pt$")


def list_checkpoints(run_dir: Path) -> list[Path]:
    d = Path(run_dir) / "checkpoints"
    return sorted(p for p in d.glob("step_*.pt") if _NAME.search(p.name)) if d.is_dir() else []


def latest_checkpoint(run_dir: Path) -> Path | None:
    found = list_checkpoints(run_dir)
    return found[-1] if found else None


def save_checkpoint(run_dir: Path, step: int, state: dict, keep: int) -> Path:
    """Write ``run_dir/checkpoints/step_<7-digit step>.pt`` atomically; delete all but the newest ``keep``."""
    path = Path(run_dir) / "checkpoints" / f"step_{step:07d}.pt"
    with atomic_path(path) as tmp:
        torch.save(state, tmp)
    for old in list_checkpoints(run_dir)[:-max(1, keep)]:
        old.unlink(missing_ok=True)
    return path


def load_checkpoint(path: Path, map_location="cpu") -> dict:
    try:
        state = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as e:  # torch raises many types for a damaged file
        raise InputError(path, "checkpoint", "a readable fastev checkpoint", f"{type(e).__name__}: {e}") from None
    for key in ("step", "model", "config"):
        if key not in state:
            raise InputError(path, key, "a fastev checkpoint entry", "missing")
    return state
