"""A training step's objective: render both ends of every sampled window and weigh the configured losses
(EventNeRF's event loss; PAEv3d's gradient and geometry losses on the motion prior; the MLP's distortion
loss; the per-pixel thresholds' penalty)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from ..losses import (
    event_loss,
    event_target,
    geometry_loss,
    gradient_loss,
    ldist_balance,
    log_intensity,
    opacity_threshold,
    pixel_offsets,
    threshold_offset_penalty,
)
from ..model import Model
from ..sampling import PixelBatch
from ..scene.bayer import bayer_channel
from ..scene.camera import rays_from_directions
from ..settings.train import TrainSettings
from ..timing import PHASES
from .data import TrainingData
from .distributed import World

__all__ = ["Objective", "StepLosses", "HOST_COUNTS"]


HOST_COUNTS = ("n_samples", "n_pixels", "grid_reopened")  # StepLosses entries made on the host (no device read)


class _Rays(NamedTuple):
    """A step's pixels on the device and the rays of both ends of their windows."""

    win: torch.Tensor  # [R] int64 window of each pixel
    y: torch.Tensor  # [R] int64 rows
    x: torch.Tensor  # [R] int64 columns
    pixel: torch.Tensor  # [R] int64 y * width + x
    origins: torch.Tensor  # [2R, 3] world origins, metres: the start rays, then the end rays
    directions: torch.Tensor  # [2R, 3] unit world directions


@dataclass
class StepLosses:
    """One step's losses (scalar tensors by name, ``total`` among them; ``n_samples`` and ``n_pixels`` the
    step's sample and pixel counts) and, where the per-pixel thresholds learn this step, the pixels they
    are centred on after the optimiser step: (counts [R], y [R], x [R])."""

    losses: dict[str, torch.Tensor]
    threshold_pixels: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None


