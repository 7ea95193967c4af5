"""The README's Python examples run as written (CPU)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_the_readme_has_python_examples():
    assert len(BLOCKS) >= 2


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_example_runs(index):
    namespace: dict = {}
    exec(compile(BLOCKS[index], f"README.md python block {index}", "exec"), namespace)
    # every example ends by back-propagating into its parameters: something must have a gradient
    import torch

    grads = [v.grad for v in namespace.values() if isinstance(v, torch.Tensor) and v.requires_grad]
    params = [p.grad for v in namespace.values() if isinstance(v, torch.nn.Module) for p in v.parameters()]
    assert any(g is not None and bool(g.abs().sum() > 0) for g in grads + params)
