"""The field's evaluation protocol (EventNeRF metric/main.py, reused by PAEv3d).

Events fix brightness only up to an affine map in log space, so before any metric, per colour
channel, fit f(GT) ~ A f(pred) + B by least squares pooled over all pixels of all test views, with
f(v) = log(v^gamma + eps) (gamma 2.2, eps 0.1), map back with g(y) = max(0, exp(y) - eps)^(1/gamma),
and compute PSNR over the pooled pixels, SSIM (skimage's definition, data_range 1) and LPIPS (alex) per image,
averaged; colour images also get each channel's PSNR over its own pooled pixels (R, G, B). The
"log" variant (Robust e-NeRF) fits in plain log intensity, log(v + eps).
Every number says which variant produced it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..config import stage_settings
from ..scene.bayer import CHANNEL_NAMES
from ..settings.stages import EvalSettings

__all__ = [
    "AffineFit",
    "fit_affine",
    "apply_affine",
    "psnr",
    "psnr_channels",
    "ssim_image",
    "ssim_mean",
    "depth_errors",
    "evaluate_images",
    "lpips_status",
]


@dataclass
class AffineFit:
    """Per-channel A, B of f(GT) ~ A f(pred) + B in the named space.

    Attributes:
        space: "eventnerf" (f(v) = log(v^gamma + eps)) or "log" (f(v) = log(v + eps)).
        A: [C] float64 scale per colour channel.
        B: [C] float64 offset per colour channel.
        gamma: the exponent of the "eventnerf" space (unused by "log").
        eps: the offset inside the log.
    """

    space: str  # "eventnerf" (log(v^gamma + eps)) or "log" (log(v + eps))
    A: np.ndarray  # [C]
    B: np.ndarray  # [C]
    gamma: float
    eps: float

    def forward(self, v: np.ndarray) -> np.ndarray:
        """f, display values to the fit's space.

        Args:
            v: display values in [0, 1], any shape (negative ones clipped to 0).

        Returns:
            f(v) of the same shape: log(v^gamma + eps) or log(v + eps).
        """
        v = np.clip(v, 0, None)
        return np.log(v**self.gamma + self.eps) if self.space == "eventnerf" else np.log(v + self.eps)

    def inverse(self, y: np.ndarray) -> np.ndarray:
        """g, the inverse of f: the fit's space back to display values.

        Args:
            y: values in the fit's space, any shape.

        Returns:
            g(y) of the same shape: max(0, exp(y) - eps)^(1/gamma), or max(0, exp(y) - eps) for "log".
        """
        if self.space == "eventnerf":
            return np.maximum(0.0, np.exp(y) - self.eps) ** (1.0 / self.gamma)
        return np.maximum(0.0, np.exp(y) - self.eps)


def _channels(a: np.ndarray) -> np.ndarray:
    """[V, H, W] or [V, H, W, C] -> [V, H, W, C] float64."""
    a = np.asarray(a, dtype=np.float64)
    return a[..., None] if a.ndim == 3 else a


def fit_affine(
    pred: np.ndarray, gt: np.ndarray, space: str = "eventnerf", gamma: float = 2.2, eps: float = 0.1
) -> AffineFit:
    """Least-squares A, B per channel, pooled over all pixels of all views.

    Args:
        pred, gt: [V, H, W] or [V, H, W, C] display values in [0, 1] (the same shape).
        space: "eventnerf" (log(v^gamma + eps), EventNeRF's protocol) or "log" (log(v + eps)).
        gamma: the exponent of the "eventnerf" space.
        eps: the offset inside the log.

    Returns:
        The :class:`AffineFit`: A, B per channel (one for [V, H, W]).

    Raises:
        ValueError: when the shapes differ.
    """
    p, g = _channels(pred), _channels(gt)
    if p.shape != g.shape:
        raise ValueError(f"prediction shape {p.shape} differs from ground truth {g.shape}")
    fit = AffineFit(space, np.ones(p.shape[-1]), np.zeros(p.shape[-1]), gamma, eps)
    fp, fg = fit.forward(p), fit.forward(g)
    for c in range(p.shape[-1]):
        x, y = fp[..., c].ravel(), fg[..., c].ravel()
        X = np.stack([x, np.ones_like(x)], 1)
        (a, b), *_ = np.linalg.lstsq(X, y, rcond=None)
        fit.A[c], fit.B[c] = a, b
    return fit


def apply_affine(pred: np.ndarray, fit: AffineFit) -> np.ndarray:
    """Map predictions through the fit: g(A f(pred) + B).

    Args:
        pred: [V, H, W] or [V, H, W, C] display values in [0, 1] (C as in the fit).
        fit: the fit from :func:`fit_affine`.

    Returns:
        The mapped predictions, float64, same shape as ``pred``, clipped to [0, 1].
    """
    p = _channels(pred)
    out = np.clip(fit.inverse(fit.A * fit.forward(p) + fit.B), 0, 1)
    return out[..., 0] if np.asarray(pred).ndim == 3 else out


def psnr(pred: np.ndarray, gt: np.ndarray) -> float:
    """PSNR in dB over all pooled pixels (data range 1).

    Args:
        pred, gt: arrays of one shape (any), values in [0, 1].

    Returns:
        10 log10(1 / MSE) in dB; inf when they are equal.
    """
    mse = float(np.mean((np.asarray(pred, np.float64) - np.asarray(gt, np.float64)) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(1.0 / mse)


def psnr_channels(
    pred: np.ndarray,  # [V, H, W, 3] display values in [0, 1]
    gt: np.ndarray,  # [V, H, W, 3]
) -> dict[str, float] | None:
    """PSNR of each colour channel over its pooled pixels.

    Args:
        pred: [V, H, W, 3] display values in [0, 1].
        gt: [V, H, W, 3] ground truth in [0, 1].

    Returns:
        {"R": dB, "G": dB, "B": dB}; None for single-channel images ([V, H, W] or [V, H, W, 1]).
    """
    p, g = _channels(pred), _channels(gt)
    if p.shape[-1] != 3 or g.shape[-1] != 3:
        return None
    return {name: psnr(p[..., c], g[..., c]) for c, name in enumerate(CHANNEL_NAMES)}


_SSIM_WIN = 7  # skimage's defaults: 7 x 7 uniform window, sample covariance
_SSIM_K1, _SSIM_K2 = 0.01, 0.03


def ssim_image(
    pred: np.ndarray,  # [H, W] or [H, W, C] float in [0, 1]
    gt: np.ndarray,  # same shape
) -> float:
    """SSIM of one image, data range 1: skimage's ``structural_similarity(gt, pred, data_range=1,
    channel_axis=-1)`` with its defaults (7 x 7 uniform window, sample covariance, K1 0.01,
    K2 0.03, the border of 3 px left out, channels averaged), computed here with OpenCV box filters
    so that evaluation needs no scikit-image. The tests compare it with skimage.

    Args:
        pred: [H, W] or [H, W, C] float in [0, 1], at least 7 x 7 pixels.
        gt: the ground truth, the same shape.

    Returns:
        The mean SSIM, in [-1, 1] (1: identical).

    Raises:
        ValueError: when the shapes differ or the images are smaller than 7 x 7.
    """
    p, g = np.asarray(pred, dtype=np.float64), np.asarray(gt, dtype=np.float64)
    if p.shape != g.shape:
        raise ValueError(f"ssim: prediction {p.shape} and ground truth {g.shape} differ")
    if min(p.shape[:2]) < _SSIM_WIN:
        raise ValueError(f"ssim: images of at least {_SSIM_WIN} x {_SSIM_WIN} pixels, got {p.shape[:2]}")
    if p.ndim == 2:
        p, g = p[..., None], g[..., None]
    blur = lambda a: cv2.boxFilter(
        a,
        cv2.CV_64F,
        (_SSIM_WIN, _SSIM_WIN),
        normalize=True,  # noqa: E731
        borderType=cv2.BORDER_REFLECT_101,
    )
    n = _SSIM_WIN**2
    cov = n / (n - 1.0)
    c1, c2 = _SSIM_K1**2, _SSIM_K2**2
    r = (_SSIM_WIN - 1) // 2
    vals = []
    for ch in range(p.shape[-1]):
        x, y = np.ascontiguousarray(g[..., ch]), np.ascontiguousarray(p[..., ch])
        ux, uy = blur(x), blur(y)
        vx = cov * (blur(x * x) - ux * ux)
        vy = cov * (blur(y * y) - uy * uy)
        vxy = cov * (blur(x * y) - ux * uy)
        s = ((2 * ux * uy + c1) * (2 * vxy + c2)) / ((ux * ux + uy * uy + c1) * (vx + vy + c2))
        vals.append(s[r : s.shape[0] - r, r : s.shape[1] - r].mean())
    return float(np.mean(vals))


def ssim_mean(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean SSIM over views (see :func:`ssim_image`).

    Args:
        pred, gt: [V, H, W] or [V, H, W, C] in [0, 1].

    Returns:
        The mean over the V views of each view's SSIM.
    """
    return float(np.mean([ssim_image(p, g) for p, g in zip(_channels(pred), _channels(gt))]))


