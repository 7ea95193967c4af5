#!/usr/bin/env python3
"""Milliseconds per training step, whole and phase by phase, on this machine.

    python tools/profile_step.py SCENE [--preset demo --preset demo_cpu] [--warmup 60] [--steps 40]
                                 [--repeats 3] [--atomic-hash-backward] [--torch-profile N] [--count]
                                 [--ops] [--host-phases] [--cprofile N] [--json OUT] [KEY=VALUE ...]

Builds the trainer of ``fastev train`` for SCENE (presets and overrides as there; the run folder is a
temporary one), trains ``--warmup`` steps (compilation, the occupancy grid's first updates), then
``--repeats`` pairs of blocks of ``--steps`` steps: one timed whole (ms per step: the block's wall
time over its steps), then one phase by phase (``fastev.timing``: marching, field, compositing,
losses, backward, ...; on CUDA its per-phase synchronisation makes it a little slower than the
whole-step figure), so both sample the same stretch of training (a step grows dearer as the field
fills in). Prints the median of the whole blocks' ms per step, every block's figure, and the phases'
mean over their blocks.

``--torch-profile N`` then runs N more steps under torch's profiler and prints its table of the
operators with the most time (kernels' autograd functions such as ``_HashEncodeBackward`` among them);
on CUDA also the device's busy time per step against the wall time, and the kernels with the most device time.

``--count`` then runs ``--steps`` more steps counting, per step and phase by phase, the ops' kernel
launches and the torch calls that make the host wait for the device (``fastev_kernels.testing``:
values read on the host, copies to the host or to the device, shapes that depend on values), the
whole step's too ("step", which includes what runs outside the phases). Counted on any device, so a CPU
run counts what the GPU's run of the same code pays, and more: the sampler draws on the host on a GPU too,
so reads of its tensors wait for nothing.

``--ops`` then runs ``--steps`` more steps counting the torch operators (aten ops, views among them) a step
dispatches, phase by phase: on a GPU nearly every op but a view launches a kernel (a Python scalar in an op
such as ``torch.where`` is one too: a fill), each a few microseconds of host time. A phase's "ops" are those
that run while it is open; its "backward ops" those that autograd's backward runs for the graph nodes the
phase made (the "backward" phase's own ops are the rest of it: the seed gradient, the gradients'
accumulation). The kernels' own launches (Taichi, Warp) are ``--count``'s. The sampler's draws on its worker thread
(``train.sampling.prefetch``) are not counted: they run beside the step's ops, not among them.

``--host-phases`` adds a third block to every pair, timed by phase without the synchronisations: each phase's
host time (the host's waits where the step itself waits, at its reads of the device, included), so against the
synchronised table it says which phases wait on the device and which on the host's own work; "(no phase)" is
the whole block's time less the phases'.

``--cprofile N`` then runs N more steps under Python's cProfile and prints the functions with the most time of
their own (Python's share of a step's host time: where a fused op or a cached value pays).

``--atomic-hash-backward`` makes the hash encoding's CPU backward take the atomic kernel that the GPU
runs instead of its one-task-per-level kernel (``fastev_kernels.testing.hash_cpu_backward("atomic")``),
to compare the two on one machine with the same inputs.
"""

from __future__ import annotations

