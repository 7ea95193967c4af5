"""The ``eval``, ``render`` and ``bench`` settings (``configs/<stage>.yaml``), typed. The defaults live in
the YAML files only; the comments there say what each setting does."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from .core import Settings, setting

__all__ = ["EvalSettings", "RenderSettings", "BenchSettings", "NoiseSettings"]


@dataclass(frozen=True)
class EvalSettings(Settings):
    """``fastev eval RUN``: the protocol's fit and what is reported."""

    protocol: Literal["eventnerf"] = setting()
    also_log_variant: bool = setting()
    fit_eps: float = setting(gt=0)
    fit_gamma: float = setting(gt=0)
    log_variant_eps: float = setting(gt=0)
    lpips: bool | Literal["auto", "off"] = setting()
    max_views: int | None = setting(ge=1)
    chunk_rays: int = setting(ge=1)


@dataclass(frozen=True)
class RenderSettings(Settings):
    """``fastev render RUN``: the novel views, their video and the mesh."""

    trajectory: Literal["orbit", "file"] = setting()
    views: int = setting(ge=1)
    radius: float | None = setting(gt=0)
    elevation_deg: float = setting()
    fps: float = setting(gt=0)
    video: bool | Literal["auto"] = setting()
    depth: bool = setting()
    mesh: bool = setting()
    mesh_resolution: int = setting(ge=8)
    mesh_threshold: float = setting()
    chunk_rays: int = setting(ge=1)


@dataclass(frozen=True)
class NoiseSettings(Settings):
    """The simulator settings the noise suite turns up."""

    threshold_sigma: float = setting(ge=0)
    shot_noise_rate: float = setting(ge=0)
    leak_rate: float = setting(ge=0)
    refractory: float = setting(ge=0)


@dataclass(frozen=True)
class BenchSettings(Settings):
    """``fastev bench SUITE``: the runs' length, their curves and evaluation, the suites' own settings."""

    budget_s: float = setting(gt=0)
    steps: int | None = setting(ge=1, what="null or a positive integer")
    runs: list[str] | None = setting()
    resume: str | None = setting()
    stop_after_s: float | None = setting(gt=0, what="null or a positive float")
    curve_every: int = setting(ge=1)
    curve_growth: float = setting(ge=1)
    equal_times_s: list[float] = setting(gt=0, what="a list of training times in seconds, each > 0")
    mlp_budget_s: float | None = setting(gt=0, what="null or a positive float")
    mlp_curve_every: int | None = setting(ge=1, what="null or a positive int")
    start_target_db: float = setting(gt=0)
    start_budget_s: float | None = setting(gt=0, what="null or a positive float")
    start_curve_every: int = setting(ge=1)
    curve_views: int = setting(ge=1)
    eval_views: int = setting(ge=1)
    profile_steps: int = setting(ge=0)
    window_sizes: list[int] = setting(ge=1, what="a list of window sizes in frames, each an integer >= 1")
    noise: NoiseSettings = setting()
    noise_remedies: bool = setting()
    noise_filter_ms: float = setting(gt=0)
    quick: dict = setting()

    def __post_init__(self) -> None:
        self.check("window_sizes", len(self.window_sizes) > 0, "a list of window sizes in frames, each an integer >= 1")
        self.check(
            "mlp_budget_s",
            self.mlp_budget_s is None or self.steps is None,
            "null when bench.steps is set (equal steps)",
        )
