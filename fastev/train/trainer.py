"""The training loop: event loss (EventNeRF) + PAEv3d's gradient and geometry losses.

The model is ``fastev.model``'s, the data it trains on ``fastev.train.data``'s, a step's losses
``fastev.train.objective``'s and the files ``fastev.train.folder``'s; this module steps, logs, checkpoints
and rolls back. Every random draw of step k comes from generators seeded with (seed, k), so a resumed run
repeats exactly the steps an uninterrupted run takes.

``resume`` continues the newest checkpoint of an existing run on the same scene, with a config that
builds the same model, up to a ``train.steps`` beyond the checkpoint's step; anything else is an
error before the run folder is touched. A new run that ends in a TrainingError before any checkpoint
past step 0 exists leaves no run folder behind (the error says so).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import torch

from fastev_kernels import value_checks

from ..config import Config
from ..errors import TrainingError
from ..model import build_model, event_settings, resolve_device
from ..progress_bars import advance_to, progress_bar
from ..sampling import PixelBatch
from ..timing import PHASES
from .checkpoint import check_resumable, first_non_finite, load_checkpoint, load_model_state, load_optimizer_states
from .data import build_training_data, open_training_scene, warn
from .distributed import join_world
from .folder import RunFolder
from .objective import HOST_COUNTS, Objective
from .pixel_thresholds import read_sensor_thresholds, report_learned_thresholds
from .precision import precision_for, scale_learning_rates
from .prefetch import BatchPrefetcher
from .ray_budget import RayBudget
from .run_folder import check_train_config
from .validation import render_validation_views

__all__ = ["Trainer"]


class Trainer:
    """Trains one model on one scene into ``run_dir``. ``cfg`` is the full merged config (or its typed
    :class:`~fastev.config.Config`)."""

    def __init__(
        self,
        scene_path: str | Path,
        cfg: Config | dict,
        run_dir: str | Path,
        resume: bool = False,
        progress: bool | None = None,
    ):
        self.settings = Config.from_dict(cfg)  # a mapping (load_config's) is checked here
        check_train_config(self.settings.train, "config")
        self.cfg = dict(self.settings.to_dict())  # plain: it goes into every checkpoint
        self.tcfg = tcfg = self.settings.train
        self.run_dir = Path(run_dir)
        self.folder = RunFolder(self.run_dir, tcfg.tensorboard)
        self.device = resolve_device(tcfg.device)
        self.world = join_world(self.device)  # one of a torchrun launch's processes, or alone
        self.progress = (tcfg.progress if progress is None else progress) and self.world.is_main
        self.scene_path = Path(scene_path).resolve()
        existing = self.folder.checkpoint_to_resume(resume, self.scene_path)
        t0 = time.perf_counter()
        self.scene = open_training_scene(self.scene_path, tcfg)
        self.setup_s: dict[str, float] = {"scene": time.perf_counter() - t0}  # seconds of set-up by part
        self.C, self.log_eps, self.gamma = event_settings(self.scene, tcfg)
        state = None
        if existing is not None:
            state = load_checkpoint(existing, map_location=self.device)
            check_resumable(state, existing, tcfg.steps, tcfg.time_budget_s)
        torch.manual_seed(tcfg.seed)  # the initial weights are a function of the seed
        t0 = time.perf_counter()
        self.model = build_model(self.scene, tcfg, self.device)
        self.true_thresholds = None  # [2, H, W] a simulated scene's per-pixel C+ / C-, read before training
        if self.model.pixel_log_c is not None:
            self.true_thresholds = read_sensor_thresholds(
                self.scene_path, (self.scene.camera.height, self.scene.camera.width)
            )
        self.optimizers = self.model.optimizers(tcfg)
        self.precision = precision_for(tcfg, self.device)
        self.setup_s["model"] = time.perf_counter() - t0
        # rank 0 fills the scene's prior cache first, the other ranks then read it
        self.data = self.world.main_first(
            build_training_data, self.scene, self.scene_path, self.settings, self.device, self.progress
        )
        self.setup_s.update(self.data.setup_s)
        self.objective = Objective(self.model, self.data, tcfg, self.log_eps, self.gamma, self.device, self.world)
        self.step = self.rollbacks = self.empty_steps = 0  # empty_steps: see _count_empty_step
        self.lr_scale, self.elapsed = 1.0, 0.0
        self.rays = RayBudget(tcfg.sampling, tcfg.window.windows_per_step, self.model.adapts_rays)
        self.prefetch = BatchPrefetcher(self._draw_batch, tcfg.sampling.prefetch)
        self.last_scalars: dict = {}  # the latest step's scalars (for callbacks such as the live viewer)
        self.init_report = self.model.initial_report() if existing is None else None
        warn(None if self.init_report is None else self.model.initial_warning(self.init_report, tcfg.seed))
        if state is not None:
            self._restore(state, existing)
        self.world.broadcast_model(self.model)
        self.world.on_main(self.folder.open, self.scene_path, self.cfg, fresh=existing is None)

    # ------------------------------------------------------------------ one step
    def _step_seed(self, step: int) -> int:
        return self.tcfg.seed * 1_000_003 + step

    def _draw_batch(self, step: int, n_pixels: int) -> PixelBatch:
        """Step ``step``'s pixels (``n_pixels`` of them, every rank's), from the sampler seeded by the step alone:
        the same batch whichever thread draws it and whenever (``BatchPrefetcher``)."""
        self.data.sampler.gen.manual_seed(self._step_seed(step))
        return self.data.sampler.sample(n_pixels, self.tcfg.window.windows_per_step)

    def _step_pixels(self) -> int:
        """The pixels of the next step's global batch (every rank draws the same one, renders its block)."""
        return self.rays.n_pixels() * self.world.size

    def compute_losses(self, batch: PixelBatch, step: int) -> dict[str, torch.Tensor]:
        """The step's losses (``Objective``), noting the pixels whose thresholds are centred after it."""
        result = self.objective(batch, step)
        self._threshold_pixels = result.threshold_pixels
        return result.losses

    def train_step(self) -> dict[str, float]:
        """One optimiser step (with the occupancy-grid update); returns its scalars."""
        step = self.step
        torch.manual_seed(self._step_seed(step))  # the rays' jitter and the kernels' draws
        if not self.model.training:  # what sets eval mode sets it on the whole model: no walk over it every step
            self.model.train()
        with PHASES("occupancy update"):
            self.model.update_grid(step)
        with PHASES("sampling"):  # drawn during the previous step's backward where it prepared this one
            batch = self.prefetch.batch(step, self._step_pixels())
        self._threshold_pixels = None
        # the kernels' value checks (a reduction and a host sync per op call) on every
        # train.value_checks_every-th step, step 0 included; between them a NaN still reaches the loss and
        # the divergence check below
        checked = step % self.tcfg.value_checks_every == 0
        with value_checks(checked):
            losses = self.compute_losses(batch, step)
        total = losses["total"]
        scalars = _read_scalars(losses)  # one wait for all of them; the backward and optimiser are not waited for
        loss = scalars["total"]
        if not (math.isfinite(loss) and loss <= self.tcfg.divergence.max_loss):
            return {"total": loss, "diverged": 1.0}
        n_samples, n_pixels = int(scalars.pop("n_samples")), int(scalars.pop("n_pixels"))
        extra = {"rays": 2 * n_pixels, "samples": n_samples}
        if n_samples == 0:
            self._count_empty_step()
            extra["empty"] = 1.0
        else:
            self.empty_steps = 0
            self.rays.update(n_samples / self.world.size, n_pixels / self.world.size)  # per rank
        # the next step's pixels need only its count: drawn on the worker while the host queues this backward
        self.prefetch.prepare(step + 1, self._step_pixels())
        if n_samples:
            for opt in self.optimizers:
                opt.zero_grad(set_to_none=True)
            with PHASES("backward"), value_checks(checked):
                self.precision.backward(total)
            self.world.reduce_gradients(self.model)
            with PHASES("optimiser"):
                self.precision.step(self.optimizers)
                if self._threshold_pixels is not None:
                    self.model.centre_thresholds(*self._threshold_pixels)
        self.step += 1
        return scalars | extra

    def _count_empty_step(self) -> None:
        """A step whose rays marched no sample (the occupancy grid holds nothing they cross) has nothing to
        learn from: no optimiser step, but the step counts, so that the grid's next update comes. Too many
        in a row is an error."""
        self.empty_steps += 1
        if self.empty_steps > 4 * self.tcfg.hashgrid.grid_update_every:
            raise TrainingError(
                f"step {self.step + 1}: {self.empty_steps} steps in a row marched no sample (the "
                "occupancy grid has no occupied cell on the sampled rays); check the scene's "
                "bounds (scene.yaml aabb) and train.hashgrid.grid_threshold"
            )

    # ------------------------------------------------------------------ checkpoints
    def state(self) -> dict:
        return {
            "step": self.step,
            "model": self.model.state_dict(),
            "optimizers": [o.state_dict() for o in self.optimizers],
            "config": self.cfg,
            "scene": str(self.scene_path),
            "rays_per_step": self.rays.rays_per_step,
            "elapsed": self.elapsed,
            "lr_scale": self.lr_scale,
            "rollbacks": self.rollbacks,
            "grad_scaler": self.precision.state_dict(),
        }

    def _restore(self, state: dict, path: Path) -> None:
        load_model_state(self.model, state, path, self.cfg)
        load_optimizer_states(self.optimizers, state, path, self.tcfg.arch)
        self.step = int(state["step"])
        self.rays.rays_per_step = int(state.get("rays_per_step", self.rays.rays_per_step))
        self.elapsed = float(state.get("elapsed", 0.0))
        self.lr_scale = float(state.get("lr_scale", 1.0))
        self.rollbacks = int(state.get("rollbacks", 0))
        self.precision.load_state_dict(state.get("grad_scaler") or {})

    def save(self) -> Path:
        return self.world.on_main(self.folder.save_checkpoint, self.step, self.state(), self.tcfg.keep_checkpoints)

    def _rollback(self, bad_value: float, reason: str | None = None) -> None:
        dcfg, ck = self.tcfg.divergence, self.folder.latest_checkpoint()
        what = reason or f"loss {bad_value}"
        if ck is None or self.rollbacks >= dcfg.max_rollbacks:
            raise TrainingError(
                f"training diverged at step {self.step} ({what}); "
                f"{'no checkpoint to roll back to' if ck is None else 'too many rollbacks'}"
            )
        bad_step, rollbacks, scale = self.step, self.rollbacks + 1, self.lr_scale * dcfg.lr_decay_on_rollback
        self._restore(load_checkpoint(ck, map_location=self.device), ck)
        ratio = scale / self.lr_scale  # the checkpoint's optimisers carry its own scale
        self.rollbacks, self.lr_scale = rollbacks, scale
        scale_learning_rates(self.optimizers, ratio)
        record = {"event": "rollback", "bad_step": bad_step, "loss": bad_value, "to_step": self.step}
        self._log(record | {"lr_scale": self.lr_scale} | ({"reason": reason} if reason else {}))
        warn(f"{what} at step {bad_step}: rolled back to step {self.step}, learning rate x{self.lr_scale:g}")

    # ------------------------------------------------------------------ loop
    def run(self, callback=None, callback_every: int = 0, stop_at: float | None = None) -> dict:
        """Train until ``train.steps`` or ``train.time_budget_s``. ``callback(trainer)`` runs every
        ``callback_every`` steps (and at the end), outside the timed training time. ``stop_at`` (a
        ``time.time()`` in seconds): stop at the first step that ends after it, with a checkpoint to
        resume and no ``summary.json`` (the run is not finished; the returned summary says
        ``finished: False``). A TrainingError of a new run before any checkpoint past step 0 removes
        what this call wrote (``RunFolder.discard``)."""
        try:
            return self._run(callback, callback_every, stop_at)
        except TrainingError as e:
            note = self.folder.discard() if self.world.is_main else None
            if note is None:
                raise
            raise TrainingError(f"{e}; {note}") from None
        finally:
            self.prefetch.drop()  # the draw for a step after the last: nothing waits for it

    def finished(self) -> bool:
        """Whether the run has trained its ``train.steps`` or ``train.time_budget_s``."""
        budget = self.tcfg.time_budget_s
        return self.step >= self.tcfg.steps or (budget is not None and self.elapsed >= budget)

    def _run(self, callback, callback_every: int, stop_at: float | None) -> dict:
        tcfg = self.tcfg
        steps, budget = tcfg.steps, tcfg.time_budget_s
        if self.step == 0 and self.folder.latest_checkpoint() is None:
            self.save()  # step-0 checkpoint: the rollback target before the first periodic one
        t_last, rays_acc, last = time.perf_counter(), 0, {}
        bar = progress_bar(steps, "train", "step", self.progress, initial=self.step)
        while not self.finished() and (stop_at is None or self.world.same_value(time.time()) < stop_at):
            t0 = time.perf_counter()
            scalars = self.train_step()
            if scalars.get("diverged"):
                self._rollback(scalars["total"])
                continue
            s, dt = self.step, time.perf_counter() - t0
            if self.device.type == "cuda" and (
                self._reads_model(s, callback_every)
                or s >= steps
                or (budget is not None and self.elapsed + dt >= budget)
            ):
                # only before what reads the model or ends the run: elsewhere the next step's host work
                # overlaps this step's queued device work (the next step's loss read waits for it anyway)
                torch.cuda.synchronize()
                dt = time.perf_counter() - t0
            self.elapsed = self.world.same_value(self.elapsed + dt)  # one budget for all ranks
            advance_to(bar, s)
            ending = self.finished()
            if s % tcfg.checkpoint_every == 0 or ending:
                bad = first_non_finite(self.model.state_dict())  # no checkpoint ever holds NaN / inf weights
                if bad is not None:
                    self._rollback(scalars["total"], f"weight {bad} not finite after the step")
                    continue
            rays_acc += scalars["rays"]
            last = self.last_scalars = scalars
            if s % tcfg.log_every == 0 or s == steps:
                now = time.perf_counter()
                rate = rays_acc / max(now - t_last, 1e-9)
                rec = {"step": s, "time_s": round(self.elapsed, 4), **scalars, "rays_per_s": rate}
                self._log(rec | self.model.scalars() | self.precision.scalars())
                of = f"/{budget:.0f}" if budget is not None else ""
                bar.set_postfix_str(
                    f"loss {scalars['total']:.5f}  event {scalars['event']:.5f}  "
                    f"{rate / 1e3:.1f}k rays/s  {self.elapsed:.0f}{of} s",
                    refresh=False,
                )
                t_last, rays_acc = now, 0
            if tcfg.val_every and s % tcfg.val_every == 0:
                self.validate()
            if s % tcfg.checkpoint_every == 0:
                self.save()
            if callback is not None and callback_every and s % callback_every == 0:
                callback(self)
        if callback is not None:
            callback(self)
        if last and self.step % tcfg.log_every != 0 and self.step != steps:
            # stopped by the time budget between log steps: log where it ended
            rate = rays_acc / max(time.perf_counter() - t_last, 1e-9)
            self._log({"step": self.step, "time_s": round(self.elapsed, 4), **last, "rays_per_s": rate})
        bar.close()
        final = self.save()
        self.folder.close_log()
        summary = self._summary(final, last)
        if not summary["finished"]:  # stopped by stop_at: no summary.json, so that --resume continues it
            return summary
        if self.world.is_main:
            self.folder.write_summary(summary)
            self.folder.plot_losses(self.progress)
        return summary

    def _reads_model(self, step: int, callback_every: int) -> bool:
        """Whether something after training step ``step`` reads the model or its weights (a log line, a
        validation, a checkpoint, the callback)."""
        t = self.tcfg
        return any(
            every and step % every == 0 for every in (t.log_every, t.val_every, t.checkpoint_every, callback_every)
        )

    def _log(self, record: dict) -> None:
        if self.world.is_main:  # one log.jsonl, rank 0's (every rank's scalars are the same)
            self.folder.log(record)

    def _summary(self, final: Path, last: dict) -> dict:
        summary = {
            "steps": self.step,
            "train_time_s": self.elapsed,
            "arch": self.tcfg.arch,
            "checkpoint": str(final),
            "rollbacks": self.rollbacks,
            "last": last,
            "device": str(self.device),
            "contrast_threshold": float(torch.exp(self.model.log_c.detach())),
            "setup_s": {k: round(v, 3) for k, v in self.setup_s.items()},
            "precision": self.precision.name,
            "finished": self.finished(),
        } | ({"amp_skipped_steps": self.precision.skipped} if self.precision.enabled else {})
        if self.model.pixel_log_c is not None:
            image = self.run_dir / "thresholds.png"
            summary["pixel_thresholds"] = self.world.on_main(
                report_learned_thresholds, self.model, image, self.true_thresholds
            )
        more = {"refractory": self.data.refractory, "initial_optical_depth": self.init_report}
        return summary | {k: v for k, v in more.items() if v is not None}

    def validate(self) -> list[Path]:
        """Render a few views (ground-truth views where present) into ``val/`` (rank 0's)."""
        if not self.world.is_main:
            return []
        return render_validation_views(
            self.model,
            self.scene,
            self.data.dirs_cam,
            self.tcfg.val_views,
            lambda k: self.folder.val_path(self.step, k),
        )


def _read_scalars(losses: dict[str, torch.Tensor]) -> dict[str, float]:
    """Every entry of ``losses`` (scalar tensors) as a float, the device's in one copy.

    A float() per entry would wait for the device once each, and a read after the backward would
    wait for the whole step; one copy of the forward's values, before the backward is queued, waits
    once. The objective's counts (``HOST_COUNTS``) were made on the host and are read there.
    """
    values = [k for k in losses if k not in HOST_COUNTS]
    read = []
    if values:
        with torch.no_grad():  # no graph: no detach of each value; float32 0-d values stack as they are
            parts = [losses[k] for k in values]
            parts = [v if v.dtype == torch.float32 and v.dim() == 0 else v.float().reshape(()) for v in parts]
            read = torch.stack(parts).tolist()
    return dict(zip(values, read)) | {k: float(losses[k]) for k in losses if k in HOST_COUNTS}