import argparse
import bisect
import collections
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def profile(
    scene: Path,
    presets: list[str],
    overrides: list[str],
    warmup: int,
    steps: int,
    repeats: int,
    torch_profile: int = 0,
    count: bool = False,
    ops: bool = False,
    host_phases: bool = False,
    cprofile: int = 0,
) -> dict:
    """Train ``warmup`` steps, then ``repeats`` pairs of ``steps``-step blocks (whole, by phase).
    Returns ms per step of each whole block, their median, and the phases' mean ms per step."""
    from fastev.config import load_config
    from fastev.train.trainer import Trainer

    blocks = (2 + host_phases) * repeats + count + ops  # blocks of ``steps`` steps after the warm-up
    cfg = load_config(
        presets,
        [
            *overrides,
            "train.val_every=0",
            "train.time_budget_s=null",
            f"train.steps={warmup + blocks * steps + torch_profile + cprofile + 1}",
        ],
    )
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(scene, cfg, Path(tmp) / "run", progress=False)
        for _ in range(warmup):
            trainer.train_step()
        blocks, totals, host = [], {}, {}
        for _ in range(repeats):  # a whole-step block, then a block by phase: both over the same steps' range
            t0 = time.perf_counter()
            for _ in range(steps):
                trainer.train_step()
            blocks.append(1e3 * (time.perf_counter() - t0) / steps)
            _phase_block(trainer, steps, totals, synchronised=True)
            if host_phases:
                _phase_block(trainer, steps, host, synchronised=False)
        phases = {k: v / (steps * repeats) for k, v in totals.items() if k != "block"}
        host_ms = None
        if host_phases:
            host_ms = {k: v / (steps * repeats) for k, v in host.items() if k != "block"}
            host_ms["(no phase)"] = host["block"] / (steps * repeats) - sum(host_ms.values())
        device = str(trainer.device)
        counts = count_step(trainer, steps) if count else None
        op_counts = count_ops(trainer, steps) if ops else None
        python_table = _cprofile(trainer, cprofile) if cprofile else None
        table = None
        if torch_profile:
            from torch.autograd import DeviceType
            from torch.profiler import ProfilerActivity
            from torch.profiler import profile as torch_profiler

            activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if trainer.device.type == "cuda" else [])
            with torch_profiler(activities=activities) as prof:
                t0 = time.perf_counter()
                for _ in range(torch_profile):
                    trainer.train_step()
                wall = time.perf_counter() - t0
            averages = prof.key_averages()
            table = averages.table(sort_by="self_cpu_time_total", row_limit=15)
            if trainer.device.type == "cuda":
                # the device's busy time: its kernels run one after another on one stream, so their sum
                # against the wall time says whether the step waits on the device or on the host's launches
                kernels = [e for e in averages if e.device_type == DeviceType.CUDA]  # not the host ops that launch them
                busy_ms = sum(e.self_device_time_total for e in kernels) / 1e3 / torch_profile
                table += (
                    f"\ndevice busy {busy_ms:.2f} ms per step of {1e3 * wall / torch_profile:.2f} ms wall (profiled)\n"
                    + averages.table(sort_by="self_device_time_total", row_limit=15)
                )
    return {
        "device": device,
        "ms_per_step_blocks": blocks,
        "ms_per_step_median": statistics.median(blocks),
        "phases_ms": dict(sorted(phases.items(), key=lambda kv: -kv[1])),
        "host_phases_ms": None if host_ms is None else dict(sorted(host_ms.items(), key=lambda kv: -kv[1])),
        "cprofile": python_table,
        "torch_profile": table,
        "counts_per_step": counts,
        "ops_per_step": op_counts,
    }


def _phase_block(trainer, steps: int, totals: dict[str, float], synchronised: bool) -> None:
    """Train ``steps`` steps timed by phase (``fastev.timing.PHASES``), adding each phase's ms into ``totals``
    and the block's whole ms under "block"; ``synchronised``: a CUDA synchronisation around every phase."""
    from fastev.timing import PHASES

    PHASES.enable(cuda=synchronised and trainer.device.type == "cuda")
    try:
        t0 = time.perf_counter()
        for _ in range(steps):
            trainer.train_step()
        if trainer.device.type == "cuda":
            import torch

            torch.cuda.synchronize()
        totals["block"] = totals.get("block", 0.0) + 1e3 * (time.perf_counter() - t0)
        for name, ms in PHASES.report().items():
            totals[name] = totals.get(name, 0.0) + ms
    finally:
        PHASES.disable()


def _cprofile(trainer, steps: int, rows: int = 25) -> str:
    """cProfile's table of the ``rows`` functions with the most time of their own over ``steps`` steps."""
    import cProfile
    import io
    import pstats

    prof = cProfile.Profile()
    prof.enable()
    for _ in range(steps):
        trainer.train_step()
    if trainer.device.type == "cuda":
        import torch

        torch.cuda.synchronize()
    prof.disable()
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(rows)
    return f"cProfile over {steps} steps (seconds, the steps together):\n" + out.getvalue()


