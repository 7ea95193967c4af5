"""Radiance fields: ``hashgrid`` (fast) and ``mlp`` (EventNeRF baseline)."""

from __future__ import annotations

from ..settings.train import TrainSettings
from .base import Field

ARCHS = ("hashgrid", "mlp")


def make_field(arch: str, aabb, channels: int, train: TrainSettings) -> Field:
    """Build the field named ``arch`` (hashgrid | mlp) from its section of the ``train`` settings."""
    if arch == "hashgrid":
        from .hashgrid import HashGridField

        return HashGridField(aabb, channels, train.hashgrid)
    if arch == "mlp":
        from .mlp import MLPField

        return MLPField(aabb, channels, train.mlp)
    from ..errors import InputError

    raise InputError("config", "train.arch", f"one of {ARCHS}", repr(arch))
