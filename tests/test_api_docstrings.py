"""The API reference's rule: every public function and class of fastev_kernels (each module's ``__all__``)
and of fastev's notebook entry points has a Google-style docstring that pdoc renders (tools/api_docs.sh).

- ``Args:`` names every parameter besides self / cls (``*checks`` as ``checks``; several may share an
  entry, ``near, far: ...``); a class names its constructor's (``Attributes:`` for a dataclass's fields);
- ``Returns:`` when the return annotation is not None, ``Returns:`` or ``Yields:`` when there is none
  (a context manager, an untyped helper);
- public methods (and properties: a docstring) of those classes, defined in the class itself, likewise.

Import-time only: nothing runs but ``inspect``.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import re
from pathlib import Path

import pytest

KERNEL_MODULES = [
    "fastev_kernels",
    "fastev_kernels.backend",
    "fastev_kernels.compositing",
    "fastev_kernels.event_warp",
    "fastev_kernels.hash_encoding",
    "fastev_kernels.marching",
    "fastev_kernels.occupancy",
    "fastev_kernels.patch_grad",
    "fastev_kernels.testing",
]

# fastev's entry points that a notebook calls: a module name alone means its whole __all__
FASTEV_ENTRY_POINTS = {
    "fastev.scene.formats": [
        "read_recording",
        "write_scene",
        "detect_format",
        "read_poses",
        "read_intrinsics",
        "ReadOptions",
        "Recording",
    ],
    "fastev.scene.convert": None,
    "fastev.scene.scene": ["Scene", "SceneMeta", "GroundTruth"],
    "fastev.scene.events": None,
    "fastev.scene.trajectory": None,
    "fastev.evaluation.protocol": None,
    "fastev.sim.simulate": ["simulate", "make_renderer"],
    "fastev.viewer.views": None,
    "fastev.viewer.server": None,
    "fastev.video": None,
    "fastev.plots": None,
}

SECTION = re.compile(r"^(?P<indent> *)(?P<name>Args|Arguments|Attributes|Returns|Yields|Raises|Example|Examples):\s*$")


def sections(doc: str) -> dict[str, list[str]]:
    """Google-style section name -> its body lines (indented under the heading)."""
    out, name, indent = {}, None, 0
    for line in doc.splitlines():
        m = SECTION.match(line)
        if m:
            name, indent = m["name"], len(m["indent"])
            out[name] = []
        elif name is not None:
            if line.strip() and len(line) - len(line.lstrip()) <= indent:
                name = None
            else:
                out[name].append(line)
    return out


def documented_names(body: list[str]) -> set[str]:
    """Names of an Args section's entries (``name:``, ``name (type):``, ``a, b:``, ``*name:``)."""
    body = [b for b in body if b.strip()]
    if not body:
        return set()
    first = min(len(b) - len(b.lstrip()) for b in body)
    names = set()
    for b in body:
        if len(b) - len(b.lstrip()) != first or ":" not in b:
            continue
        head = re.sub(r"\([^)]*\)", "", b.split(":", 1)[0])
        names.update(n.strip().lstrip("*") for n in head.split(","))
    return names


def problems_of_callable(fn, label: str, *, skip_first: bool = False, returns: bool = True) -> list[str]:
    doc = inspect.getdoc(fn)
    if not doc:
        return [f"{label}: no docstring"]
    found = sections(doc)
    out = []
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):
        return out
    params = list(sig.parameters.values())
    if skip_first and params:
        params = params[1:]
    names = {p.name for p in params}
    if names:
        body = found.get("Args", found.get("Arguments"))
        if body is None:
            out.append(f"{label}: no Args: section for {sorted(names)}")
        else:
            missing = names - documented_names(body)
            if missing:
                out.append(f"{label}: Args: does not name {sorted(missing)}")
    if returns:
        ann = sig.return_annotation
        if ann is inspect.Signature.empty:
            if "Returns" not in found and "Yields" not in found:
                out.append(f"{label}: no return annotation and no Returns: / Yields: section")
        elif ann not in (None, "None") and "Returns" not in found:
            out.append(f"{label}: returns {ann}, no Returns: section")
    return out