def count_step(trainer, steps: int) -> dict[str, dict[str, float]]:
    """Per phase and for the whole step ("step"), kernel launches and host syncs (by kind) per step,
    over ``steps`` steps."""
    from fastev.timing import PHASES
    from fastev_kernels import testing

    whole_launches, whole_syncs = collections.Counter(), collections.Counter()
    PHASES.enable(cuda=trainer.device.type == "cuda", count=True)
    try:
        for _ in range(steps):
            with testing.count_launches() as launches, testing.count_host_syncs() as syncs:
                trainer.train_step()
            whole_launches.update(launches)
            whole_syncs.update(syncs)
        per_phase = {**PHASES.counts(), "step": {"launches": whole_launches, "syncs": whole_syncs}}
    finally:
        PHASES.disable()
    return {
        name: {"launches": sum(c["launches"].values()) / steps}
        | {kind: c["syncs"][kind] / steps for kind in testing.SYNC_KINDS}
        | {"syncs": sum(c["syncs"].values()) / steps}
        for name, c in per_phase.items()
    }


class _OpCounter:
    """Counts the aten ops dispatched in its ``with`` block by phase (``fastev.timing.PHASES.watch``), those that
    autograd's backward runs charged to the phase whose forward made their graph node.

    A node's phase is found from its sequence number (autograd numbers the nodes a thread makes in order): on
    every change of phase a probe node is made and its number noted, so a node belongs to the phase that was
    open when the last probe before it was made."""

    def __init__(self) -> None:
        import torch

        self.ops: collections.Counter = collections.Counter()  # by phase, ops run while it is open
        self.backward: collections.Counter = collections.Counter()  # by phase, ops of its nodes' backward
        self.views: collections.Counter = collections.Counter()  # by phase, views among both (no kernel)
        self._phase: str | None = None
        self._probe_leaf = torch.zeros(1, requires_grad=True)
        self._marks: list[int] = []  # sequence numbers of the probes, increasing
        self._mark_phases: list[str | None] = []  # the phase open from each probe on
        self._probing = False

    def on_phase(self, name: str | None) -> None:
        """PHASES' callback: ``name`` runs from now on; a probe node marks where in autograd's numbering."""
        import torch

        self._probing = True  # the probe's own ops are not the step's
        try:
            with torch.enable_grad():
                seq = self._probe_leaf.view(1).grad_fn._sequence_nr()
        finally:
            self._probing = False
        self._phase = name
        self._marks.append(seq)
        self._mark_phases.append(name)

    def phase_of(self, seq: int) -> str | None:
        """The phase that was open when autograd made the node numbered ``seq``."""
        i = bisect.bisect_left(self._marks, seq) - 1
        return self._mark_phases[i] if i >= 0 else None

    def __enter__(self):
        from torch.utils._python_dispatch import TorchDispatchMode

        counter = self

        class Mode(TorchDispatchMode):
            def __torch_dispatch__(self, func, types, args=(), kwargs=None):
                if not counter._probing:
                    counter.count(func)
                return func(*args, **(kwargs or {}))

        self._mode = Mode()
        self._mode.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self._mode.__exit__(*exc)

    def count(self, func) -> None:
        """Charge one dispatched op ``func`` to its phase."""
        import torch

        node = torch._C._current_autograd_node()
        # AccumulateGrad nodes carry no number of their own (the largest one): the open phase's
        if node is None or node._sequence_nr() >= 2**63:
            name = self._phase or "(no phase)"
            self.ops[name] += 1
        else:
            name = self.phase_of(node._sequence_nr()) or "(no phase)"
            self.backward[name] += 1
        if func.is_view:
            self.views[name] += 1


def count_ops(trainer, steps: int) -> dict[str, dict[str, float]]:
    """Per phase and for the whole step ("step"), the aten ops of a step over ``steps`` steps (mean):
    "ops" run while the phase is open, "backward ops" of the phase's graph nodes, "views" among both
    (they launch no kernel)."""
    from fastev.timing import PHASES

    counter = _OpCounter()
    PHASES.enable(cuda=trainer.device.type == "cuda")
    try:
        with PHASES.watch(counter.on_phase), counter:
            for _ in range(steps):
                trainer.train_step()
    finally:
        PHASES.disable()
    names = sorted(set(counter.ops) | set(counter.backward))
    kinds = {"ops": counter.ops, "backward ops": counter.backward, "views": counter.views}
    per = {n: {kind: c[n] / steps for kind, c in kinds.items()} for n in names}
    per["step"] = {k: sum(c[k] for c in per.values()) for k in ("ops", "backward ops", "views")}
    return per