def lpips_status() -> str | None:
    """Whether LPIPS (alex) can run offline: its packages installed and AlexNet's weights in torch's hub
    folder (no download is attempted).

    Returns:
        None when LPIPS (alex) can run offline, else the reason it cannot.
    """
    try:
        import lpips  # noqa: F401
        import torchvision  # noqa: F401
    except ImportError as e:
        return f"not available: {e.name} is not installed"
    from pathlib import Path

    import torch

    hub = Path(torch.hub.get_dir()) / "checkpoints"
    if not any(hub.glob("alexnet-*.pth")):
        return f"not available: AlexNet weights are not in {hub} (no download is attempted)"
    return None


def _lpips_mean(pred: np.ndarray, gt: np.ndarray) -> float:
    import lpips
    import torch

    net = lpips.LPIPS(net="alex", verbose=False)
    vals = []
    for p, g in zip(_channels(pred), _channels(gt)):
        tp = torch.from_numpy(np.repeat(p, 3 // p.shape[-1], -1)).permute(2, 0, 1)[None].float() * 2 - 1
        tg = torch.from_numpy(np.repeat(g, 3 // g.shape[-1], -1)).permute(2, 0, 1)[None].float() * 2 - 1
        vals.append(float(net(tp, tg)))
    return float(np.mean(vals))


def depth_errors(
    pred: np.ndarray,  # [V, H, W] metres
    gt: np.ndarray,  # [V, H, W] metres, 0 = background
    mask: np.ndarray | None = None,  # [V, H, W] bool foreground
) -> dict[str, float]:
    """AbsRel and RMSE (metres) of rendered depth over ground-truth foreground pixels.

    Args:
        pred: [V, H, W] rendered depth, metres (non-finite pixels are left out).
        gt: [V, H, W] ground-truth depth, metres, 0 = background.
        mask: [V, H, W] bool foreground, further restricting the pixels; None: where gt > 0.

    Returns:
        ``{"abs_rel": mean |pred - gt| / gt, "rmse_m": metres, "pixels": count}``; NaN errors and 0
        pixels when no pixel is left.
    """
    m = np.asarray(gt) > 0
    if mask is not None:
        m &= np.asarray(mask, bool)
    m &= np.isfinite(pred)
    if not m.any():
        return {"abs_rel": float("nan"), "rmse_m": float("nan"), "pixels": 0}
    p, g = np.asarray(pred, np.float64)[m], np.asarray(gt, np.float64)[m]
    return {
        "abs_rel": float(np.mean(np.abs(p - g) / g)),
        "rmse_m": float(np.sqrt(np.mean((p - g) ** 2))),
        "pixels": int(m.sum()),
    }


def evaluate_images(
    pred: np.ndarray,  # [V, H, W] or [V, H, W, C] in [0, 1]
    gt: np.ndarray,  # the same shape
    cfg: EvalSettings | dict,
) -> tuple[dict, dict[str, np.ndarray]]:
    """Metrics of predictions against ground truth under the configured protocol(s).

    Args:
        pred, gt: [V, H, W] or [V, H, W, C] in [0, 1].
        cfg: the ``eval`` settings (or their mapping): ``fit_gamma``, ``fit_eps``, ``also_log_variant``,
            ``log_variant_eps``, ``lpips`` ("auto"; any other value: off) (configs/eval.yaml).

    Returns:
        (metrics, {space: mapped predictions}): metrics per space ("eventnerf", "log" if configured)
        with ``protocol``, ``psnr_db``, ``ssim``, ``lpips`` (a number or the reason it is missing),
        ``fit`` and, for colour, ``psnr_db_channels``; and ``"raw"``, the PSNR without a fit.
    """
    cfg = stage_settings(EvalSettings, cfg, "eval")
    spaces = [("eventnerf", cfg.fit_gamma, cfg.fit_eps)]
    if cfg.also_log_variant:
        spaces.append(("log", 1.0, cfg.log_variant_eps))
    reason = lpips_status() if cfg.lpips == "auto" else "not available: disabled in the config (eval.lpips)"
    metrics, mapped = {}, {}
    for space, gamma, eps in spaces:
        fit = fit_affine(pred, gt, space, gamma, eps)
        m = apply_affine(pred, fit)
        mapped[space] = m
        entry = {
            "protocol": "EventNeRF metric/main.py: per-channel affine fit in log(v^2.2 + 0.1), pooled"
            if space == "eventnerf"
            else "Robust e-NeRF variant: per-channel affine fit in log(v + eps), pooled",
            "psnr_db": psnr(m, gt),
            **_per_channel(m, gt),
            "ssim": ssim_mean(m, gt),
            "lpips": _lpips_mean(m, gt) if reason is None else reason,
            "fit": {"A": fit.A.tolist(), "B": fit.B.tolist(), "gamma": gamma, "eps": eps},
        }
        metrics[space] = entry
    raw = np.clip(pred, 0, 1)
    metrics["raw"] = {"psnr_db": psnr(raw, gt), **_per_channel(raw, gt), "protocol": "no fit (raw renders)"}
    return metrics, mapped


def _per_channel(pred: np.ndarray, gt: np.ndarray) -> dict:
    """{"psnr_db_channels": {"R": .., "G": .., "B": ..}} for colour images, else {}."""
    per = psnr_channels(pred, gt)
    return {} if per is None else {"psnr_db_channels": per}
