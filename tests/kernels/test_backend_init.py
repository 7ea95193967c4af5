"""fastev_kernels.backend: Taichi's initialisation in a fresh process."""

from __future__ import annotations

import subprocess
import sys

_PROBE = """
import torch
from fastev_kernels.backend import ensure_taichi
ensure_taichi(torch.device("cpu"))
import taichi.lang.shell
print("pybuf", taichi.lang.shell.pybuf_enabled)
"""


def test_taichi_does_not_take_the_redirected_banner_for_a_notebook():
    """ensure_taichi imports Taichi with stdout sent to stderr (its banner stays off the program's output);
    Taichi must not read that redirection as a notebook's wrapped stdout, which wraps every kernel call
    with a print of its buffer and logs "Graphical python shell detected" at each start."""
    done = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip().splitlines()[-1] == "pybuf False"
    assert "Graphical python shell" not in done.stderr
    assert "[Taichi]" not in done.stdout  # the banner went to stderr
