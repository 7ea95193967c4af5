"""One scene trained by several processes (GPUs) at once, through ``torch.distributed``.

``torchrun --nproc_per_node N -m fastev train ...`` (or ``fastev train --gpus N ...``, which starts
torchrun itself) runs N copies of the trainer. Every step, each of them draws the same global batch
of N x ``train.sampling.rays_per_step`` pixels (the same seeds), renders its own contiguous block of
it (whole patches), and gathers every block's rendered values (colour, depth, opacity, distortion)
back into the global batch's order. The losses are then computed on the whole batch on every rank,
exactly as one process computes them (every term's means, per-window normalisations and batch
maxima included); autograd hands each rank the gradient of its own block's renders, and an
all-reduce sums the field's gradients (the loss's own parameters, log C and the per-pixel
thresholds, already hold the whole gradient on every rank and are averaged). So N processes take
the optimiser step one process with N times the rays would take, and every rank holds the same
weights and the same occupancy grid (updated from those weights with the same seeds; a grid
reopened along the step's rays is reopened along all of them on every rank).

Per-process settings: ``rays_per_step``, ``target_samples``, ``max_rays_per_step`` and
``max_samples_per_step`` (each rank trims its own block) count per rank; ``windows_per_step`` is
the step's total. The MLP's stratified and importance samples are drawn by each rank for its own
rays, so an MLP run agrees with a one-process run in distribution, not value by value.

Rank 0 alone writes the run folder (config, log, checkpoints, validation, summary); the others wait
for it at a barrier. A checkpoint holds nothing of the process count: it resumes on any number.
Backend: nccl on CUDA (rank r on GPU ``LOCAL_RANK``), gloo on the CPU.
"""

from __future__ import annotations

import os
import subprocess
import sys
from dataclasses import dataclass, field

import torch
import torch.distributed as dist

from ..errors import InputError
from ..sampling import PixelBatch

__all__ = [
    "World",
    "join_world",
    "leave_world",
    "launch",
    "check_gpu_count",
    "launched_world_size",
    "is_main_process",
]


def launched_world_size() -> int:
    """The process count of the torchrun launch this process belongs to.

    Returns:
        torchrun's ``WORLD_SIZE``; 1 for a process not started by torchrun.
    """
    return int(os.environ.get("WORLD_SIZE", "1"))


def is_main_process() -> bool:
    """Whether this process prints and writes: rank 0 of a launch, or a process on its own.

    Returns:
        True unless torchrun's ``RANK`` names another rank.
    """
    return int(os.environ.get("RANK", "0")) == 0


def _take(batch: PixelBatch, index: torch.Tensor) -> PixelBatch:  # index: [K] int64 rows to keep, in order
    """The pixels ``index`` of ``batch``."""
    return PixelBatch(
        batch.window[index],
        batch.y[index],
        batch.x[index],
        batch.target[index],
        batch.patch_size,
        None if batch.limited is None else batch.limited[index],
    )


class _GatherRows(torch.autograd.Function):
    """Every rank's rows, concatenated in rank order. Backward: this rank's rows of the gradient (every
    rank computes the same loss from the gathered rows, so no communication is needed)."""

    @staticmethod
    def forward(ctx, local: torch.Tensor, sizes: list[int], rank: int) -> torch.Tensor:  # local: [sizes[rank], ...]
        ctx.start, ctx.size = sum(sizes[:rank]), sizes[rank]
        padded = local.new_zeros((max(sizes), *local.shape[1:]))  # all_gather needs equal sizes
        padded[: len(local)] = local
        parts = [torch.empty_like(padded) for _ in sizes]
        dist.all_gather(parts, padded)
        return torch.cat([p[:n] for p, n in zip(parts, sizes)])

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        return grad[ctx.start : ctx.start + ctx.size], None, None


