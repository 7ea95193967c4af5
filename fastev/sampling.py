"""Which pixels of which windows a training step renders.

Strategies (``train.sampling.strategy``):
- ``eventnerf_pixels``: EventNeRF's per-pixel sampling: a share ``event_fraction`` of the pixels
  uniformly among those with non-zero net polarity, the rest uniformly over the image
  ("negative sampling"); with ``with_replacement`` false no pixel comes twice within a share
  (EventNeRF's np.random.choice(replace=False)), event pixels only where a window has fewer than asked.
- ``density_patches``: PAEv3d's density-guided patches: the image is tiled into n x n patches; a
  patch holding n_e event pixels (0..n^2) is drawn with probability f(n_e) / sum f, with
  f(n_e) = n_e + offset ("linear", the paper), or by the released code's fixed quotas per n_e
  (5/25/25/25/176 of 256 for n = 2, "quotas").
- ``random_patches``: patches uniformly over the tiling.
- ``anchor_patches``: a patch around a random event pixel (the anchor at a random position in it).

Patch strategies return pixels patch-major: P patches x n x n pixels, row-major inside a patch,
so renders reshape to [P, n, n, C] for the patch-gradient kernel.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .errors import InputError
from .settings.train import SAMPLING_STRATEGIES, SamplingSettings

__all__ = ["PixelBatch", "PixelSampler", "STRATEGIES", "patch_probabilities", "patch_weights"]

STRATEGIES = SAMPLING_STRATEGIES


@dataclass
class PixelBatch:
    """Pixels to render: ``window`` [R] index of each pixel's window, ``y``/``x`` [R] int64 rows and
    columns, ``target`` [R] float32 accumulated polarity count (sum of p, not yet times C).
    ``patch_size`` n > 0 when pixels come as patches (R = P * n * n), else 0. ``limited`` [R] bool:
    windows whose pixel fired at its refractory-limited rate (their count is a lower bound), or None."""

    window: torch.Tensor
    y: torch.Tensor
    x: torch.Tensor
    target: torch.Tensor
    patch_size: int
    limited: torch.Tensor | None = None

    def head(self, k: int) -> "PixelBatch":
        """The first ``k`` pixels."""
        return PixelBatch(
            self.window[:k],
            self.y[:k],
            self.x[:k],
            self.target[:k],
            self.patch_size,
            None if self.limited is None else self.limited[:k],
        )

    def __len__(self) -> int:
        return len(self.y)


def patch_weights(
    n_e: torch.Tensor,  # [B, Q] int, event pixels per patch (0..n*n), a row per window
    rule: str,
    offset: float,
    quotas: list[int],
    n: int,
) -> torch.Tensor:
    """[B, Q] float64 unnormalised weight of drawing each patch, no row all zero (such a row: all ones)."""
    if rule == "linear":
        w = n_e.double() + float(offset)
    elif rule == "quotas":
        if len(quotas) != n * n + 1:
            raise InputError(
                "config", "train.sampling.quotas", f"{n * n + 1} numbers (one per n_e = 0..{n * n})", str(quotas)
            )
        rows = n_e.long()
        counts = torch.zeros(len(rows), n * n + 1, dtype=torch.float64).scatter_add_(
            1, rows, torch.ones_like(rows, dtype=torch.float64)
        )  # [B, n*n+1] patches per class
        q = torch.tensor(quotas, dtype=torch.float64).expand_as(counts)
        q = torch.where(counts > 0, q, torch.zeros_like(q))  # an empty class gives its share to the rest
        w = torch.gather(q / counts.clamp(min=1), 1, rows)
    else:
        raise InputError("config", "train.sampling.density_rule", "linear or quotas", repr(rule))
    if rule == "linear" and offset > 0:  # every weight >= offset: no row to fix (the same bits, three ops fewer)
        return w
    return w + (w.sum(dim=1, keepdim=True) <= 0)  # nothing to weigh: uniform


def patch_probabilities(
    n_e: torch.Tensor,  # [Q] int, event pixels per patch (0..n*n)
    rule: str,
    offset: float,
    quotas: list[int],
    n: int,
) -> torch.Tensor:
    """[Q] float64 probability of drawing each patch (sums to 1)."""
    w = patch_weights(n_e.reshape(1, -1), rule, offset, quotas, n)[0]
    return w / w.sum()


class PixelSampler:
    """Draws pixel batches for windows, from the per-frame cumulative polarity sums.

    cumulative: [F, H, W] int16/int32 CPU tensor (``EventStream.cumulative_at(frame_times)``); the
    draws happen on the CPU (on a GPU too: a step's draw is host work that ``fastev.train.prefetch`` takes off
    the step's path); start_frames / end_frames: [W] int64 of the windows. All random draws use the
    given CPU generator, which the trainer reseeds from (seed, step) every step (reproducible on resume).
    limited_cumulative: [F, H, W] int CPU tensor of the cumulative count of rate-limited events
    (``fastev.scene.refractory``), or None: batches then say which pixels' windows hold one.
    """

    def __init__(
        self,
        cumulative: torch.Tensor,
        start_frames: torch.Tensor,
        end_frames: torch.Tensor,
        cfg: SamplingSettings,
        generator: torch.Generator,
        limited_cumulative: torch.Tensor | None = None,
    ):
        self.cum = cumulative.contiguous()  # the density draws gather from its flat view
        self.limited_cum = limited_cumulative
        self.start = start_frames.long().cpu()
        self.end = end_frames.long().cpu()
        self.cfg = cfg
        self.gen = generator
        self.strategy = cfg.strategy
        self.n = cfg.patch_size if cfg.uses_patches else 0
        _, self.H, self.W = cumulative.shape
        self._quotas = list(cfg.quotas)
        # [1, n*n] each pixel's row and column offset in its patch, row-major (made once, not per draw)
        dy, dx = torch.meshgrid(torch.arange(max(self.n, 1)), torch.arange(max(self.n, 1)), indexing="ij")
        self._dy, self._dx = dy.reshape(1, -1), dx.reshape(1, -1)
        # density_patches: the event pixels per patch of every window, counted once (uint8, n*n <= 255
        # is checked), so that a step draws from a table instead of differencing full frames
        self._counts = self._all_patch_counts() if self.strategy == "density_patches" else None

    def _all_patch_counts(self, chunk: int = 64) -> torch.Tensor:
        """[W, hp*wp] uint8 event pixels per n x n patch of each window."""
        n, hp, wp = self.n, self.H // self.n, self.W // self.n
        out = torch.empty(len(self.end), hp * wp, dtype=torch.uint8)
        for a in range(0, len(self.end), chunk):
            b = min(a + chunk, len(self.end))
            ev = self.cum[self.end[a:b]][:, : hp * n, : wp * n] != self.cum[self.start[a:b]][:, : hp * n, : wp * n]
            out[a:b] = ev.reshape(b - a, hp, n, wp, n).sum(dim=(2, 4), dtype=torch.int32).reshape(b - a, -1)
        return out

    @property
    def uses_patches(self) -> bool:
        return self.n > 0

    def window_events(self, w: int) -> torch.Tensor:
        """[H, W] int32 net polarity count of window ``w`` (CPU)."""
        return (self.cum[int(self.end[w])].int() - self.cum[int(self.start[w])].int()).cpu()

    def sample(self, n_pixels: int, windows_per_step: int) -> PixelBatch:
        """A batch of about ``n_pixels`` pixels from ``windows_per_step`` random windows."""
        n_win = len(self.end)
        wins = torch.randint(0, n_win, (windows_per_step,), generator=self.gen)
        per = max(1, n_pixels // windows_per_step)
        if self._counts is not None:
            win, y, x, target = self._density_batch(wins, per)
        else:
            parts = [self._sample_window(int(w), per) for w in wins]
            win = torch.cat([torch.full((len(p[0]),), int(w), dtype=torch.long) for w, p in zip(wins, parts)])
            y = torch.cat([p[0] for p in parts])
            x = torch.cat([p[1] for p in parts])
            target = torch.cat([p[2] for p in parts])
        limited = None
        if self.limited_cum is not None:
            lc = self.limited_cum
            limited = lc[self.end[win], y, x] != lc[self.start[win], y, x]
        return PixelBatch(window=win, y=y, x=x, target=target.float(), patch_size=self.n, limited=limited)

    def _density_batch(self, wins: torch.Tensor, count: int):  # wins: [B] window indices
        """density_patches for all of a step's windows at once, from the count table: a few ops per step
        instead of a few per window, since the sampler runs on the host between the device's launches."""
        n, H, W = self.n, self.H, self.W
        P = max(1, count // (n * n))
        cfg = self.cfg
        # index_select, not indexing: a fraction of its host time (a draw is host work beside the step's own)
        w = patch_weights(self._counts.index_select(0, wins), cfg.density_rule, cfg.linear_offset, self._quotas, n)
        # inverse-CDF draws on the weights' cumulative sum: the distribution of torch.multinomial with replacement
        cdf = torch.cumsum(w, dim=1)  # [B, Q]
        u = torch.rand(len(wins), P, dtype=torch.float64, generator=self.gen) * cdf[:, -1:]
        idx = torch.searchsorted(cdf, u, right=True).clamp_(max=cdf.shape[1] - 1).flatten()  # [B*P], window-major
        wp = W // n
        y, x = self._expand((idx // wp) * n, (idx % wp) * n)
        per = P * n * n  # pixels of each window

        def each_pixel(v: torch.Tensor) -> torch.Tensor:  # [B] a value per window -> [B * per] one per pixel
            return v[:, None].expand(-1, per).reshape(-1)

        win = each_pixel(wins)
        pixel = y * W + x
        flat = self.cum.view(-1)  # one 1-D gather per end, from each window's frame offsets
        ends = each_pixel(self.end.index_select(0, wins) * (H * W))
        starts = each_pixel(self.start.index_select(0, wins) * (H * W))
        target = flat.index_select(0, ends + pixel).int() - flat.index_select(0, starts + pixel).int()
        return win, y, x, target

    # ---------------------------------------------------------------- strategies
    def _sample_window(self, w: int, count: int):
        ev = self.window_events(w)
        if self.strategy == "eventnerf_pixels":
            y, x = self._eventnerf_pixels(ev, count)
        else:
            P = max(1, count // (self.n * self.n))
            py, px = getattr(self, f"_{self.strategy}")(ev, P)
            y, x = self._expand(py, px)
        return y, x, ev[y, x]

    def _eventnerf_pixels(self, ev: torch.Tensor, count: int):
        n_ev = int(round(count * self.cfg.event_fraction))
        flat = torch.nonzero(ev.flatten() != 0).flatten()
        if len(flat) == 0:
            n_ev = 0
        if self.cfg.with_replacement:
            idx_ev = flat[torch.randint(0, max(1, len(flat)), (n_ev,), generator=self.gen)] if n_ev else flat[:0]
            idx_uni = torch.randint(0, self.H * self.W, (count - n_ev,), generator=self.gen)
        else:
            idx_ev = flat[self._draw(len(flat), n_ev, replace=n_ev > len(flat))] if n_ev else flat[:0]
            idx_uni = self._draw(self.H * self.W, count - n_ev, replace=count - n_ev > self.H * self.W)
        idx = torch.cat([idx_ev, idx_uni])
        return idx // self.W, idx % self.W

    def _draw(self, n: int, k: int, replace: bool) -> torch.Tensor:
        """[k] int64 indices in [0, n): distinct unless ``replace``."""
        if replace:
            return torch.randint(0, n, (k,), generator=self.gen)
        return torch.randperm(n, generator=self.gen)[:k]

    def _random_patches(self, ev: torch.Tensor, P: int):
        hp, wp = self.H // self.n, self.W // self.n
        idx = torch.randint(0, hp * wp, (P,), generator=self.gen)
        return (idx // wp) * self.n, (idx % wp) * self.n

    def _anchor_patches(self, ev: torch.Tensor, P: int):
        flat = torch.nonzero(ev.flatten() != 0).flatten()
        if len(flat) == 0:
            return self._random_patches(ev, P)
        a = flat[torch.randint(0, len(flat), (P,), generator=self.gen)]
        off = torch.randint(0, self.n, (2, P), generator=self.gen)
        y0 = (a // self.W - off[0]).clamp(0, self.H - self.n)
        x0 = (a % self.W - off[1]).clamp(0, self.W - self.n)
        return y0, x0

    def _expand(self, py: torch.Tensor, px: torch.Tensor):
        """Top-left corners [P] -> pixel coordinates [P * n * n], patch-major, row-major inside."""
        y = (py[:, None] + self._dy).flatten()
        x = (px[:, None] + self._dx).flatten()
        return y, x
