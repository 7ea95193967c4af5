"""Radiance fields: ``hashgrid`` (fast) and ``mlp`` (EventNeRF baseline)."""

from __future__ import annotations

from .base import Field

ARCHS = ("hashgrid", "mlp")


def make_field(arch: str, aabb, channels: int, train_cfg: dict) -> Field:
    """Build the field named ``arch`` from the ``train`` config section."""
    if arch == "hashgrid":
        from .hashgrid import HashGridField

        return HashGridField(aabb, channels, train_cfg["hashgrid"])
    if arch == "mlp":
        from .mlp import MLPField

        return MLPField(aabb, channels, train_cfg["mlp"])
    from ..errors import InputError

    raise InputError("config", "train.arch", f"one of {ARCHS}", repr(arch))
