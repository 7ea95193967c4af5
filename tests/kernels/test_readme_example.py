"""kernels/README.md's example runs as written, and its backward reaches the parameters."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

README = Path(__file__).resolve().parents[2] / "kernels" / "README.md"


@pytest.mark.cpu_only("the README's example is CPU code")
def test_the_readme_example_runs_and_back_propagates():
    (block,) = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    namespace: dict = {}
    exec(compile(block, "kernels/README.md python block", "exec"), namespace)
    assert namespace["s"].t_starts.numel() > 0
    modules = [v for v in namespace.values() if isinstance(v, torch.nn.Module)]
    assert {"enc", "head"} <= set(namespace) and len(modules) >= 2
    assert all(p.grad is not None and bool(p.grad.abs().sum() > 0) for m in modules for p in m.parameters())
