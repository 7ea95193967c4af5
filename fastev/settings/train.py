"""The ``train`` settings (``configs/train.yaml``), typed: one dataclass per section, every range and every
check between settings here, once. The defaults live in the YAML file only; the comments there say what
each setting does."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from .core import Settings, setting

__all__ = [
    "TrainSettings",
    "EventSettings",
    "WindowSettings",
    "SamplingSettings",
    "LossSettings",
    "HashGridSettings",
    "MLPSettings",
    "DivergenceSettings",
    "SAMPLING_STRATEGIES",
]

SAMPLING_STRATEGIES = ("eventnerf_pixels", "density_patches", "random_patches", "anchor_patches")


@dataclass(frozen=True)
class EventSettings(Settings):
    """The event model: C, log(I^gamma + eps), the background, learned thresholds, the refractory bound."""

    contrast_threshold: float | None = setting(gt=0)
    log_eps: float | None = setting(gt=0)
    gamma: float | None = setting(gt=0)
    default_contrast_threshold: float = setting(gt=0)
    default_log_eps: float = setting(gt=0)
    default_gamma: float = setting(gt=0)
    background: float = setting(
        ge=0,
        le=1,
        what="a grey level in [0, 1] (the constant intensity behind the object; EventNeRF's 159/255 = 0.6235)",
    )
    learn_threshold: bool = setting()
    pixel_thresholds: bool = setting()
    pixel_threshold_lr: float = setting(gt=0)
    pixel_threshold_reg: float = setting(ge=0)
    pixel_threshold_after: int = setting(ge=0)
    pixel_threshold_local_px: int | None = setting(ge=1, what="null or a whole number of pixels >= 1")
    refractory_s: float | Literal["scene"] | None = setting(
        gt=0, what="null, scene, or the sensor's refractory period in seconds (> 0)"
    )
    refractory_slack: float = setting(ge=1)
    refractory_grad: bool = setting()


@dataclass(frozen=True)
class WindowSettings(Settings):
    """The training windows (drawn once, seeded, so that the priors and training agree)."""

    max_frames: int = setting(ge=1)
    min_frames: int = setting(ge=1)
    seed: int = setting(ge=0)
    windows_per_step: int = setting(ge=1)
    end_frames: Literal["all", "after_max"] = setting()
    events_only_fps: float = setting(gt=0)

    def __post_init__(self) -> None:
        self.check(
            "min_frames", self.min_frames <= self.max_frames, f"at most train.window.max_frames ({self.max_frames})"
        )


@dataclass(frozen=True)
class SamplingSettings(Settings):
    """Which pixels of which windows a step renders (``fastev.sampling``) and how many."""

    strategy: Literal["density_patches", "eventnerf_pixels", "random_patches", "anchor_patches"] = setting()
    rays_per_step: int = setting(ge=1)
    adaptive_rays: bool = setting()
    target_samples: int = setting(ge=1)
    max_rays_per_step: int = setting(ge=1)
    max_samples_per_step: int | None = setting(ge=1)
    event_fraction: float = setting(ge=0, le=1)
    with_replacement: bool = setting()
    patch_size: int = setting(ge=2)
    density_rule: Literal["linear", "quotas"] = setting()
    linear_offset: float = setting(ge=0)
    quotas: list[int] = setting(ge=0)
    prefetch: bool = setting()

    def __post_init__(self) -> None:
        n = self.patch_size
        if self.strategy == "density_patches":
            self.check("patch_size", n * n <= 255, "n with n*n <= 255 for density_patches")
        if self.density_rule == "quotas":
            self.check("quotas", len(self.quotas) == n * n + 1, f"{n * n + 1} numbers (one per n_e = 0..{n * n})")

    @property
    def uses_patches(self) -> bool:
        return self.strategy != "eventnerf_pixels"


@dataclass(frozen=True)
class WeightSettings(Settings):
    weight: float = setting(ge=0)


@dataclass(frozen=True)
class GradLossSettings(Settings):
    weight: float = setting(ge=0)
    max_flow_px: float | None = setting(gt=0, what="null or a number of pixels > 0")
    min_flow_px: float = setting(ge=0)

    def __post_init__(self) -> None:
        cap = self.max_flow_px
        self.check(
            "min_flow_px",
            cap is None or self.min_flow_px < cap,
            "a number of pixels >= 0" + (f" and below max_flow_px ({cap})" if cap is not None else ""),
        )


@dataclass(frozen=True)
class GeoLossSettings(Settings):
    weight: float = setting(ge=0)
    opacity_threshold: float = setting(ge=0)
    opacity_warmup_steps: int = setting(ge=0)
    flow: Literal["derotated", "magnitude"] = setting()


@dataclass(frozen=True)
class LossSettings(Settings):
    """The losses' weights and their own settings."""

    event: WeightSettings = setting()
    grad: GradLossSettings = setting()
    ldist: WeightSettings = setting()
    geo: GeoLossSettings = setting()

    def weight(self, name: str) -> float:
        """The weight of loss ``name`` (event, grad, ldist, geo)."""
        return getattr(self, name).weight

    @property
    def uses_prior(self) -> bool:
        """Whether a loss reads the motion prior (the gradient or the geometry loss)."""
        return self.grad.weight > 0 or self.geo.weight > 0


