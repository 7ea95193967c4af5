"""fastev.settings.core: dataclasses built from YAML mappings, every value checked once, errors that name the
setting and where its value came from."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import pytest

from error_support import input_error
from fastev.settings.core import Settings, build, setting, to_dict


@dataclass(frozen=True)
class Inner(Settings):
    weight: float = setting(ge=0)
    cap: float | None = setting(gt=0)


@dataclass(frozen=True)
class Outer(Settings):
    steps: int = setting(ge=1)
    mode: Literal["a", "b"] = setting()
    nodes: tuple[int, int] = setting(ge=2)
    quotas: list[int] = setting(ge=0)
    flag: bool = setting()
    name: str = setting()
    tau: float | Literal["scene"] | None = setting(gt=0)
    inner: Inner = setting()
    extra: dict = setting()

    def __post_init__(self):
        self.check("inner.weight", self.inner.weight <= self.steps, f"at most steps ({self.steps})")


GOOD = {
    "steps": 3.0,
    "mode": "a",
    "nodes": [17, 17],
    "quotas": [1, 2],
    "flag": True,
    "name": "x",
    "tau": "scene",
    "inner": {"weight": "1e-2", "cap": None},
    "extra": {"any": 1},
}


def test_values_are_checked_and_converted():
    o = build(Outer, GOOD, "train")
    assert o.steps == 3 and isinstance(o.steps, int) and o.nodes == (17, 17) and o.inner.weight == 0.01
    assert o.tau == "scene" and o.inner.cap is None
    assert to_dict(o) == {**GOOD, "steps": 3, "inner": {"weight": 0.01, "cap": None}}
    assert build(Outer, {**GOOD, "tau": 0.5}, "train").tau == 0.5


@pytest.mark.parametrize(
    "key, value, field",
    [
        ("steps", 0, "train.steps"),
        ("steps", 2.5, "train.steps"),
        ("steps", True, "train.steps"),
        ("mode", "c", "train.mode"),
        ("nodes", [17], "train.nodes"),
        ("nodes", [1, 17], "train.nodes[0]"),
        ("quotas", [1, -1], "train.quotas[1]"),
        ("flag", "yes", "train.flag"),
        ("name", 3, "train.name"),
        ("tau", -1, "train.tau"),
        ("tau", "always", "train.tau"),
        ("inner", {"weight": -1, "cap": None}, "train.inner.weight"),
        ("inner", {"weight": 1, "cap": None, "bogus": 1}, "train.inner.bogus"),
        ("extra", [1], "train.extra"),
        ("steps", float("nan"), "train.steps"),
    ],
)
def test_bad_values_name_the_setting_and_their_source(key, value, field):
    sources = {field.split("[")[0]: "presets/mine.yaml"}
    with input_error(field, where="presets/mine.yaml"):
        build(Outer, {**GOOD, key: value}, "train", sources)


def test_cross_field_checks_name_the_setting():
    with input_error("train.inner.weight", where="command line"):
        build(Outer, {**GOOD, "inner": {"weight": 5, "cap": None}}, "train", {"train.inner": "command line"})


def test_missing_and_unknown_keys():
    with input_error("train.flag"):
        build(Outer, {k: v for k, v in GOOD.items() if k != "flag"}, "train")
    with input_error("train.stpes") as e:
        build(Outer, {**GOOD, "stpes": 3}, "train")
    assert e.value.got == "unknown key"
