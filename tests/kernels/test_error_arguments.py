"""Every refusal of the kernels names its argument(s) the one way, ``"ARGUMENT: expected ..."``, so that
``KernelInputError.argument`` says which one was refused and tests need not read the wording."""

from __future__ import annotations

import ast
import pickle
from pathlib import Path

import pytest

import fastev_kernels
from fastev_kernels import KernelInputError
from kernel_support import refused

SOURCES = sorted(Path(fastev_kernels.__file__).parent.glob("*.py"))


def _text(node: ast.expr) -> str | None:
    """The message a string or f-string gives, each ``{...}`` standing as ``x``; None for anything else."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return node.value
    if isinstance(node, ast.JoinedStr):
        return "".join(v.value if isinstance(v, ast.Constant) else "x" for v in node.values)
    return None


def _messages() -> list[tuple[str, str]]:
    """(where, message) of every raise site: ``KernelInputError(...)`` calls, and the ``(bad, message)``
    pairs handed to ``check_values``/``fetch_checked`` (a 2-tuple of a flag expression and a string)."""
    found = []
    for path in SOURCES:
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            where = f"{path.name}:{getattr(node, 'lineno', '?')}"
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "KernelInputError":
                message = _text(node.args[0])
                if message is None:  # check_values / fetch_checked re-raising a pair's message
                    assert isinstance(node.args[0], ast.Name), where
                    continue
                found.append((where, message))
            elif isinstance(node, ast.Tuple) and len(node.elts) == 2 and not isinstance(node.elts[0], ast.Constant):
                message = _text(node.elts[1])
                if message is not None:
                    found.append((where, message))
            elif isinstance(node, ast.Assign) and _text(node.value) and ": expected " in _text(node.value):
                found.append((where, _text(node.value)))  # a message kept in a name first
    return found


def test_every_raise_site_names_its_argument():
    messages = _messages()
    assert len(messages) > 50  # the scan sees the raise sites
    for where, message in messages:
        assert KernelInputError(message).argument, where  # the constructor refuses any other form


@pytest.mark.parametrize(
    "message, argument",
    [
        ("rays_d: expected unit directions", "rays_d"),
        ("near, far: expected 0 <= near <= far, got near=2, far=1", "near, far"),
        ("grid.bitfield: expected dtype torch.uint8, got torch.int32", "grid.bitfield"),
        ("patch_grid[0]: expected an integer in [1, 1048576], got 1.7", "patch_grid[0]"),
    ],
)
def test_argument_comes_from_the_message_and_survives_pickling(message, argument):
    e = KernelInputError(message)
    assert e.argument == argument and str(e) == message and isinstance(e, ValueError)
    assert pickle.loads(pickle.dumps(e)).argument == argument  # raised in a worker, read in the driver


@pytest.mark.parametrize("message", ["rays_d is not a unit direction", "expected unit directions", ": expected x", 3])
def test_a_message_that_names_no_argument_is_a_bug_of_its_raise_site(message):
    with pytest.raises(TypeError):
        KernelInputError(message)


def test_refused_fails_for_another_argument_or_no_refusal():
    with refused("near, far"):
        raise KernelInputError("near, far: expected 0 <= near <= far")
    with pytest.raises(AssertionError, match="'rays_o'"), refused("rays_d"):
        raise KernelInputError("rays_o: expected finite origins")
    with pytest.raises(pytest.fail.Exception), refused("rays_d"):
        pass