@dataclass(frozen=True)
class HashGridSettings(Settings):
    """The hash-grid field, its occupancy grid and its marching (``train.arch: hashgrid``)."""

    n_levels: int = setting(ge=1)
    n_features: int = setting(ge=1)
    log2_table_size: int = setting(ge=1)
    base_resolution: int = setting(ge=1)
    finest_resolution: int = setting(ge=1)
    hidden: int = setting(ge=1)
    geo_features: int = setting(ge=0)
    color_layers: int = setting(ge=0)
    lr: float = setting(gt=0)
    eps: float = setting(gt=0)
    weight_decay: float = setting(ge=0)
    grid_resolution: int = setting(ge=1)
    grid_cascades: int = setting(ge=1)
    grid_ema_decay: float = setting(ge=0, le=1)
    grid_threshold: float = setting(ge=0)
    grid_warmup_steps: int = setting(ge=0)
    grid_update_every: int = setting(ge=1)
    grid_reopen_opacity: float | None = setting(gt=0, le=1, what="null or an opacity in (0, 1]")
    step_size: float = setting(gt=0)
    max_samples_per_ray: int = setting(ge=1)
    render_max_samples: int = setting(ge=1)
    render_min_transmittance: float = setting(ge=0, lt=1, what="a transmittance in [0, 1)")
    density_bias: float = setting()
    half_table_reads: bool = setting()


@dataclass(frozen=True)
class MLPSettings(Settings):
    """EventNeRF's MLP baseline (``train.arch: mlp``)."""

    pos_freqs: int = setting(ge=0)
    dir_freqs: int = setting(ge=0)
    depth: int = setting(ge=1)
    width: int = setting(ge=2)
    skip: int = setting(ge=0)
    activation: Literal["tanh", "relu"] = setting()
    sigma_init_gain: float = setting(ge=0, what="a number >= 0 (0: PyTorch's default init)")
    coarse_samples: int = setting(ge=1)
    fine_samples: int = setting(ge=0)
    lr: float = setting(gt=0)
    use_viewdirs: bool = setting()
    chunk: int = setting(ge=1)
    amp: bool = setting()
    ray_bounds: Literal["box", "sphere"] = setting()
    frame: Literal["world", "sphere"] = setting()
    sphere: list[float] | None = setting(what="null (from the cameras) or [cx, cy, cz, radius] in metres, radius > 0")
    shared_start_samples: bool = setting()

    def __post_init__(self) -> None:
        s = self.sphere
        self.check(
            "sphere",
            s is None or (len(s) == 4 and s[3] > 0),
            "null (from the cameras) or [cx, cy, cz, radius] in metres, radius > 0",
        )
        self.check(
            "coarse_samples",
            self.ray_bounds != "sphere" or self.coarse_samples >= 2,
            "at least 2 with ray_bounds sphere (EventNeRF's points run from near to far)",
        )


@dataclass(frozen=True)
class DivergenceSettings(Settings):
    """What counts as divergence, and the rollbacks to the last good checkpoint."""

    max_loss: float = setting(gt=0)
    max_rollbacks: int = setting(ge=0)
    lr_decay_on_rollback: float = setting(gt=0)


@dataclass(frozen=True)
class TrainSettings(Settings):
    """Every setting of ``fastev train`` (``configs/train.yaml``)."""

    arch: Literal["hashgrid", "mlp"] = setting()
    steps: int = setting(ge=1)
    time_budget_s: float | None = setting(gt=0)
    seed: int = setting(ge=0)
    device: Literal["auto", "cpu", "cuda"] = setting()
    event: EventSettings = setting()
    window: WindowSettings = setting()
    sampling: SamplingSettings = setting()
    losses: LossSettings = setting()
    hashgrid: HashGridSettings = setting()
    mlp: MLPSettings = setting()
    near: float | None = setting(gt=0)
    far: float | None = setting(gt=0)
    min_camera_travel: float = setting(ge=0)
    log_every: int = setting(ge=1)
    value_checks_every: int = setting(ge=1, what="a whole number of steps >= 1 (1: check every step)")
    tensorboard: bool | Literal["auto"] = setting()
    val_every: int = setting(ge=0)
    val_views: int = setting(ge=0)
    checkpoint_every: int = setting(ge=1)
    keep_checkpoints: int = setting(ge=1)
    divergence: DivergenceSettings = setting()
    progress: bool = setting()

    def __post_init__(self) -> None:
        self.check(
            "losses.grad.weight",
            not (self.sampling.strategy == "eventnerf_pixels" and self.losses.grad.weight > 0),
            "0 with sampling.strategy eventnerf_pixels (the gradient loss needs patches: use a patch strategy)",
        )
        self.check(
            "losses.ldist.weight",
            not (self.losses.ldist.weight > 0 and self.arch != "mlp"),
            "0 with train.arch hashgrid (the distortion loss is the MLP baseline's, EventNeRF's)",
        )

    @property
    def field(self) -> HashGridSettings | MLPSettings:
        """The section of the field that ``arch`` names."""
        return self.hashgrid if self.arch == "hashgrid" else self.mlp
