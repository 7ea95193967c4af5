"""The training loop: event loss (EventNeRF) + PAEv3d's gradient and geometry losses.

A run folder holds ``config.yaml`` (the full merged config and the scene path), ``log.jsonl``
(one JSON object of scalars per logged step), ``checkpoints/step_<7-digit step>.pt`` (atomic), ``val/``
(validation renders) and ``summary.json``. Every random draw of step k comes from generators
seeded with (seed, k), so a resumed run repeats exactly the steps an uninterrupted run takes.

``resume`` continues the newest checkpoint of an existing run on the same scene, with a config that
builds the same model, up to a ``train.steps`` beyond the checkpoint's step; anything else is an
error before the run folder is touched. A new run that ends in a TrainingError before any checkpoint
past step 0 exists leaves no run folder behind (the error says so).
"""

from __future__ import annotations

import json
import math
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import yaml

from fastev_kernels import value_checks

from ..errors import InputError, TrainingError
from ..field import make_field
from ..field.mlp import empty_networks
from ..io_utils import write_json, write_text
from ..losses import (
    event_loss,
    event_target,
    flow_inverse_distance,
    geometry_loss,
    gradient_loss,
    ldist_balance,
    log_intensity,
    opacity_threshold,
    pixel_offsets,
    threshold_offset_penalty,
)
from ..priors.scene_prior import scene_windows
from ..priors.windows import Windows
from ..progress_bars import advance_to, progress_bar
from ..rendering import Renderer, render_image, scene_near_far
from ..sampling import PixelBatch, PixelSampler
from ..scene import Scene
from ..scene.bayer import bayer_channel, layout_channels
from ..scene.camera import rays_from_directions
from ..scene.hot_pixels import hot_pixel_warning
from ..scene.refractory import rate_limited_events, scene_refractory_s
from ..scene.travel import require_camera_travel
from ..sphere import scene_sphere
from ..timing import PHASES
from .checkpoint import (
    first_non_finite,
    latest_checkpoint,
    list_checkpoints,
    load_checkpoint,
    load_model_state,
    save_checkpoint,
)
from .distributed import join_world
from .pixel_thresholds import read_sensor_thresholds, save_threshold_image, threshold_summary
from .precision import precision_for
from .run_folder import TRAIN_RANGES, check_output_folder, check_train_config, read_run_config, same_path
from .scalar_log import ScalarLog

__all__ = ["Trainer", "resolve_device", "build_model", "event_settings", "Model"]


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise InputError("config", "train.device", "a device that exists (no CUDA device is visible)", "cuda")
    if name not in ("cpu", "cuda"):
        raise InputError("config", "train.device", "auto, cpu or cuda", repr(name))
    return torch.device(name)


def event_settings(scene: Scene, tcfg: dict) -> tuple[float, float, float]:
    """(contrast threshold C, log eps, gamma): the config's, else the scene's, else EventNeRF's."""
    ecfg = tcfg["event"]
    C = ecfg["contrast_threshold"] if ecfg["contrast_threshold"] is not None else scene.meta.contrast_threshold
    eps = ecfg["log_eps"] if ecfg["log_eps"] is not None else scene.meta.extra.get("log_eps")
    gamma = ecfg["gamma"] if ecfg["gamma"] is not None else scene.meta.extra.get("gamma")
    return float(0.25 if C is None else C), float(0.1 if eps is None else eps), float(2.2 if gamma is None else gamma)


class Model(torch.nn.Module):
    """Everything that trains or is saved: the renderer (field + occupancy grid), log C and, with
    ``pixel_shape`` (H, W), the per-pixel log-threshold offsets ``pixel_log_c`` [2, H, W] (C+, C-)."""

    def __init__(
        self,
        renderer: Renderer,
        contrast_threshold: float,
        learn_threshold: bool,
        pixel_shape: tuple[int, int] | None = None,
        local_px: int | None = None,
    ):
        super().__init__()
        self.renderer = renderer
        self.local_px = local_px  # centre_thresholds: None, the global mean; R, the mean within R pixels
        self.log_c = torch.nn.Parameter(torch.tensor(math.log(contrast_threshold)), requires_grad=learn_threshold)
        self.pixel_log_c = None if pixel_shape is None else torch.nn.Parameter(torch.zeros(2, *pixel_shape))
        if pixel_shape is not None:  # [2, H, W] pixel-polarities some step's events have spoken for
            self.register_buffer("pixel_seen", torch.zeros(2, *pixel_shape, dtype=torch.bool))

    @torch.no_grad()
    def centre_thresholds(
        self,
        counts: torch.Tensor,  # [R] accumulated polarity of the step's pixels
        y: torch.Tensor,
        x: torch.Tensor,
    ) -> None:  # [R] int64 rows and columns
        """After a step: mark the step's event pixels as seen and shift the offsets so that their mean
        over every pixel-polarity seen so far is 0. The event loss alone would shrink every threshold
        together with the field's contrast (a smaller C and a flatter field fit the events better and
        better); centred, the offsets are relative and C keeps the scale. With ``local_px`` = R each
        seen offset is shifted by the mean of the seen offsets of its polarity within R pixels (a
        (2R+1)^2 box) instead: what varies smoothly across the image is left to the field, whose own
        errors would otherwise be taken for thresholds, and only the pixel-to-pixel part stays."""
        ev = counts != 0
        self.pixel_seen[(counts[ev] < 0).long(), y[ev], x[ev]] = True
        seen = self.pixel_seen.to(self.pixel_log_c.dtype)
        if self.local_px is None:
            self.pixel_log_c.sub_(seen * ((self.pixel_log_c * seen).sum() / seen.sum().clamp(min=1.0)))
            return
        k = 2 * self.local_px + 1

        def box_sum(a: torch.Tensor) -> torch.Tensor:  # [2, H, W] -> [2, H, W], zero outside the image
            return torch.nn.functional.avg_pool2d(a[:, None], k, 1, self.local_px, count_include_pad=True)[:, 0] * k * k

        # the box applied twice (a tent): its spectrum is >= 0, so repeated centring never amplifies a
        # pattern (one box's negative lobes grew a checkerboard 1.2x a step until training diverged)
        local_mean = box_sum(box_sum(self.pixel_log_c * seen)) / box_sum(box_sum(seen)).clamp(min=1.0)
        self.pixel_log_c.sub_(seen * local_mean)

    @property
    def field(self):
        return self.renderer.field


