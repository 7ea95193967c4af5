"""What machine a figure was measured on: date, commit, CPU/GPU, driver and library versions.

Imports only torch and the standard library, so kernel-only tools can use it too.
"""

from __future__ import annotations

import os
import platform
import subprocess
from datetime import date
from pathlib import Path

import torch

__all__ = ["machine_info"]


def machine_info() -> dict:
    info = {
        "date": str(date.today()),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "cpu": platform.processor() or platform.machine(),
    }
    for mod in ("taichi", "warp"):
        try:
            v = __import__(mod).__version__
            info[mod] = ".".join(map(str, v)) if isinstance(v, tuple) else str(v)
        except ImportError:
            info[mod] = "not installed"
    if torch.cuda.is_available():
        info.update(gpu=torch.cuda.get_device_name(0), cuda=torch.version.cuda)
        try:
            info["driver"] = subprocess.run(
                ["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
                capture_output=True,
                text=True,
                check=True,
            ).stdout.strip()
        except (OSError, subprocess.CalledProcessError):
            info["driver"] = "unknown"
    info["commit"] = os.environ.get("FASTEV_COMMIT") or _git_commit(Path(__file__).parent)
    return info


def _git_commit(where: Path) -> str:
    """HEAD's short hash, with "+local changes" when tracked files differ from it ("unknown" without git).

    A copied working tree can carry an older .git than its files: the marker says so instead of naming
    a commit whose code did not run; FASTEV_COMMIT, when set, names the commit instead.
    """
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=where, check=True
        ).stdout.strip()
        changed = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            cwd=where,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return f"{head}+local changes" if changed else head
