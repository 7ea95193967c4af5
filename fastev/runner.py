"""Execute a list of run specs: one after the other in this process, or as tasks on a Ray cluster.

A :class:`RunSpec` is one unit of work (a manifest entry's pipeline, one benchmark run): a function
importable on every node, its keyword arguments, and the run folder it writes (on a filesystem that
every node shares). :func:`run_serial` calls them in order here (an exception propagates at once);
:func:`run_ray` submits them all as Ray tasks, one GPU each by default (none on a cluster without
GPUs), and returns once every task has finished or failed. Ray re-runs a task whose worker died
(``max_retries``); the spec's function is responsible for picking up what the dead attempt left in
its run folder. While tasks run, a board prints one line per running task (read from its
``progress.json``) and the counts done / running / failed / queued.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from .errors import InputError, MissingDependencyError
from .progress import progress_line, read_progress

__all__ = ["RunSpec", "Outcome", "RayOptions", "run_serial", "run_ray", "ray_session", "gpus_per_task", "import_ray"]


@dataclass(frozen=True)
class RunSpec:
    """``fn(**kwargs)`` writing into ``run_dir``; ``name`` labels it in progress lines and errors."""

    name: str
    run_dir: str
    fn: Callable[..., dict]
    kwargs: dict = field(default_factory=dict)


@dataclass
class Outcome:
    """How a spec ended: ``status`` "done" with its ``result``, or "failed" with ``error`` (the
    exception the function raised, or Ray's error when its worker died more than max_retries times)."""

    spec: RunSpec
    status: str
    result: dict | None = None
    error: BaseException | None = None

    def error_text(self) -> str:
        """The error in one line (its last line, where Ray adds the remote traceback)."""
        if self.error is None:
            return ""
        lines = [ln for ln in str(self.error).strip().splitlines() if ln.strip()]
        return f"{type(self.error).__name__}: {lines[-1].strip() if lines else ''}"


@dataclass(frozen=True)
class RayOptions:
    """Where and how :func:`run_ray` runs tasks.

    address: None starts a local Ray instance (this machine's CPUs and GPUs); "auto" joins the
      cluster this machine is a node of; "HOST:PORT" a cluster's head (from a node of it);
      "ray://HOST:PORT" a head's Ray Client server (from any machine). Ignored when Ray is already
      initialised in this process.
    gpus_per_task: GPUs each task holds (a fraction < 1 shares one); None: 1 where the cluster has
      GPUs, else 0 (the task runs on CPUs).
    cpus_per_task: CPU cores each task holds.
    max_retries: how many times Ray re-runs a task whose worker process or node died.
    poll_s: seconds between progress updates.
    """

    address: str | None = None
    gpus_per_task: float | None = None
    cpus_per_task: float = 1.0
    max_retries: int = 3
    poll_s: float = 1.0


def import_ray():
    """The ``ray`` module, or a MissingDependencyError naming the extra that installs it."""
    try:
        import ray
    except ImportError:
        raise MissingDependencyError(
            "running on a Ray cluster needs ray: pip install 'fastev[cluster]' (on every node of the cluster)"
        ) from None
    return ray


@contextlib.contextmanager
def ray_session(options: RayOptions | None):
    """Ray initialised for the block (``options.address``), and shut down after it where it was not
    initialised before; nothing for ``options`` None."""
    if options is None:
        yield None
        return
    ray = import_ray()
    started = not ray.is_initialized()
    if started:  # "local": a new instance even where a cluster runs on this machine (--address auto joins it)
        ray.init(address=options.address or "local", log_to_driver=True)
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def run_serial(specs: Iterable[RunSpec], on_done: Callable[[Outcome], None] | None = None) -> list[Outcome]:
    """Run the specs one after the other in this process; an exception propagates at once."""
    outcomes = []
    for spec in specs:
        o = Outcome(spec, "done", spec.fn(**spec.kwargs))
        if on_done is not None:
            on_done(o)
        outcomes.append(o)
    return outcomes


def _call(fn: Callable[..., dict], kwargs: dict, cpu_only: bool, cpus: float) -> dict:
    """The body of every Ray task. ``cpu_only``: the task holds no GPU, so it sees none (whether Ray
    hides a node's GPUs from such a task has changed between Ray versions). Taichi's CPU thread pool
    gets the task's ``cpus`` (Ray sets OMP_NUM_THREADS, which torch follows, but Taichi would take
    every core of the node)."""
    if cpu_only:
        os.environ["CUDA_VISIBLE_DEVICES"] = ""
    os.environ.setdefault("TI_CPU_MAX_NUM_THREADS", str(max(1, math.ceil(cpus))))
    return fn(**kwargs)


def gpus_per_task(ray, wanted: float | None) -> float:
    """The GPUs each task asks for, checked against the cluster (a request no node can meet would
    wait for ever)."""
    per_node = [float(n.get("Resources", {}).get("GPU", 0)) for n in ray.nodes() if n.get("Alive")]
    most = max(per_node, default=0.0)
    if wanted is None:
        return 1.0 if most >= 1 else 0.0
    if wanted < 0 or (wanted > 1 and not float(wanted).is_integer()):
        raise InputError(
            "command line",
            "--gpus-per-task",
            "0, a fraction below 1 (tasks share a GPU) or a whole number of GPUs",
            f"{wanted:g}",
        )
    if wanted > most:
        raise InputError(
            "command line",
            "--gpus-per-task",
            f"at most the {most:g} GPU(s) of the cluster's largest node (0 runs the tasks on CPUs)",
            f"{wanted:g}",
        )
    return float(wanted)


def run_ray(
    specs: list[RunSpec],
    options: RayOptions = RayOptions(),
    on_done: Callable[[Outcome], None] | None = None,
    show_progress: bool = True,
    stream=None,
) -> list[Outcome]:
    """Run every spec as a Ray task and wait for all; the outcomes in the specs' order.

    A task that raises is "failed" (not retried: the error is the input's or the run's); one whose
    worker dies is re-run by Ray up to ``options.max_retries`` times. ``on_done`` is called here, in
    the driver, as each task ends. With ``show_progress``, progress lines go to ``stream`` (default
    stderr). Ray started here (no ``ray.init`` before) is shut down at the end."""
    with ray_session(options) as ray:
        gpus = gpus_per_task(ray, options.gpus_per_task)
        remote = ray.remote(_call)
        resources = {
            "num_gpus": gpus,
            "num_cpus": options.cpus_per_task,
            "max_retries": options.max_retries,
            "retry_exceptions": False,
        }
        # a task counts as running once its progress file changes (no clocks compared across nodes)
        before = {s.name: (read_progress(s.run_dir) or {}).get("updated") for s in specs}
        refs = {
            remote.options(name=s.name, **resources).remote(s.fn, s.kwargs, gpus == 0, options.cpus_per_task): i
            for i, s in enumerate(specs)
        }
        outcomes: list[Outcome | None] = [None] * len(specs)
        board = Board(len(specs), sys.stderr if stream is None else stream) if show_progress else None
        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=len(pending), timeout=options.poll_s)
                for ref in ready:
                    i = refs[ref]
                    try:
                        o = Outcome(specs[i], "done", ray.get(ref))
                    except Exception as e:  # the task's own exception (its cause), or Ray's on lost workers
                        o = Outcome(specs[i], "failed", error=getattr(e, "cause", None) or e)
                    outcomes[i] = o
                    if on_done is not None:
                        on_done(o)
                if board is not None:
                    board.show(specs, outcomes, before)
        except BaseException:
            for ref in pending:  # Ctrl-C: the tasks still queued or running stop too
                ray.cancel(ref, force=True)
            raise
        finally:
            if board is not None:
                board.close()
        return outcomes  # type: ignore[return-value]