@dataclass
class World:
    """This process's place in a launch: ``rank`` of ``size`` processes; ``device`` carries the
    collectives' tensors. With ``size`` 1 every method is a no-op (or calls straight through)."""

    rank: int = 0
    size: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    _drawn: PixelBatch | None = None  # the step's global batch, between shard() and gather()

    @property
    def distributed(self) -> bool:
        return self.size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    # ------------------------------------------------------------------ the step's rays
    def _blocks(self, n_rows: int, quantum: int) -> list[int]:
        """Row bounds [size + 1] of the ranks' contiguous blocks, in whole quanta (patches)."""
        q = n_rows // quantum
        return [(k * q // self.size) * quantum for k in range(self.size)] + [n_rows]

    def shard(
        self,
        batch: PixelBatch,
        jitter: torch.Tensor,  # [2R] the global batch's jitter: its start rays', then its end rays'
    ) -> tuple[PixelBatch, torch.Tensor]:
        """This rank's block of the step's global batch (whole patches) and its rays' jitter. The
        global batch is kept for :meth:`gather`; the torch generator of ranks > 0 is reseeded, so
        that what the renderer draws for its own rays (the MLP's samples) differs between ranks.

        Args:
            batch: the step's global batch of R pixels, drawn alike on every rank.
            jitter: [2R] its rays' jitter in [0, 1).

        Returns:
            (this rank's pixels, their [2 R_rank] jitter: start rays', then end rays').
        """
        if not self.distributed:
            return batch, jitter
        R = len(batch)
        bounds = self._blocks(R, max(1, batch.patch_size**2))
        a, b = bounds[self.rank], bounds[self.rank + 1]
        self._drawn = batch
        if self.rank:
            torch.manual_seed((torch.initial_seed() * 1009 + self.rank) % 2**63)
        return _take(batch, torch.arange(a, b)), torch.cat([jitter[a:b], jitter[R + a : R + b]])

    def gather(self, local: PixelBatch, out: dict[str, torch.Tensor]) -> tuple[PixelBatch, dict[str, torch.Tensor]]:
        """The global batch and the renderer's outputs for it, from this rank's ``local`` pixels (its
        block from :meth:`shard`, possibly trimmed to its leading pixels) and their renders ``out``:
        per-ray tensors [2R_local, ...] (start rays, then end rays), [R_local] (``distortion``, the end
        rays') or a scalar (``n_samples``, summed over the ranks). Differentiable.

        Args:
            local: the pixels this rank rendered.
            out: the renderer's outputs for them.

        Returns:
            (the global batch's pixels that every rank rendered, in its order; their outputs, keyed as ``out``).
        """
        if not self.distributed:
            return local, out
        sizes_t = torch.zeros(self.size, dtype=torch.int64, device=self.device)
        sizes_t[self.rank] = len(local)
        dist.all_reduce(sizes_t)
        sizes = [int(n) for n in sizes_t.cpu()]
        bounds = self._blocks(len(self._drawn), max(1, self._drawn.patch_size**2))
        index = torch.cat([torch.arange(bounds[k], bounds[k] + sizes[k]) for k in range(self.size)])
        rows, R = _take(self._drawn, index), len(local)
        gathered = {}
        for key, v in out.items():
            if v.dim() == 0:
                total = v.to(self.device, torch.float64 if v.is_floating_point() else torch.int64).clone()
                dist.all_reduce(total)
                gathered[key] = total.to(v.device, v.dtype)
                continue
            if torch.is_grad_enabled() and v.is_floating_point() and not v.requires_grad:
                v = v.detach().requires_grad_()  # a block that marched no sample: the loss still backpropagates
            if v.shape[0] == 2 * R:
                halves = (v[:R], v[R:])
            elif v.shape[0] == R:
                halves = (v,)
            else:
                raise ValueError(f"renderer output {key!r} of {v.shape[0]} rows for {R} pixels")
            gathered[key] = torch.cat([_GatherRows.apply(h, sizes, self.rank) for h in halves])
        self._drawn = None
        return rows, gathered

    # ------------------------------------------------------------------ gradients and state
    def reduce_gradients(self, model: torch.nn.Module) -> None:
        """After the backward pass: sum the gradients of ``model.renderer`` (each rank's are its own
        block's share of the loss) and average the rest (the loss's own parameters, whose whole
        gradient every rank computed). A parameter no rank has a gradient for keeps none.

        Args:
            model: the trainer's Model (``renderer`` and the loss's own parameters).
        """
        if not self.distributed:
            return
        own = {id(p) for p in model.renderer.parameters()}
        params = [p for p in model.parameters() if p.requires_grad]
        has = torch.tensor([p.grad is not None for p in params], dtype=torch.int64, device=self.device)
        dist.all_reduce(has)
        for p, n in zip(params, has.tolist()):
            if n == 0:
                continue
            if p.grad is None:
                p.grad = torch.zeros_like(p)
            dist.all_reduce(p.grad)
            if id(p) not in own:
                p.grad.div_(self.size)

    def broadcast_model(self, model: torch.nn.Module) -> None:
        """Rank 0's weights and buffers (the occupancy grid among them) on every rank.

        Args:
            model: the module whose state dict is copied in place.
        """
        if not self.distributed:
            return
        with torch.no_grad():
            for t in model.state_dict().values():
                dist.broadcast(t, 0)

    def same_value(self, x: float) -> float:
        """Rank 0's ``x`` on every rank (a decision such as the time budget's must agree).

        Args:
            x: this rank's value.

        Returns:
            rank 0's value.
        """
        if not self.distributed:
            return x
        t = torch.tensor([x], dtype=torch.float64, device=self.device)
        dist.broadcast(t, 0)
        return float(t)

    # ------------------------------------------------------------------ the run folder
    def on_main(self, fn, *args, **kwargs):
        """``fn(*args, **kwargs)`` on rank 0 only, once every rank got here (so that no rank still
        checks the run folder rank 0 writes into); its result on every rank.

        Args:
            fn, args, kwargs: what to call (its result must pickle).

        Returns:
            rank 0's result.
        """
        if not self.distributed:
            return fn(*args, **kwargs)
        dist.barrier()
        box = [fn(*args, **kwargs) if self.is_main else None]
        dist.broadcast_object_list(box, 0)
        return box[0]

    def main_first(self, fn, *args, **kwargs):
        """``fn`` on rank 0, then on the others (a cache that rank 0 fills, the others read).

        Args:
            fn, args, kwargs: what to call.

        Returns:
            this rank's result.
        """
        if not self.distributed:
            return fn(*args, **kwargs)
        result = fn(*args, **kwargs) if self.is_main else None
        dist.barrier()
        return fn(*args, **kwargs) if not self.is_main else result


def join_world(device: torch.device) -> World:
    """This process's World: a process on its own, or (under torchrun: ``WORLD_SIZE`` > 1) a member of
    the launch's process group, which is started here on first use (nccl with each rank on GPU
    ``LOCAL_RANK``, gloo on the CPU).

    Args:
        device: the training device (``train.device`` resolved): cuda selects nccl, cpu gloo.

    Returns:
        this process's rank, the process count and the device the collectives use.
    """
    size = launched_world_size() if not dist.is_initialized() else dist.get_world_size()
    if size <= 1:
        return World(0, 1, device)
    if device.type == "cuda":
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if local >= torch.cuda.device_count():
            raise InputError(
                "torchrun",
                "--nproc_per_node",
                f"at most one process per visible GPU ({torch.cuda.device_count()})",
                f"a process with LOCAL_RANK {local}",
            )
        torch.cuda.set_device(local)
        comm = torch.device("cuda", local)
    else:
        comm = torch.device("cpu")
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return World(dist.get_rank(), dist.get_world_size(), comm)


def check_gpu_count(n_processes: int, device: torch.device) -> None:
    """Refuse, before any worker starts, more CUDA processes than this machine has GPUs.

    Args:
        n_processes: the processes asked for (``--gpus``).
        device: the training device; on the CPU any count runs.
    """
    if device.type == "cuda" and n_processes > torch.cuda.device_count():
        raise InputError(
            "command line", "--gpus", f"at most the {torch.cuda.device_count()} visible GPU(s)", str(n_processes)
        )


def leave_world() -> None:
    """End this process's part in the process group (no-op when there is none)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def launch(n_processes: int, argv: list[str]) -> int:
    """Run ``python -m fastev *argv`` as ``n_processes`` torchrun workers on this machine (a free
    port of its own).

    Args:
        n_processes: workers to start (one per GPU).
        argv: the fastev command line after ``fastev`` (``train SCENE --out RUN --gpus N ...``).

    Returns:
        torchrun's exit status (non-zero when a worker failed).
    """
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        f"--nproc_per_node={n_processes}",
        "-m",
        "fastev",
        *argv,
    ]
    return subprocess.run(cmd, check=False).returncode
