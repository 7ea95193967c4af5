"""kernels/examples/event_loss.py, the kernels reused in another renderer: written against fastev_kernels
alone, its event loss falls when it fits a field to a synthetic scene's events."""

from __future__ import annotations

import ast
import inspect

from fastev_kernels import testing
from fastev_kernels.examples import event_loss
from kernel_support import DEVICE


def test_the_example_imports_nothing_but_torch_and_the_kernels():
    tree = ast.parse(inspect.getsource(event_loss))
    nodes = list(ast.walk(tree))
    roots = {alias.name.split(".")[0] for node in nodes if isinstance(node, ast.Import) for alias in node.names}
    roots |= {node.module.split(".")[0] for node in nodes if isinstance(node, ast.ImportFrom) and node.level == 0}
    assert roots == {"__future__", "argparse", "math", "torch", "fastev_kernels"}


def test_the_event_loss_falls_and_the_kernels_do_the_rendering():
    pixels, polarity = event_loss.simulate_events(16, DEVICE)
    assert pixels.numel() > 100 and set(polarity.unique().tolist()) == {-1.0, 1.0}  # events of both signs
    with testing.count_launches() as launches:
        losses = event_loss.fit(steps=30, device=DEVICE)
    assert len(losses) == 30 and losses[-1] < 0.05 * losses[0]  # about 1 % of the first step's, seeds 0-2
    # the target's two poses marched once; every step both poses marched, encoded and composited, and back
    assert launches["march_rays.count"] == 2 + 60 and launches["composite.backward"] == 60
    assert launches["hash_encode.forward"] >= 60 and launches["hash_encode.backward"] == 60