class Board:
    """The live progress of a set of tasks: one line per running task and the counts, redrawn in place
    on a terminal (tqdm bars when tqdm is installed), else printed when they change (at most every
    ``quiet_s`` seconds for the step lines)."""

    def __init__(self, total: int, stream, quiet_s: float = 30.0):
        self.total, self.stream, self.quiet_s = total, stream, quiet_s
        self.tty = hasattr(stream, "isatty") and stream.isatty()
        self.drawn, self.last_counts, self.last_print = 0, None, float("-inf")
        try:
            from tqdm import tqdm
        except ImportError:
            tqdm = None
        self.tqdm = tqdm
        self.bars: dict[str, object] = {}
        # the bars' own rates and times would be of the redraws: the counts and the tasks' ETAs instead
        self.overall = (
            tqdm(total=total, desc="batch", file=stream, position=0, dynamic_ncols=True, bar_format="{bar:20} {desc}")
            if tqdm
            else None
        )

    def show(self, specs: list[RunSpec], outcomes: list[Outcome | None], before: dict[str, float | None]) -> None:
        """Redraw: ``outcomes`` (None: not ended) of ``specs``; ``before``: each progress file's time
        stamp when the tasks were submitted."""
        running, queued = [], 0
        for spec, o in zip(specs, outcomes):
            if o is not None:
                continue
            doc = read_progress(spec.run_dir)
            if doc is not None and doc.get("updated") != before.get(spec.name) and doc.get("stage") != "done":
                running.append((spec.name, doc))
            else:
                queued += 1
        done = sum(o is not None and o.status == "done" for o in outcomes)
        failed = sum(o is not None and o.status == "failed" for o in outcomes)
        counts = f"{done} done / {len(running)} running / {failed} failed / {queued} queued (of {self.total})"
        if self.overall is not None:
            self._show_tqdm(running, done + failed, counts)
            return
        lines = [f"  {progress_line(name, doc)}" for name, doc in running] + [f"batch: {counts}"]
        now = time.monotonic()
        if self.tty:
            up = f"\x1b[{self.drawn}F" if self.drawn else ""
            self.stream.write(up + "".join(f"\x1b[2K{ln}\n" for ln in lines) + "\x1b[J")
            self.drawn = len(lines)
        elif counts != self.last_counts or now - self.last_print >= self.quiet_s:
            self.stream.write("\n".join(lines) + "\n")
            self.last_print = now
        self.last_counts = counts
        self.stream.flush()

    def _show_tqdm(self, running: list[tuple[str, dict]], finished: int, counts: str) -> None:
        self.overall.n = finished
        self.overall.set_description_str(f"batch: {counts}", refresh=False)
        self.overall.refresh()
        names = {name for name, _ in running}
        for name in [n for n in self.bars if n not in names]:
            self.bars.pop(name).close()
        for name, doc in running:
            bar = self.bars.get(name)
            if bar is None:
                bar = self.bars[name] = self.tqdm(
                    total=doc.get("steps") or 1,
                    desc=name,
                    file=self.stream,
                    position=len(self.bars) + 1,
                    leave=False,
                    dynamic_ncols=True,
                    bar_format="{bar:20} {desc}",
                )
            bar.total = doc.get("steps") or bar.total
            bar.n = bar.total if doc.get("stage") in ("eval", "render") else doc.get("step") or 0
            bar.set_description_str(progress_line(name, doc), refresh=False)
            bar.refresh()

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()
        if self.overall is not None:
            self.overall.close()
        elif self.tty and self.drawn:
            self.stream.flush()