def build_model(scene: Scene, cfg: dict, device: torch.device) -> Model:
    """The field and renderer a config describes, for a scene (its bounds, colour, camera path)."""
    tcfg = cfg["train"]
    channels = layout_channels(scene.meta.color)
    field = make_field(tcfg["arch"], scene.meta.aabb, channels, tcfg)
    centres = torch.from_numpy(scene.require_poses().centres)
    near, far = scene_near_far(scene.meta.aabb, centres)
    near = tcfg["near"] if tcfg["near"] is not None else near
    far = tcfg["far"] if tcfg["far"] is not None else far
    C, _, _ = event_settings(scene, tcfg)
    sphere = scene_sphere(scene.meta.aabb, centres.numpy(), tcfg["mlp"]["sphere"]) if tcfg["arch"] == "mlp" else None
    renderer = Renderer(field, tcfg, near, far, tcfg["event"]["background"], sphere)
    pixel_shape = (scene.camera.height, scene.camera.width) if tcfg["event"]["pixel_thresholds"] else None
    return Model(
        renderer, C, bool(tcfg["event"]["learn_threshold"]), pixel_shape, tcfg["event"]["pixel_threshold_local_px"]
    ).to(device)


@dataclass
class _Data:
    windows: Windows
    start_frames: torch.Tensor  # [W] int64 on the device (the windows' start frames)
    end_frames: torch.Tensor  # [W] int64 on the device
    sampler: PixelSampler
    dirs_cam: torch.Tensor  # [H, W, 3]
    poses: torch.Tensor  # [F, 4, 4] float32 c2w of the frames
    flow: torch.Tensor | None  # [W, H, Wd, 2] float16 prior displacement (pixels) per window
    prior_valid: torch.Tensor | None  # [W] bool


_RANGES = TRAIN_RANGES  # the train settings' ranges (run_folder.TRAIN_RANGES)