def ops_table(counts: dict[str, dict[str, float]]) -> str:
    """A Markdown table of ``count_ops``' figures, the whole step last."""
    rows = ["| phase | ops | backward ops | all | views among all |", "|---|---|---|---|---|"]
    for name in [n for n in sorted(counts) if n != "step"] + ["step"]:
        c = counts[name]
        both = c["ops"] + c["backward ops"]
        rows.append(f"| {name} | {c['ops']:.1f} | {c['backward ops']:.1f} | {both:.1f} | {c['views']:.1f} |")
    return "aten ops per step, over the counted steps:\n" + "\n".join(rows)


def count_table(counts: dict[str, dict[str, float]]) -> str:
    """A Markdown table of ``count_step``'s figures, the whole step last."""
    from fastev_kernels import testing

    rows = ["| phase | launches | host syncs | " + " | ".join(testing.SYNC_KINDS) + " |", "|---|" + "---|" * 6]
    for name in [n for n in sorted(counts) if n != "step"] + ["step"]:
        c = counts[name]
        cells = [f"{c['launches']:.1f}", f"{c['syncs']:.1f}", *(f"{c[k]:.1f}" for k in testing.SYNC_KINDS)]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return "per step, over the counted steps:\n" + "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scene", type=Path)
    ap.add_argument("overrides", nargs="*", metavar="KEY=VALUE")
    ap.add_argument("--preset", action="append", default=[])
    ap.add_argument("--warmup", type=int, default=60)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--atomic-hash-backward", action="store_true")
    ap.add_argument("--torch-profile", type=int, default=0, metavar="N")
    ap.add_argument("--count", action="store_true", help="count launches and host syncs per step and phase")
    ap.add_argument("--ops", action="store_true", help="count the aten ops per step and phase")
    ap.add_argument("--host-phases", action="store_true", help="also time the phases without synchronising")
    ap.add_argument("--cprofile", type=int, default=0, metavar="N", help="N more steps under cProfile")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)
    for name in ("warmup", "steps", "repeats", "torch_profile", "cprofile"):
        least = 1 if name in ("steps", "repeats") else 0
        if getattr(args, name) < least:
            ap.error(f"--{name.replace('_', '-')}: expected >= {least}, got {getattr(args, name)}")
    from fastev_kernels import testing

    with testing.hash_cpu_backward("atomic" if args.atomic_hash_backward else "by_level"):
        result = profile(
            args.scene,
            args.preset,
            args.overrides,
            args.warmup,
            args.steps,
            args.repeats,
            args.torch_profile,
            args.count,
            args.ops,
            args.host_phases,
            args.cprofile,
        )
    result.update(
        scene=str(args.scene),
        presets=args.preset,
        overrides=args.overrides,
        hash_backward="atomic" if args.atomic_hash_backward else "default",
    )
    print(
        f"{result['device']}: {result['ms_per_step_median']:.1f} ms per step (median of "
        + ", ".join(f"{b:.1f}" for b in result["ms_per_step_blocks"])
        + f"; {args.steps} steps a block)"
    )
    for name, ms in result["phases_ms"].items():
        print(f"  {name:28s} {ms:8.1f} ms")
    if result["host_phases_ms"]:
        print("host time by phase, not synchronised:")
        for name, ms in result["host_phases_ms"].items():
            print(f"  {name:28s} {ms:8.1f} ms")
    if result["cprofile"]:
        print(result["cprofile"])
    if result["counts_per_step"]:
        print(count_table(result["counts_per_step"]))
    if result["ops_per_step"]:
        print(ops_table(result["ops_per_step"]))
    if result["torch_profile"]:
        print(f"torch profiler, {args.torch_profile} steps:\n" + result["torch_profile"])
    if args.json:
        from fastev.io_utils import write_json

        write_json(args.json, result)  # atomic, strict JSON
    return 0


if __name__ == "__main__":
    sys.exit(main())
