"""Trainable models: one class per architecture (``hashgrid``, ``mlp``) behind one interface
(``Model``), built from the settings by ``build_model``."""

from __future__ import annotations

from .base import Model
from .build import MODELS, build_model, event_settings, resolve_device
from .hashgrid import HashGridModel
from .mlp import MLPModel

__all__ = ["Model", "HashGridModel", "MLPModel", "MODELS", "build_model", "event_settings", "resolve_device"]