class Objective:
    """The losses of a step for ``model`` on ``data`` (``train`` settings; C, eps, gamma of the event model).
    With a ``world`` of several processes each renders its block of the step's pixels and the losses see
    every block's renders (``fastev.train.distributed``)."""

    def __init__(
        self,
        model: Model,
        data: TrainingData,
        train: TrainSettings,
        log_eps: float,
        gamma: float,
        device: torch.device,
        world: World | None = None,
    ):
        self.model, self.data, self.train = model, data, train
        self.log_eps, self.gamma, self.device = log_eps, gamma, device
        self.world = world or World(device=device)
        # [2, W, 4, 4] each window's start pose, then its end pose: a step gathers both ends' in one op
        self.window_poses = torch.stack([data.poses[data.start_frames], data.poses[data.end_frames]])
        self._plane = data.dirs_cam.shape[0] * data.dirs_cam.shape[1]  # pixels of a window's tables (H * Wd)

    def __call__(self, batch: PixelBatch, step: int) -> StepLosses:
        """Render both ends of every sampled window and evaluate the configured losses."""
        dev, model = self.device, self.model
        jitter = torch.rand(2 * len(batch), device=dev)
        batch, jitter = self.world.shard(batch, jitter)  # this rank's block of the step's pixels
        rays = self._rays(batch)
        samples = model.march(rays.origins, rays.directions, jitter)
        cap = self.train.sampling.max_samples_per_step
        if samples is not None and cap is not None and samples.t_starts.numel() > cap:
            # the grid changed under an adapted ray count: keep the first pixels that fit the cap
            batch, jitter = _trim(batch, jitter, model.samples_per_ray(samples), cap)
            rays = self._rays(batch)
            samples = model.march(rays.origins, rays.directions, jitter)
        out = model.render_training(rays.origins, rays.directions, jitter, samples)
        if self.world.distributed:  # every rank's renders: the losses below see the whole batch
            batch, out = self.world.gather(batch, out)
            rays = self._rays(batch)
        reopened = self._reopen_grid(batch, rays.origins, rays.directions, out["opacity"])
        flow = geo_signal = None
        if self.data.flow is not None:
            with PHASES("prior lookup"):
                cell = rays.pixel.add(rays.win, alpha=self._plane)  # [R] the tables' flat index (one op)
                flow = self._flow_at(cell)  # [R, 2] displacement over the window, pixels
                geo_signal = self._geo_signal(flow, cell)
        with PHASES("losses"):
            result = self._losses(out, batch, rays.win, self._channel(rays.y, rays.x), flow, geo_signal, step)
        result.losses["n_pixels"] = torch.tensor(len(batch))  # after a trim, fewer than were drawn
        if reopened is not None:
            result.losses["grid_reopened"] = torch.tensor(float(reopened))
        return result

    def _reopen_grid(
        self,
        batch: PixelBatch,
        rays_o: torch.Tensor,  # [2R, 3] both ends' origins, metres
        rays_d: torch.Tensor,  # [2R, 3] unit directions
        opacity: torch.Tensor,  # [2R] accumulated opacity each ray rendered
    ) -> int | None:
        """With ``train.hashgrid.grid_reopen_opacity`` set: open the grid cells along every ray whose
        pixel saw events in its window (non-zero accumulated polarity) yet rendered less opaque than
        that setting (the object's cells were pruned before the field learned them, and no sample
        would land there again); the number of cells opened, None when the setting is off."""
        tau = self.train.hashgrid.grid_reopen_opacity if self.model.has_grid else None
        if tau is None:
            return None
        with torch.no_grad(), PHASES("occupancy update"):
            fired = (batch.target != 0).to(opacity.device).repeat(2)
            pick = fired & (opacity.detach() < tau)
            return self.model.reopen_grid(rays_o[pick], rays_d[pick])

    def _flow_at(self, cell: torch.Tensor) -> torch.Tensor:  # [R] int64 window * H * Wd + pixel
        """[R, 2] float32 prior displacement over each pixel's window (pixels), one 1-D gather."""
        return self.data.flow.reshape(-1, 2).index_select(0, cell).float()  # flow: [W, H, Wd, 2]

    def _geo_signal(
        self,
        flow: torch.Tensor,  # [R, 2] prior displacement over each ray's window, pixels
        cell: torch.Tensor,  # [R] int64 window * H * Wd + pixel
    ) -> torch.Tensor | None:
        """[R] what the geometry loss compares with inverse depth (None when the loss is off): the flow
        magnitude (``train.losses.geo.flow: magnitude``, the paper's: the norm of the gathered flow, as cheap
        as a table's gather) or the inverse distance the flow implies once the window's known camera rotation
        is removed (``derotated``), up to a scale per window: a 1-D gather from the table built with the data
        (``fastev.losses.inverse_distance_table``)."""
        geo = self.train.losses.geo
        if geo.weight <= 0:
            return None
        if geo.flow == "magnitude":
            return flow.norm(dim=-1)
        return self.data.geo_table.reshape(-1).index_select(0, cell).float()  # geo_table: [W, H, Wd]

    def _rays(self, batch: PixelBatch) -> _Rays:
        """The batch's pixels on the device and the rays of both ends of each pixel's window (the
        window's start pose first, then its end pose), with what they were made from."""
        d, dev = self.data, self.device
        win, y, x = torch.stack([batch.window.long(), batch.y.long(), batch.x.long()]).to(dev)  # one copy, not three
        pixel = y * d.dirs_cam.shape[1] + x
        # 1-D gathers (index_select): a fraction of the host time of indexing with tensors, the same values
        dirs = d.dirs_cam.reshape(-1, 3).index_select(0, pixel)
        poses = self.window_poses.index_select(1, win).reshape(-1, 4, 4)  # [2R, 4, 4] start poses, then end poses
        origins, directions = rays_from_directions(dirs.repeat(2, 1), poses)  # both ends in one batch
        return _Rays(win, y, x, pixel, origins, directions)

    def _losses(
        self,
        out: dict,
        batch: PixelBatch,
        win: torch.Tensor,  # [R] window of each pixel
        channel: torch.Tensor | None,  # [R] int64 colour channel each pixel sees; None: mono
        flow: torch.Tensor | None,  # [R, 2] prior displacement over the window, pixels
        geo_signal: torch.Tensor | None,  # [R] the geometry loss's flow side (see _geo_signal)
        step: int,
    ) -> StepLosses:
        d, dev, L, R, ev_cfg = self.data, self.device, self.train.losses, len(batch), self.train.event
        model = self.model
        counts, table, offsets = batch.target.to(dev), model.pixel_log_c, None
        if table is not None:
            learning = step >= ev_cfg.pixel_threshold_after  # before: no gradient, no penalty
            y, x = batch.y.to(dev), batch.x.to(dev)
            offsets = pixel_offsets(counts, table if learning else table.detach(), y, x)
        target = event_target(counts, model.log_c, offsets)

        def logi(color: torch.Tensor):  # [2R, C] a level's colours, the start rays' then the end rays'
            """([2, R] L of each pixel's own channel at both ends, [2, R, C] L of every channel): one
            log_intensity for both ends and every channel (element by element: the same values as apart)."""
            every = log_intensity(color.reshape(2, R, -1), self.gamma, self.log_eps)
            own = every if channel is None else every.gather(2, channel.expand(2, R)[..., None])
            return own.squeeze(-1), every  # squeeze: a backward that is a view

        colours = model.event_colours(out)
        own, every = logi(colours[0])
        L0, L1 = own.unbind(0)
        bound = None if batch.limited is None else batch.limited.to(dev)
        losses = {"event": event_loss(L0, L1, target, bound)}
        for level in colours[1:]:  # EventNeRF trains the coarse network on the same loss
            losses["event"] = losses["event"] + event_loss(*logi(level)[0].unbind(0), target, bound)
        if flow is not None:
            if L.grad.weight > 0:
                n = batch.patch_size
                colour = channel is not None  # the gradient of every channel, each pixel's own compared
                start = every[0].reshape(-1, n, n, 3) if colour else L0.reshape(-1, n, n)
                losses["grad"] = gradient_loss(
                    start,
                    flow.reshape(-1, n, n, 2),
                    target.reshape(-1, n, n),
                    d.prior_valid.index_select(0, win.reshape(-1, n * n)[:, 0]),
                    L.grad.max_flow_px,
                    L.grad.min_flow_px,
                    None if bound is None or not ev_cfg.refractory_grad else bound.reshape(-1, n, n),
                    channel.reshape(-1, n, n) if colour else None,
                )
            if L.geo.weight > 0:
                ev = (counts != 0) & d.prior_valid.index_select(0, win)
                thr = opacity_threshold(step, L.geo.opacity_threshold, L.geo.opacity_warmup_steps)
                losses["geo"] = geometry_loss(
                    geo_signal, out["depth"][:R], out["opacity"][:R], thr, win, len(d.start_frames), rays=ev
                )
        losses.update(model.regularisers(out))  # the MLP's ldist, weighed against the event loss as EventNeRF does
        balance = {"ldist": ldist_balance(model.field.channels)}
        total = None
        for k, v in losses.items():  # no 0 + to start from, no product by a factor of 1: the same sum
            w = L.weight(k) * balance.get(k, 1.0)
            term = v if w == 1.0 else w * v
            total = term if total is None else total + term
        centre = None
        if offsets is not None and offsets.requires_grad:
            centre = (counts, y, x)  # centred on after the optimiser step
            losses["threshold_reg"] = threshold_offset_penalty(counts, offsets)
            total = total + ev_cfg.pixel_threshold_reg * losses["threshold_reg"]
        losses["total"] = total
        losses["n_samples"] = out["n_samples"]
        return StepLosses(losses, centre)

    def _channel(self, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor | None:  # [R] int64 rows, columns
        """[R] int64 channel each pixel sees, R/G/G/B of an RGGB mosaic for colour; None for mono (channel 0)."""
        if self.model.field.channels == 1:
            return None
        return bayer_channel(y, x)


def _trim(
    batch: PixelBatch,
    jitter: torch.Tensor,  # [2R] the rays' jitter
    counts: torch.Tensor,  # [2R] int32 samples of each ray
    cap: int,
) -> tuple[PixelBatch, torch.Tensor]:
    """The leading pixels of ``batch`` (in whole patches, at least one) whose rays at both window
    ends march at most ``cap`` samples together, and their jitter."""
    R = len(batch)
    per_pixel = (counts[:R] + counts[R:]).long()
    k = int((torch.cumsum(per_pixel, 0) <= cap).sum())
    q = max(1, batch.patch_size**2)
    k = max(q, k // q * q)
    return batch.head(k), torch.cat([jitter[:k], jitter[R : R + k]])
