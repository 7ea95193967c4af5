"""ESIM-style event generation from rendered frames (vectorised numpy over pixels).

Model (ESIM, Rebecq et al. 2018; v2e): a pixel sees the log intensity
``L = log(log_eps + v**gamma)`` of its display value v in [0, 1]. It keeps a reference level;
whenever L reaches ``ref + C+`` it emits a positive event and raises ``ref`` by ``C+`` (and
likewise ``ref - C-`` for negative events). Between two rendered frames L is taken as linear in
time, so every crossing gets a timestamp by linear interpolation. The per-pixel thresholds are
drawn once, ``C+- + N(0, sigma)``, clipped below at ``threshold_min``.

Invariant after every frame (no noise, no refractory period): ``-C- < L - ref < C+`` and
``ref - L(t0) = C+ * (#positive) - C- * (#negative)`` at each pixel, so ``C * sum(p)`` tracks
``L(t) - L(t0)`` to within one threshold.

Options: a refractory period (a crossing less than ``refractory`` seconds after the pixel's last
event is dropped; the reference still moves, so the change is lost, as in a real sensor),
leak events (the reference drifts down at ``leak_rate * C+`` per second, giving positive events
at about ``leak_rate`` Hz per pixel, with a random phase per pixel), and shot noise (events of
random polarity at uniform random pixels and times, ``shot_noise_rate`` Hz per pixel, that do
not touch the reference). All randomness comes from one seeded ``numpy.random.Generator``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from ..scene.bayer import bayer_channel
from .settings import Section

__all__ = [
    "EsimSettings",
    "EventGenerator",
    "log_intensity",
    "sensor_image",
    "bayer_channels",
    "subdivisions",
    "EventBuffer",
    "COLOR_MODES",
    "LUMA",
]

COLOR_MODES = ("mono", "bayer_rggb")
LUMA = np.array([0.299, 0.587, 0.114], np.float32)  # Rec. 601 luma of display values (as OpenCV's gray)


@dataclass(frozen=True)
class EsimSettings:
    """Event camera model; every value comes from ``simulate.events`` in configs/simulate.yaml.

    threshold_pos, threshold_neg: nominal contrast thresholds C+, C- (log units);
    threshold_sigma: per-pixel Gaussian spread; threshold_min: lower clip of a pixel's threshold;
    log_eps, gamma: L = log(log_eps + v**gamma); adaptive_fraction, max_subdivisions: see
    :func:`subdivisions`; refractory: seconds; shot_noise_rate, leak_rate: Hz per pixel.
    """

    threshold_pos: float
    threshold_neg: float
    threshold_sigma: float
    threshold_min: float
    log_eps: float
    gamma: float
    adaptive_fraction: float
    max_subdivisions: int
    refractory: float
    shot_noise_rate: float
    leak_rate: float

    @classmethod
    def from_section(cls, e: Section) -> "EsimSettings":
        c_pos = e.number("contrast_threshold", lo=0, lo_open=True)
        c_neg = e.number("contrast_threshold_neg", lo=0, lo_open=True, none=True)
        tmin = e.number("threshold_min", lo=0, lo_open=True)
        if tmin > min(c_pos, c_neg or c_pos):
            raise e.fail("threshold_min", "a value <= the contrast thresholds", tmin)
        return cls(
            threshold_pos=c_pos,
            threshold_neg=c_pos if c_neg is None else c_neg,
            threshold_sigma=e.number("threshold_sigma", lo=0),
            threshold_min=tmin,
            log_eps=e.number("log_eps", lo=0, lo_open=True),
            gamma=e.number("gamma", lo=0, lo_open=True),
            adaptive_fraction=e.number("adaptive_fraction", lo=0, lo_open=True),
            max_subdivisions=e.integer("max_subdivisions", lo=1, hi=1000),
            refractory=e.number("refractory", lo=0),
            shot_noise_rate=e.number("shot_noise_rate", lo=0),
            leak_rate=e.number("leak_rate", lo=0),
        )

    @property
    def contrast_threshold(self) -> float:
        """The single nominal C a reconstruction assumes: the mean of C+ and C-."""
        return 0.5 * (self.threshold_pos + self.threshold_neg)

    def to_dict(self) -> dict:
        return asdict(self)


def log_intensity(
    v: np.ndarray,  # [...] display values in [0, 1]
    log_eps: float,
    gamma: float,
) -> np.ndarray:
    """[...] float64 log intensity log(log_eps + v**gamma)."""
    return np.log(log_eps + np.power(np.asarray(v, np.float64), gamma))


def bayer_channels(height: int, width: int) -> np.ndarray:
    """[H, W] int64 colour channel (0 R, 1 G, 2 B) each pixel sees through an RGGB mosaic:
    R at (even row, even column), G at (even, odd) and (odd, even), B at (odd, odd)
    (``fastev.scene.bayer``, which the trainer reads too)."""
    y, x = np.mgrid[0:height, 0:width]
    return bayer_channel(y, x).astype(np.int64)


def sensor_image(
    rgb: np.ndarray,  # [H, W, 3] display values
    color: str,
) -> np.ndarray:
    """[H, W] float32 display value each pixel senses: Rec. 601 luma ("mono") or its Bayer
    channel ("bayer_rggb")."""
    if color == "mono":
        return rgb @ LUMA
    ch = bayer_channels(rgb.shape[0], rgb.shape[1])
    return np.take_along_axis(rgb, ch[:, :, None], axis=2)[:, :, 0]


def subdivisions(
    L_a: np.ndarray,  # [H, W] log intensity at the start of an interval
    L_b: np.ndarray,  # [H, W] at its end
    valid: np.ndarray,  # [H, W] bool pixels to judge by
    settings: EsimSettings,
) -> int:
    """Adaptive frame rate: into how many equal sub-intervals to cut a frame interval.

    ``ceil(max |L_b - L_a| / (adaptive_fraction * C))`` over the ``valid`` pixels, C the smaller
    nominal threshold, clipped to [1, max_subdivisions]. The simulator leaves out pixels where the
    object's silhouette passes (foreground in one frame, background in the other): their jump is
    a step that no finer time sampling makes smaller.
    """
    if settings.max_subdivisions == 1 or not np.any(valid):
        return 1
    change = float(np.abs(L_b - L_a)[valid].max())
    step = settings.adaptive_fraction * min(settings.threshold_pos, settings.threshold_neg)
    return int(min(max(math.ceil(change / step), 1), settings.max_subdivisions))


class EventGenerator:
    """Per-pixel ESIM state, advanced frame by frame.

    >>> gen = EventGenerator(L0, 0.0, settings, np.random.default_rng(0))  # doctest: +SKIP
    >>> x, y, t, p = gen.advance(0.001, L1)                                  # doctest: +SKIP
    """

    def __init__(
        self,
        L0: np.ndarray,  # [H, W] log intensity of the first frame
        t0: float,
        settings: EsimSettings,
        rng: np.random.Generator,
    ):
        self.settings = settings
        self.rng = rng
        self.height, self.width = L0.shape
        n = L0.size
        s = settings
        self.c_pos = np.maximum(s.threshold_pos + s.threshold_sigma * rng.standard_normal(n), s.threshold_min)
        self.c_neg = np.maximum(s.threshold_neg + s.threshold_sigma * rng.standard_normal(n), s.threshold_min)
        self.leak_phase = rng.uniform(0.0, 1.0, n) if s.leak_rate > 0 else np.zeros(n)
        self.t0 = float(t0)
        self.t = float(t0)
        self.L_eff = self._effective(np.asarray(L0, np.float64).ravel(), self.t)
        self.ref = np.asarray(L0, np.float64).ravel().copy()
        self.last_event = np.full(n, -np.inf)

    @property
    def thresholds(self) -> tuple[np.ndarray, np.ndarray]:
        """([H, W], [H, W]) float64 per-pixel C+ and C-."""
        return self.c_pos.reshape(self.height, self.width), self.c_neg.reshape(self.height, self.width)

    def _effective(self, L: np.ndarray, t: float) -> np.ndarray:
        """L plus the leak ramp (the reference's downward drift, moved onto the signal)."""
        if self.settings.leak_rate == 0:
            return L
        return L + self.c_pos * (self.settings.leak_rate * (t - self.t0) + self.leak_phase)

    def advance(
        self,
        t1: float,
        L1: np.ndarray,  # [H, W] log intensity at t1
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Emit the events of (t, t1]; returns x [K] int16, y [K] int16, t [K] float64, p [K] int8, sorted by time."""
        t0, t1 = self.t, float(t1)
        if not t1 > t0:
            raise ValueError(f"frames must come in increasing time: {t1} after {t0}")
        La = self.L_eff
        Lb = self._effective(np.asarray(L1, np.float64).ravel(), t1)
        d = Lb - self.ref
        n_pos = np.floor(np.maximum(d, 0.0) / self.c_pos).astype(np.int64)
        n_neg = np.floor(np.maximum(-d, 0.0) / self.c_neg).astype(np.int64)
        count = n_pos + n_neg  # at most one of them is non-zero per pixel
        pix = np.flatnonzero(count)
        reps = count[pix]
        idx = np.repeat(pix, reps)
        k = np.arange(len(idx)) - np.repeat(np.cumsum(reps) - reps, reps) + 1
        up = n_pos[idx] > 0
        step = np.where(up, self.c_pos[idx], -self.c_neg[idx])
        level = self.ref[idx] + k * step
        t = t0 + (level - La[idx]) / (Lb[idx] - La[idx]) * (t1 - t0)
        t = np.clip(t, t0, t1)
        self.ref += n_pos * self.c_pos - n_neg * self.c_neg
        if self.settings.refractory > 0:
            keep = self._refractory(idx, k, t)
            idx, t, up = idx[keep], t[keep], up[keep]
            np.maximum.at(self.last_event, idx, t)
        pol = np.where(up, 1, -1).astype(np.int8)
        if self.settings.shot_noise_rate > 0:
            idx, t, pol = self._with_shot_noise(idx, t, pol, t0, t1)
        order = np.argsort(t, kind="stable")
        idx, t, pol = idx[order], t[order], pol[order]
        self.t, self.L_eff = t1, Lb
        return ((idx % self.width).astype(np.int16), (idx // self.width).astype(np.int16), t, pol)

    def _refractory(self, idx: np.ndarray, k: np.ndarray, t: np.ndarray) -> np.ndarray:
        """[K] bool: crossings at least ``refractory`` seconds after the pixel's previous kept event."""
        keep = np.zeros(len(idx), bool)
        last = self.last_event.copy()
        r = self.settings.refractory
        for kk in range(1, int(k.max(initial=0)) + 1):
            sel = np.flatnonzero(k == kk)
            ok = t[sel] >= last[idx[sel]] + r
            keep[sel[ok]] = True
            last[idx[sel[ok]]] = t[sel[ok]]
        return keep

    def _with_shot_noise(self, idx, t, pol, t0: float, t1: float):
        n = self.rng.poisson(self.settings.shot_noise_rate * self.height * self.width * (t1 - t0))
        nidx = self.rng.integers(0, self.height * self.width, n)
        nt = self.rng.uniform(t0, t1, n)
        npol = np.where(self.rng.random(n) < 0.5, 1, -1).astype(np.int8)
        return np.concatenate([idx, nidx]), np.concatenate([t, nt]), np.concatenate([pol, npol])


class EventBuffer:
    """Collects the time-sorted chunks of consecutive frame intervals into one stream."""

    def __init__(self):
        self.chunks: list[tuple[np.ndarray, ...]] = []
        self.count = 0

    def add(self, chunk: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]) -> None:
        if len(chunk[2]):
            self.chunks.append(chunk)
            self.count += len(chunk[2])

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """x [N] int16, y [N] int16, t [N] float64, p [N] int8."""
        if not self.chunks:
            return (np.zeros(0, np.int16), np.zeros(0, np.int16), np.zeros(0), np.zeros(0, np.int8))
        return tuple(np.concatenate([c[i] for c in self.chunks]) for i in range(4))
