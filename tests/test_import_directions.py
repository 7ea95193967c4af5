"""Stages import only from earlier ones: the simulator and the scene never from training, evaluation never
from the trainer, the model and the settings never from training, the kernels never from fastev."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _imports(folder: Path, package: str) -> set[tuple[str, str]]:
    """(file, absolute module) of every import under ``folder`` (``package`` its dotted name)."""
    found = set()
    for path in folder.rglob("*.py"):
        # a module's (and a package __init__'s) relative imports start at the package that holds it
        here = [*package.split("."), *path.relative_to(folder).with_suffix("").parts][:-1]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = here[: len(here) - node.level + 1] if node.level else []
                module = ".".join([*base, node.module] if node.module else base)
                found |= {(path.name, module)} | {(path.name, f"{module}.{a.name}") for a in node.names}
            elif isinstance(node, ast.Import):
                found |= {(path.name, a.name) for a in node.names}
    return found


@pytest.mark.parametrize(
    "folder, forbidden",
    [
        ("fastev/sim", ("fastev.train", "fastev.evaluation", "fastev.model")),
        ("fastev/scene", ("fastev.train", "fastev.evaluation", "fastev.sim", "fastev.priors")),
        ("fastev/priors", ("fastev.train", "fastev.evaluation")),
        ("fastev/model", ("fastev.train", "fastev.evaluation")),
        ("fastev/settings", ("fastev.train", "fastev.evaluation", "fastev.model")),
        ("fastev/evaluation", ("fastev.train.trainer",)),
        ("kernels/fastev_kernels", ("fastev.",)),
    ],
)
def test_no_module_imports_from_a_later_stage(folder, forbidden):
    package = folder.replace("kernels/", "").replace("/", ".")
    bad = sorted(
        f"{name}: {module}"
        for name, module in _imports(ROOT / folder, package)
        if any(module == f.rstrip(".") or module.startswith(f.rstrip(".") + ".") for f in forbidden)
    )
    assert not bad, bad


def test_the_checker_sees_a_relative_import(tmp_path):
    (tmp_path / "a.py").write_text("from ..train.trainer import Trainer\n")
    assert ("a.py", "fastev.train.trainer.Trainer") in _imports(tmp_path, "fastev.sim")