class Trainer:
    """Trains one field on one scene into ``run_dir``. ``cfg`` is the full merged config."""

    def __init__(
        self, scene_path: str | Path, cfg: dict, run_dir: str | Path, resume: bool = False, progress: bool | None = None
    ):
        self.cfg = cfg
        self.tcfg = tcfg = cfg["train"]
        self.run_dir = Path(run_dir)
        self.world = join_world(resolve_device(tcfg["device"]))  # ddp: one of a torchrun launch's processes, or alone
        self.progress = (tcfg["progress"] if progress is None else progress) and self.world.is_main
        self.scalar_log: ScalarLog | None = None  # opened at the first record
        self.scene_path = Path(scene_path).resolve()
        existing = self._check_run_folder(resume)
        t0 = time.perf_counter()
        self.setup_s: dict[str, float] = {}  # seconds of set-up by part (outside the training time)
        self.scene = Scene.load(self.scene_path)
        self.setup_s["scene"] = time.perf_counter() - t0
        self.scene.require_poses("training")
        warning = hot_pixel_warning(self.scene.events, str(self.scene_path))
        if warning:
            print(f"fastev train: {warning}", file=sys.stderr)
        self.device = resolve_device(tcfg["device"])
        self.C, self.log_eps, self.gamma = event_settings(self.scene, tcfg)
        self._check_config()
        require_camera_travel(self.scene.trajectory, self.scene.meta.aabb, tcfg["min_camera_travel"])
        state = None
        if existing is not None:
            state = load_checkpoint(existing, map_location=self.device)
            done, steps = int(state["step"]), int(tcfg["steps"])
            if done >= steps:
                raise InputError(
                    existing,
                    "train.steps",
                    f"more than the {done} steps this checkpoint has done "
                    f"(a resumed run trains from step {done} up to train.steps)",
                    f"train.steps={steps}: nothing to train",
                )
            budget, spent = tcfg["time_budget_s"], float(state.get("elapsed", 0.0))
            if budget is not None and spent >= float(budget):
                raise InputError(
                    existing,
                    "train.time_budget_s",
                    f"more than the {spent:.1f} s this checkpoint "
                    "has trained (the budget counts the run's whole training time; null: none)",
                    f"train.time_budget_s={budget}: nothing to train",
                )
        torch.manual_seed(int(tcfg["seed"]))  # the initial weights are a function of the seed
        t0 = time.perf_counter()
        self.model = build_model(self.scene, cfg, self.device)
        self.true_thresholds = None  # [2, H, W] a simulated scene's per-pixel C+ / C-, read before training
        if self.model.pixel_log_c is not None:
            self.true_thresholds = read_sensor_thresholds(
                self.scene_path, (self.scene.camera.height, self.scene.camera.width)
            )
        self.optimizers = self._make_optimizers() + self._threshold_optimizers()
        self.precision = precision_for(tcfg, self.device)
        self.setup_s["model"] = time.perf_counter() - t0
        self.data = self._prepare_data()
        self.step = 0
        self.rollbacks = 0
        self.empty_steps = 0  # consecutive steps that marched no sample (see _count_empty_step)
        self.lr_scale = 1.0
        self.rays_per_step = int(tcfg["sampling"]["rays_per_step"])
        self.elapsed = 0.0
        self.last_scalars: dict = {}  # the latest step's scalars (for callbacks such as the live viewer)
        self.init_report = self._report_dead_init() if existing is None else None
        if state is not None:
            self._restore(state, existing)
        self.world.broadcast_model(self.model)  # ddp
        # what this call adds to the run folder (removed again if a new run fails before its first checkpoint)
        self.fresh = existing is None
        self.created_dir = not self.run_dir.exists()
        self.entries_before = set() if self.created_dir else {p.name for p in self.run_dir.iterdir()}
        self.run_dir.mkdir(parents=True, exist_ok=True)
        doc = {"scene": str(self.scene_path), "config": cfg}
        self.world.on_main(write_text, self.run_dir / "config.yaml", yaml.safe_dump(doc, sort_keys=False))  # ddp

    # ------------------------------------------------------------------ set-up
    def _report_dead_init(self) -> dict[str, float] | None:
        """The MLP's starting optical depth per network; says so on stderr when one starts empty."""
        field = self.model.field
        if not hasattr(field, "initial_optical_depth"):
            return None
        depth = field.initial_optical_depth()
        dead = empty_networks(depth)
        if dead:
            print(
                f"fastev train: warning: at train.seed={self.tcfg['seed']} the MLP's {' and '.join(dead)} "
                f"network starts with no density (optical depth across the box "
                f"{', '.join(f'{k} {v:.2g}' for k, v in depth.items())}); EventNeRF's density-head init "
                "N(0, 25) leaves such a network on the background for thousands of steps: try another "
                "train.seed (EventNeRF's configs pick one per scene)",
                file=sys.stderr,
            )
        return depth

    def _check_run_folder(self, resume: bool) -> Path | None:
        """The checkpoint to resume from (None for a new run), after the checks that need no scene: a new run
        needs an --out without checkpoints, a resumed one a checkpoint, a readable config.yaml and the
        scene it was trained on."""
        check_output_folder(self.run_dir, "--out")
        existing = latest_checkpoint(self.run_dir)
        if not resume:
            if existing is not None:
                raise FileExistsError(
                    f"{self.run_dir} already holds checkpoints; pass --resume to continue it or choose another --out"
                )
            return None
        if existing is None:
            raise InputError(
                self.run_dir,
                "--resume",
                "a run folder holding a checkpoint to continue (leave out --resume to start a new run)",
                f"nothing to resume: no checkpoint under {self.run_dir / 'checkpoints'}",
            )
        old_scene, _ = read_run_config(self.run_dir, check=False)  # the config it is about to replace
        if not same_path(old_scene, self.scene_path):
            raise InputError(
                self.run_dir / "config.yaml",
                "scene",
                f"the scene the run was trained on ({old_scene}) to resume it (start a new run for another scene)",
                f"SCENE {self.scene_path}",
            )
        return existing

    def _check_config(self) -> None:
        check_train_config(self.tcfg, "config")

    def _make_optimizers(self) -> list[torch.optim.Optimizer]:
        field, tcfg = self.model.field, self.tcfg
        extra = [self.model.log_c] if self.model.log_c.requires_grad else []
        if field.arch == "hashgrid":
            hc = tcfg["hashgrid"]
            groups = field.param_groups(hc)
            if extra:
                groups.append({"params": extra, "weight_decay": 0.0})
            return [torch.optim.Adam(groups, lr=hc["lr"], eps=hc["eps"], betas=(0.9, 0.99))]
        lr = tcfg["mlp"]["lr"]
        coarse, fine = field.param_groups(tcfg["mlp"])
        return [torch.optim.Adam(coarse, lr=lr), torch.optim.Adam(fine + extra, lr=lr)]

    def _threshold_optimizers(self) -> list[torch.optim.Optimizer]:
        """The per-pixel thresholds' own Adam (none without train.event.pixel_thresholds)."""
        if self.model.pixel_log_c is None:
            return []
        return [
            torch.optim.Adam([self.model.pixel_log_c], lr=self.tcfg["event"]["pixel_threshold_lr"], betas=(0.9, 0.99))
        ]

    def _prepare_data(self) -> _Data:
        tr = self.scene.trajectory
        windows = scene_windows(self.scene, self.tcfg)
        # the sampler draws on the CPU: keeping the per-frame sums there avoids a device round trip a window
        cum = torch.from_numpy(self.scene.events.cumulative_at(tr.timestamps))
        sampler = PixelSampler(
            cum,
            torch.from_numpy(windows.start_frames),
            torch.from_numpy(windows.end_frames),
            self.tcfg["sampling"],
            torch.Generator(),
            self._limited_cumulative(tr.timestamps),
        )
        dirs = torch.from_numpy(self.scene.camera.pixel_directions()).to(self.device)
        poses = torch.from_numpy(tr.poses).float().to(self.device)
        flow = valid = None
        L = self.tcfg["losses"]
        if L["grad"]["weight"] > 0 or L["geo"]["weight"] > 0:
            from ..priors.epipolar import scene_motion
            from ..priors.prior import load_or_compute_prior

            t0 = time.perf_counter()
            prior = self.world.main_first(  # ddp: rank 0 fills the prior cache, the others read it
                load_or_compute_prior,
                self.scene_path,
                self.scene.events,
                windows,
                self.cfg["priors"],
                device=str(self.device),
                progress=self.progress,
                motion=scene_motion(self.scene),
            )
            flow = torch.from_numpy(prior.flow).to(self.device)
            valid = torch.from_numpy(prior.valid).to(self.device)
            self.setup_s["prior (load or compute)"] = time.perf_counter() - t0
        start = torch.from_numpy(windows.start_frames).to(self.device)
        end = torch.from_numpy(windows.end_frames).to(self.device)
        return _Data(windows, start, end, sampler, dirs, poses, flow, valid)

    def _limited_cumulative(self, times: np.ndarray) -> torch.Tensor | None:  # times: [F] frame times, s
        """[F, H, W] cumulative count of the rate-limited events (``train.event.refractory_s``), or None."""
        ecfg = self.tcfg["event"]
        tau = scene_refractory_s(ecfg["refractory_s"], self.scene.meta.extra, str(self.scene_path / "scene.yaml"))
        self.refractory = None
        if tau is None:
            return None
        t0 = time.perf_counter()
        flags = rate_limited_events(self.scene.events, tau, float(ecfg["refractory_slack"]))
        self.refractory = {
            "refractory_s": tau,
            "slack": float(ecfg["refractory_slack"]),
            "rate_limited_event_share": round(float(flags.mean()) if len(flags) else 0.0, 4),
        }
        cum = torch.from_numpy(self.scene.events.cumulative_at(times, weights=flags))
        self.setup_s["rate-limited events"] = time.perf_counter() - t0
        return cum

    # ------------------------------------------------------------------ one step
    def _seed_step(self, step: int) -> None:
        seed = int(self.tcfg["seed"]) * 1_000_003 + step
        self.data.sampler.gen.manual_seed(seed)
        torch.manual_seed(seed)

    def _n_pixels(self) -> int:
        s = self.tcfg["sampling"]
        quantum = (
            max(1, s["patch_size"] ** 2 if self.data.sampler.uses_patches else 1)
            * self.tcfg["window"]["windows_per_step"]
        )
        return max(quantum, (self.rays_per_step // quantum) * quantum)

    def compute_losses(self, batch: PixelBatch, step: int) -> dict[str, torch.Tensor]:
        """Render both ends of every sampled window and evaluate the configured losses."""
        d, dev = self.data, self.device
        jitter = torch.rand(2 * len(batch), device=dev)
        batch, jitter = self.world.shard(batch, jitter)  # ddp: this rank's block of the step's pixels
        win, y, x, rays_o, rays_d = self._rays(batch)
        samples = None
        if self.model.renderer.grid is not None:
            samples = self.model.renderer.march(rays_o, rays_d, jitter)
            cap = self.tcfg["sampling"]["max_samples_per_step"]
            if cap is not None and samples.t_starts.numel() > int(cap):
                # the grid changed under an adapted ray count: keep the first pixels that fit the cap
                batch, jitter = self._trim(batch, jitter, samples.packed_info[:, 1], int(cap))
                win, y, x, rays_o, rays_d = self._rays(batch)
                samples = self.model.renderer.march(rays_o, rays_d, jitter)
        out = self.model.renderer(rays_o, rays_d, jitter=jitter, samples=samples, pairs=True)
        if self.world.distributed:  # ddp: every rank's renders; the losses below see the whole batch
            batch, out = self.world.gather(batch, out)
            win, y, x, rays_o, rays_d = self._rays(batch)
        reopened = self._reopen_grid(batch, rays_o, rays_d, out["opacity"])
        flow = geo_signal = None
        if d.flow is not None:
            with PHASES("prior lookup"):
                flow = d.flow[win, y, x].float()  # [R, 2] displacement over the window, pixels
                geo_signal = self._geo_signal(flow, win, y, x)
        with PHASES("losses"):
            losses = self._losses(out, batch, win, self._channel(y, x), flow, geo_signal, step)
        losses["n_pixels"] = torch.tensor(len(batch))  # after a trim, fewer than were drawn
        if reopened is not None:
            losses["grid_reopened"] = torch.tensor(float(reopened))
        return losses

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
        tau = self.tcfg["hashgrid"]["grid_reopen_opacity"] if self.model.renderer.grid is not None else None
        if tau is None:
            return None
        with torch.no_grad(), PHASES("occupancy update"):
            fired = (batch.target != 0).to(opacity.device).repeat(2)
            pick = fired & (opacity.detach() < float(tau))
            return self.model.renderer.reopen_grid(rays_o[pick], rays_d[pick])

    def _geo_signal(
        self,
        flow: torch.Tensor,  # [R, 2] prior displacement over each ray's window, pixels
        win: torch.Tensor,
        y: torch.Tensor,
        x: torch.Tensor,
    ) -> torch.Tensor | None:  # [R] each
        """[R] what the geometry loss compares with inverse depth (None when the loss is off): the flow
        magnitude (``train.losses.geo.flow: magnitude``, the paper's) or the inverse distance the flow
        implies once the window's known camera rotation is removed (``derotated``)."""
        geo = self.tcfg["losses"]["geo"]
        if geo["weight"] <= 0:
            return None
        if geo["flow"] == "magnitude":
            return flow.norm(dim=-1)
        d, cam = self.data, self.scene.camera
        return flow_inverse_distance(
            flow, d.dirs_cam[y, x], d.poses[d.start_frames[win]], d.poses[d.end_frames[win]], cam.fx, cam.fy
        )

    def _rays(self, batch: PixelBatch):
        """Window [R], y [R], x [R] on the device and the rays [2R, 3] (origins, directions) of both
        ends of each pixel's window: the window's start pose first, then its end pose."""
        d, dev = self.data, self.device
        win, y, x = batch.window.to(dev), batch.y.to(dev), batch.x.to(dev)
        dirs = d.dirs_cam[y, x]
        o0, d0 = rays_from_directions(dirs, d.poses[d.start_frames[win]])
        o1, d1 = rays_from_directions(dirs, d.poses[d.end_frames[win]])
        return win, y, x, torch.cat([o0, o1]), torch.cat([d0, d1])

    def _trim(
        self,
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

    def _losses(
        self,
        out: dict,
        batch: PixelBatch,
        win: torch.Tensor,  # [R] window of each pixel
        channel: torch.Tensor,  # [R] int64 colour channel each pixel sees
        flow: torch.Tensor | None,  # [R, 2] prior displacement over the window, pixels
        geo_signal: torch.Tensor | None,  # [R] the geometry loss's flow side (see _geo_signal)
        step: int,
    ) -> dict[str, torch.Tensor]:
        d, dev, L, R = self.data, self.device, self.tcfg["losses"], len(batch)
        counts, table, offsets = batch.target.to(dev), self.model.pixel_log_c, None
        if table is not None:
            learning = step >= self.tcfg["event"]["pixel_threshold_after"]  # before: no gradient, no penalty
            y, x = batch.y.to(dev), batch.x.to(dev)
            offsets = pixel_offsets(counts, table if learning else table.detach(), y, x)
        target = event_target(counts, self.model.log_c, offsets)

        def logi(color):
            return log_intensity(color.gather(1, channel[:, None])[:, 0], self.gamma, self.log_eps)

        L0, L1 = logi(out["color"][:R]), logi(out["color"][R:])
        bound = None if batch.limited is None else batch.limited.to(dev)
        losses = {"event": event_loss(L0, L1, target, bound)}
        if "color_coarse" in out:  # EventNeRF trains the coarse network on the same loss
            losses["event"] = losses["event"] + event_loss(
                logi(out["color_coarse"][:R]), logi(out["color_coarse"][R:]), target, bound
            )
        if flow is not None:
            if L["grad"]["weight"] > 0:
                n = batch.patch_size
                colour = self.model.field.channels > 1  # the gradient of every channel, each pixel's own compared
                start = (
                    log_intensity(out["color"][:R], self.gamma, self.log_eps).reshape(-1, n, n, 3)
                    if colour
                    else L0.reshape(-1, n, n)
                )
                losses["grad"] = gradient_loss(
                    start,
                    flow.reshape(-1, n, n, 2),
                    target.reshape(-1, n, n),
                    d.prior_valid[win.reshape(-1, n * n)[:, 0]],
                    L["grad"]["max_flow_px"],
                    L["grad"]["min_flow_px"],
                    None if bound is None or not self.tcfg["event"]["refractory_grad"] else bound.reshape(-1, n, n),
                    channel.reshape(-1, n, n) if colour else None,
                )
            if L["geo"]["weight"] > 0:
                ev = (batch.target.to(dev) != 0) & d.prior_valid[win]
                thr = opacity_threshold(step, L["geo"]["opacity_threshold"], L["geo"]["opacity_warmup_steps"])
                losses["geo"] = geometry_loss(
                    geo_signal[ev], out["depth"][:R][ev], out["opacity"][:R][ev], thr, win[ev]
                )
        if "distortion" in out:  # the end rays' (EventNeRF's ldist), weighed against the event loss as there
            losses["ldist"] = out["distortion"].mean()
        balance = {"ldist": ldist_balance(self.model.field.channels)}
        total = sum(L[k]["weight"] * balance.get(k, 1.0) * v for k, v in losses.items())
        if offsets is not None and offsets.requires_grad:
            self._threshold_pixels = (counts, y, x)  # centred on after the optimiser step
            losses["threshold_reg"] = threshold_offset_penalty(counts, offsets)
            total = total + self.tcfg["event"]["pixel_threshold_reg"] * losses["threshold_reg"]
        losses["total"] = total
        losses["n_samples"] = out["n_samples"]
        return losses

    def _channel(self, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """[R] int64 channel each pixel sees: 0 for mono; R/G/G/B of an RGGB mosaic for colour."""
        if self.model.field.channels == 1:
            return torch.zeros_like(y)
        return bayer_channel(y, x)

    def train_step(self) -> dict[str, float]:
        """One optimiser step (with the occupancy-grid update); returns its scalars."""
        step = self.step
        self._seed_step(step)
        self.model.train()
        with PHASES("occupancy update"):
            self.model.renderer.update_grid(step)
        with PHASES("sampling"):
            batch = self.data.sampler.sample(
                self._n_pixels() * self.world.size, self.tcfg["window"]["windows_per_step"]
            )
        self._threshold_pixels = None
        # the kernels' value checks (a reduction and a host sync per op call) on every
        # train.value_checks_every-th step, step 0 included; between them a NaN still reaches the loss and
        # the divergence check below (the kernels give NaN features for NaN positions, composite passes
        # NaN densities)
        checked = step % int(self.tcfg["value_checks_every"]) == 0
        with value_checks(checked):
            losses = self.compute_losses(batch, step)
        total = losses["total"]
        if not self._healthy(total):
            return {"total": float(total.detach()), "diverged": 1.0}
        n_samples, n_pixels = int(losses.pop("n_samples")), int(losses.pop("n_pixels"))
        extra = {"rays": 2 * n_pixels, "samples": n_samples}
        if n_samples == 0:
            self._count_empty_step()
            extra["empty"] = 1.0
        else:
            self.empty_steps = 0
            for opt in self.optimizers:
                opt.zero_grad(set_to_none=True)
            with PHASES("backward"), value_checks(checked):
                self.precision.backward(total)
            self.world.reduce_gradients(self.model)  # ddp
            with PHASES("optimiser"):
                self.precision.step(self.optimizers)
                if self._threshold_pixels is not None:
                    self.model.centre_thresholds(*self._threshold_pixels)
            self._adapt_rays(n_samples / self.world.size, n_pixels / self.world.size)  # ddp: per rank
        self.step += 1
        return {k: float(v.detach()) for k, v in losses.items()} | extra

    def _count_empty_step(self) -> None:
        """A step whose rays marched no sample (the occupancy grid holds nothing they cross) has
        nothing to learn from (a learned contrast threshold would only shrink): no optimiser step, but
        the step counts, so that the grid's next update comes. Too many in a row is an error."""
        self.empty_steps += 1
        limit = 4 * int(self.tcfg["hashgrid"]["grid_update_every"])
        if self.empty_steps > limit:
            raise TrainingError(
                f"step {self.step + 1}: {self.empty_steps} steps in a row marched no sample (the "
                "occupancy grid has no occupied cell on the sampled rays); check the scene's "
                "bounds (scene.yaml aabb) and train.hashgrid.grid_threshold"
            )

    def _healthy(self, total: torch.Tensor) -> bool:
        v = float(total.detach())
        return math.isfinite(v) and v <= float(self.tcfg["divergence"]["max_loss"])

    def _adapt_rays(self, n_samples: int, n_pixels: int) -> None:
        s = self.tcfg["sampling"]
        if self.model.field.arch != "hashgrid" or not s["adaptive_rays"]:
            return
        per_ray = n_samples / (2 * n_pixels)
        want = s["target_samples"] / (2 * per_ray)
        # up slowly (moving average), down at once when a step marched far more than the target
        new = want if n_samples > 1.5 * s["target_samples"] else 0.9 * self.rays_per_step + 0.1 * want
        self.rays_per_step = int(min(s["max_rays_per_step"], max(256, new)))

    # ------------------------------------------------------------------ checkpoints
    def state(self) -> dict:
        return {
            "step": self.step,
            "model": self.model.state_dict(),
            "optimizers": [o.state_dict() for o in self.optimizers],
            "config": self.cfg,
            "scene": str(self.scene_path),
            "rays_per_step": self.rays_per_step,
            "elapsed": self.elapsed,
            "lr_scale": self.lr_scale,
            "rollbacks": self.rollbacks,
            "grad_scaler": self.precision.state_dict(),
        }

    def _restore(self, state: dict, path: Path) -> None:
        load_model_state(self.model, state, path, self.cfg)
        saved = state.get("optimizers")
        if not isinstance(saved, list) or len(saved) != len(self.optimizers):
            raise InputError(
                path,
                "optimizers",
                f"{len(self.optimizers)} optimiser state(s), as train.arch {self.tcfg['arch']} with this config trains",
                repr(type(saved).__name__ if not isinstance(saved, list) else len(saved)),
            )
        for opt, s in zip(self.optimizers, saved):
            try:
                opt.load_state_dict(s)
            except (ValueError, KeyError, TypeError) as e:  # parameter groups of another config
                raise InputError(
                    path,
                    "optimizers",
                    "optimiser states that fit this config's parameters "
                    "(same train.arch, field sizes, train.event.learn_threshold and pixel_thresholds)",
                    str(e),
                ) from None
        self.step = int(state["step"])
        self.rays_per_step = int(state.get("rays_per_step", self.rays_per_step))
        self.elapsed = float(state.get("elapsed", 0.0))
        self.lr_scale = float(state.get("lr_scale", 1.0))
        self.rollbacks = int(state.get("rollbacks", 0))
        self.precision.load_state_dict(state.get("grad_scaler") or {})

    def save(self) -> Path:
        keep = int(self.tcfg["keep_checkpoints"])
        return self.world.on_main(save_checkpoint, self.run_dir, self.step, self.state(), keep)  # ddp

    def _non_finite_weight(self) -> str | None:
        """The first weight (state-dict entry) holding NaN or inf, else None."""
        return first_non_finite(self.model.state_dict())

    def _rollback(self, bad_value: float, reason: str | None = None) -> None:
        dcfg = self.tcfg["divergence"]
        ck = latest_checkpoint(self.run_dir)
        what = reason or f"loss {bad_value}"
        if ck is None or self.rollbacks >= int(dcfg["max_rollbacks"]):
            raise TrainingError(
                f"training diverged at step {self.step} ({what}); "
                f"{'no checkpoint to roll back to' if ck is None else 'too many rollbacks'}"
            )
        bad_step, rollbacks, scale = self.step, self.rollbacks + 1, self.lr_scale * float(dcfg["lr_decay_on_rollback"])
        self._restore(load_checkpoint(ck, map_location=self.device), ck)
        ratio = scale / self.lr_scale  # the checkpoint's optimisers carry its own scale
        self.rollbacks, self.lr_scale = rollbacks, scale
        for opt in self.optimizers:
            for g in opt.param_groups:
                g["lr"] = g["lr"] * ratio
        self._log(
            {
                "event": "rollback",
                "bad_step": bad_step,
                "loss": bad_value,
                "to_step": self.step,
                "lr_scale": self.lr_scale,
                **({"reason": reason} if reason else {}),
            }
        )
        print(
            f"fastev train: {what} at step {bad_step}: rolled back to step {self.step}, "
            f"learning rate x{self.lr_scale:g}",
            file=sys.stderr,
        )

    # ------------------------------------------------------------------ loop
    def _log(self, record: dict) -> None:
        if not self.world.is_main:  # ddp
            return
        if self.scalar_log is None:
            self.scalar_log = ScalarLog(self.run_dir, self.tcfg.get("tensorboard", "auto"))
        self.scalar_log.write(record)

    def run(self, callback=None, callback_every: int = 0) -> dict:
        """Train until ``train.steps`` or ``train.time_budget_s``. ``callback(trainer)`` runs every
        ``callback_every`` steps (and at the end), outside the timed training time. A TrainingError of a
        new run before any checkpoint past step 0 removes what this call wrote (see :meth:`_discard`)."""
        try:
            return self._run(callback, callback_every)
        except TrainingError as e:
            note = self._discard()
            if note is None:
                raise
            raise TrainingError(f"{e}; {note}") from None

    def _discard(self) -> str | None:
        """For a new run with no checkpoint past step 0: remove the run folder this call created (or, in a
        folder that was there before, the entries this call added) and say so; else None (a resumed run, or
        one with a later checkpoint, keeps its folder)."""
        if not self.world.is_main:  # ddp
            return None
        if self.scalar_log is not None:
            self.scalar_log.close()
            self.scalar_log = None
        if not self.fresh or any(p.name != "step_0000000.pt" for p in list_checkpoints(self.run_dir)):
            return None
        if self.created_dir:
            shutil.rmtree(self.run_dir, ignore_errors=True)
            return f"removed the run folder {self.run_dir} (no checkpoint past step 0 was saved)"
        for p in self.run_dir.iterdir():
            if p.name in self.entries_before:
                continue
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
        return f"removed what this call wrote in {self.run_dir} (no checkpoint past step 0 was saved)"

    def _run(self, callback, callback_every: int) -> dict:
        tcfg = self.tcfg
        steps, budget = int(tcfg["steps"]), tcfg["time_budget_s"]
        if self.step == 0 and latest_checkpoint(self.run_dir) is None:
            self.save()  # step-0 checkpoint: the rollback target before the first periodic one
        t_last, rays_acc, last = time.perf_counter(), 0, {}
        bar = progress_bar(steps, "train", "step", self.progress, initial=self.step)
        while self.step < steps and (budget is None or self.elapsed < float(budget)):
            t0 = time.perf_counter()
            scalars = self.train_step()
            if scalars.get("diverged"):
                self._rollback(scalars["total"])
                continue
            self._sync()
            self.elapsed = self.world.same_value(self.elapsed + time.perf_counter() - t0)  # ddp: one budget
            s = self.step
            advance_to(bar, s)
            ending = s >= steps or (budget is not None and self.elapsed >= float(budget))
            if s % int(tcfg["checkpoint_every"]) == 0 or ending:
                bad = self._non_finite_weight()  # no checkpoint ever holds NaN / inf weights
                if bad is not None:
                    self._rollback(scalars["total"], f"weight {bad} not finite after the step")
                    continue
            rays_acc += scalars["rays"]
            last = self.last_scalars = scalars
            if s % int(tcfg["log_every"]) == 0 or s == steps:
                now = time.perf_counter()
                rec = {
                    "step": s,
                    "time_s": round(self.elapsed, 4),
                    **scalars,
                    "rays_per_s": rays_acc / max(now - t_last, 1e-9),
                    "C": float(torch.exp(self.model.log_c)),
                }
                if self.model.pixel_log_c is not None:  # RMS log offset of the pixel-polarities learned so far
                    moved = self.model.pixel_log_c.detach()[self.model.pixel_seen]
                    rec["pixel_threshold_rms"] = float(moved.square().mean().sqrt()) if moved.numel() else 0.0
                if self.model.renderer.grid is not None:
                    rec["occupancy"] = self.model.renderer.grid.occupancy_fraction()
                self._log(rec)
                bar.set_postfix_str(
                    f"loss {scalars['total']:.5f}  event {scalars['event']:.5f}  "
                    f"{rec['rays_per_s'] / 1e3:.1f}k rays/s  {self.elapsed:.0f}"
                    + (f"/{float(budget):.0f}" if budget is not None else "")
                    + " s",
                    refresh=False,
                )
                t_last, rays_acc = now, 0
            if int(tcfg["val_every"]) and s % int(tcfg["val_every"]) == 0:
                self.validate()
            if s % int(tcfg["checkpoint_every"]) == 0:
                self.save()
            if callback is not None and callback_every and s % callback_every == 0:
                callback(self)
        if callback is not None:
            callback(self)
        if last and self.step % int(tcfg["log_every"]) != 0 and self.step != steps:
            # stopped by the time budget between log steps: log where it ended
            self._log(
                {
                    "step": self.step,
                    "time_s": round(self.elapsed, 4),
                    **last,
                    "rays_per_s": rays_acc / max(time.perf_counter() - t_last, 1e-9),
                }
            )
        bar.close()
        final = self.save()
        if self.scalar_log is not None:
            self.scalar_log.close()
            self.scalar_log = None
        summary = {
            "steps": self.step,
            "train_time_s": self.elapsed,
            "arch": tcfg["arch"],
            "checkpoint": str(final),
            "rollbacks": self.rollbacks,
            "last": last,
            "device": str(self.device),
            "contrast_threshold": float(torch.exp(self.model.log_c)),
            "setup_s": {k: round(v, 3) for k, v in self.setup_s.items()},
            "precision": self.precision.name,
        }
        if self.model.pixel_log_c is not None:
            summary["pixel_thresholds"] = self._report_pixel_thresholds()
        if self.refractory is not None:
            summary["refractory"] = self.refractory
        if self.init_report is not None:
            summary["initial_optical_depth"] = self.init_report
        if self.world.is_main:  # ddp
            write_json(self.run_dir / "summary.json", summary)
            self._plot_losses()
        return summary

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize()

    @torch.no_grad()
    def validate(self) -> list[Path]:
        """Render a few views (ground-truth views where present) into ``val/``."""
        from ..plots import depth_to_color, save_panel, to_uint8

        if not self.world.is_main:  # ddp
            return []

        self.model.eval()
        gt = self.scene.gt
        n = int(self.tcfg["val_views"])
        if gt is not None and len(gt):
            idx = np.linspace(0, len(gt) - 1, n).round().astype(int)
            poses = [(gt.poses[i], gt.intensity[i] if gt.intensity is not None else None) for i in idx]
        else:
            tr = self.scene.trajectory
            idx = np.linspace(0, len(tr) - 1, n).round().astype(int)
            poses = [(tr.poses[i], None) for i in idx]
        paths = []
        for k, (c2w, ref) in enumerate(poses):
            r = render_image(self.model.renderer, self.data.dirs_cam, torch.from_numpy(c2w).float().to(self.device))
            tiles = [
                to_uint8(r["color"].cpu().numpy()),
                depth_to_color(r["depth"].cpu().numpy(), r["opacity"].cpu().numpy() > 0.5),
            ]
            labels = ["render", "depth"]
            if ref is not None:
                tiles.insert(0, to_uint8(ref))
                labels.insert(0, "ground truth")
            paths.append(save_panel(self.run_dir / "val" / f"step_{self.step:07d}_view{k}.png", tiles, labels))
        self.model.train()
        return paths

    def _report_pixel_thresholds(self) -> dict:
        """The learned per-pixel thresholds' figures (against the scene's true ones when it has them)
        and their image, RUN/thresholds.png."""
        offsets = self.model.pixel_log_c.detach().cpu().double().numpy()
        C = float(torch.exp(self.model.log_c))
        seen = self.model.pixel_seen.cpu().numpy()
        self.world.on_main(
            save_threshold_image, self.run_dir / "thresholds.png", offsets, seen, C, self.true_thresholds
        )
        return threshold_summary(offsets, seen, C, self.true_thresholds)

    def _plot_losses(self) -> None:
        from ..plots import PLOTS_EXTRA, plot_curves, plots_available

        log = self.run_dir / "log.jsonl"
        if not log.is_file():
            return
        if not plots_available():
            if self.progress:
                print(f"fastev train: no loss.png (the losses are in log.jsonl): {PLOTS_EXTRA}", file=sys.stderr)
            return
        rows = [json.loads(l) for l in log.read_text().splitlines() if l.strip()]
        rows = [r for r in rows if "step" in r and "event" in r]
        if not rows:
            return
        keys = [k for k in ("total", "event", "grad", "geo") if k in rows[-1]]
        series = {
            k: (
                np.array([r["step"] for r in rows if k in r]),  # a non-finite value is logged as null
                np.array([np.nan if r[k] is None else r[k] for r in rows if k in r], dtype=float),
            )
            for k in keys
        }
        plot_curves(self.run_dir / "loss.png", series, "training losses", "step", "loss", log_y=True)