def own_init(cls):
    """The class's __init__ when fastev or fastev_kernels defines it (a dataclass's too), else None."""
    for klass in cls.__mro__:
        if "__init__" in vars(klass):
            mod = getattr(klass, "__module__", "")
            return klass.__init__ if mod.startswith(("fastev", "fastev_kernels")) else None
    return None


def problems_of_class(cls, label: str) -> list[str]:
    doc = inspect.getdoc(cls)
    if not doc or doc == inspect.getdoc(object):
        return [f"{label}: no docstring"]
    out = []
    init = own_init(cls)
    if init is not None:
        params = list(inspect.signature(init).parameters.values())[1:]
        names = {p.name for p in params}
        found = sections(doc)
        keys = ("Args", "Arguments", "Attributes") if dataclasses.is_dataclass(cls) else ("Args", "Arguments")
        body = next((found[k] for k in keys if k in found), None)
        if names and body is None:
            want = "Args: or Attributes:" if dataclasses.is_dataclass(cls) else "Args:"
            out.append(f"{label}: no {want} section for the constructor's {sorted(names)}")
        elif names:
            missing = names - documented_names(body)
            if missing:
                out.append(f"{label}: the constructor's {sorted(missing)} are not documented")
    for name, member in vars(cls).items():
        if name.startswith("_"):
            continue
        where = f"{label}.{name}"
        if isinstance(member, property):
            if not inspect.getdoc(member):
                out.append(f"{where}: property without a docstring")
        elif isinstance(member, classmethod | staticmethod):
            out += problems_of_callable(member.__func__, where, skip_first=isinstance(member, classmethod))
        elif inspect.isfunction(member):
            out += problems_of_callable(member, where, skip_first=True)
    return out


def public_objects(module_name: str, names: list[str] | None):
    mod = importlib.import_module(module_name)
    for name in names if names is not None else mod.__all__:
        obj = getattr(mod, name)
        if inspect.isclass(obj) or callable(obj):
            yield f"{module_name}.{name}", obj


def problems(module_name: str, names: list[str] | None = None) -> list[str]:
    out = []
    for label, obj in public_objects(module_name, names):
        out += problems_of_class(obj, label) if inspect.isclass(obj) else problems_of_callable(obj, label)
    return out


@pytest.mark.parametrize("module_name", KERNEL_MODULES)
def test_kernel_docstrings(module_name):
    assert problems(module_name) == []


@pytest.mark.parametrize("module_name", sorted(FASTEV_ENTRY_POINTS))
def test_entry_point_docstrings(module_name):
    assert problems(module_name, FASTEV_ENTRY_POINTS[module_name]) == []


def test_the_reference_renders_every_module_the_rule_covers():
    script = (Path(__file__).resolve().parents[1] / "tools" / "api_docs.sh").read_text()
    listed = set(re.search(r"^modules=\((.*?)^\)", script, re.S | re.M)[1].split())
    assert set(KERNEL_MODULES) | set(FASTEV_ENTRY_POINTS) <= listed
    for name in listed:  # pdoc imports each one
        importlib.import_module(name)


def test_the_rule_can_fail():
    def bare(x, y: int) -> int:
        """Adds.

        Args:
            x: one number.
        """
        return x + y

    class Box:
        """A box."""

        def __init__(self, side: float):
            self.side = side

        def volume(self) -> float:
            """Cubic metres."""
            return self.side**3

    Box.__module__ = "fastev.box"
    assert problems_of_callable(bare, "bare") == [
        "bare: Args: does not name ['y']",
        "bare: returns int, no Returns: section",
    ]
    assert problems_of_class(Box, "Box") == [
        "Box: no Args: section for the constructor's ['side']",
        "Box.volume: returns float, no Returns: section",
    ]
