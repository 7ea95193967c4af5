"""Mixed precision for the MLP baseline: EventNeRF trains under ``torch.cuda.amp``, float16 autocast
with one GradScaler for both networks' optimisers.

``train.mlp.amp`` turns it on for CUDA; on the CPU the MLP trains in float32 (see configs/train.yaml).
The renderer autocasts the networks (``Renderer.amp``: their outputs are all autocast changes, the
sampling and the losses run in float32 under it too); this module holds the scaler. Switched off,
every method is the plain float32 step: backward, then each optimiser's step.
"""

from __future__ import annotations

import torch

from ..model.fused_adam import FusedAdam
from ..settings.train import TrainSettings

__all__ = ["MixedPrecision", "precision_for", "scale_learning_rates"]


class MixedPrecision:
    """A GradScaler shared by all optimisers, or (``enabled`` false) none."""

    def __init__(self, enabled: bool, device_type: str):
        self.enabled = bool(enabled)
        self.device_type = device_type
        self.scaler = torch.amp.GradScaler(device_type, enabled=self.enabled)
        self.skipped = 0  # optimiser steps the scaler skipped (a gradient overflowed float16), this process

    @property
    def name(self) -> str:
        return "float16 autocast + GradScaler" if self.enabled else "float32"

    def backward(self, total: torch.Tensor) -> None:
        self.scaler.scale(total).backward()

    def step(self, optimizers: list[FusedAdam]) -> None:
        """Each optimiser's step (skipped, with the scale lowered, where a gradient overflowed), then the
        scale's update. An optimiser none of whose parameters has a gradient is left out: the scaler
        has no overflow check for it, and its step would change nothing."""
        before = self.scaler.get_scale() if self.enabled else None  # a host sync, on the float16 path only
        for opt in optimizers:
            if self.enabled and not any(p.grad is not None for g in opt.param_groups for p in g["params"]):
                continue
            self.scaler.step(opt)
        self.scaler.update()
        if self.enabled and self.scaler.get_scale() < before:  # the scale drops only where it skipped
            self.skipped += 1

    def scalars(self) -> dict[str, float]:
        """The scale and the skipped steps so far, for the log (empty in float32): a run whose every step
        overflows would otherwise look like one that does not learn."""
        if not self.enabled:
            return {}
        return {"grad_scale": float(self.scaler.get_scale()), "amp_skipped_steps": float(self.skipped)}

    def state_dict(self) -> dict:
        return self.scaler.state_dict() | ({"skipped": self.skipped} if self.enabled else {})

    def load_state_dict(self, state: dict) -> None:
        if self.enabled and state:
            state = dict(state)
            self.skipped = int(state.pop("skipped", 0))
            self.scaler.load_state_dict(state)


def precision_for(tcfg: TrainSettings, device: torch.device) -> MixedPrecision:
    """The precision a run trains in: ``train.mlp.amp`` on a CUDA device for the MLP, else float32."""
    on = tcfg.arch == "mlp" and tcfg.mlp.amp and device.type == "cuda"
    return MixedPrecision(on, device.type)


def scale_learning_rates(optimizers: list[FusedAdam], ratio: float) -> None:
    """Multiply every parameter group's learning rate by ``ratio`` (a rollback's decay)."""
    for opt in optimizers:
        for g in opt.param_groups:
            g["lr"] = g["lr"] * ratio
