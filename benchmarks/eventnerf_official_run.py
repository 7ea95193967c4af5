"""Running EventNeRF's released code unmodified: its training for a budget, its renders of checkpoints.

Used by benchmarks/eventnerf_official.py. What is read from EventNeRF's code (ddp_train_nerf.py,
ddp_test_nerf.py):

* Each training step logs ``<expname> step: <n> ... iter_time: <s>`` (every step with ``i_print = 1``),
  where ``iter_time`` runs from the step's start to ``scaler.update()``: it leaves out the step's
  logging, the view renders of its ``i_img`` steps and its checkpoints. The training clock here is
  the sum of those times, as ``fastev bench`` counts only its steps.
* ``model_<step:06d>.pth`` is written every ``i_weights`` steps (after step 0) into basedir/expname;
  torch.save's zip format lets a file cut short by the stop be told apart.
* ``ddp_test_nerf.py --ckpt_path CKPT --render_splits A,B`` renders every view of those splits to
  basedir/expname/render_<split>_<step:06d>/<rgb file name> (8-bit PNG; also fg_*, fg_depth_*,
  fg_ldist_* files beside them). ``--is_cycled True`` keeps the split's first views, which the
  loader drops otherwise.
* Its processes meet through a gloo process group (on localhost, ports 12413, 12612, 15125), which works
  on a CPU; the first CUDA call, ``torch.cuda.get_device_properties``, is what stops it there (no
  environment variable gives it a CPU path). With ``world_size`` -1 and no CUDA device it starts no
  worker and exits 0 having trained nothing: a run that logged no step is an error here.
"""

from __future__ import annotations

import os
import queue
import re
import signal
import subprocess
import threading
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

from fastev.errors import TrainingError

__all__ = [
    "SHIM_DIR",
    "Checkpoint",
    "TrainRun",
    "environment",
    "train_command",
    "render_command",
    "train",
    "checkpoints",
    "pick",
    "render",
    "render_dir",
]

#: the folder put first on PYTHONPATH of EventNeRF's processes (its sitecustomize.py)
SHIM_DIR = Path(__file__).resolve().parent / "eventnerf_official_shim"
_STEP = re.compile(r"step: (\d+) .*?iter_time: ([-+0-9.eE]+)")
_VIEW_RENDER = re.compile(r"Logged a random (\w+) view in ([-+0-9.eE]+) seconds")
_CKPT = re.compile(r"^model_(\d+)\.pth$")
STOP_GRACE_S = 15.0  # seconds between SIGTERM and SIGKILL of the training's process group
TAIL_LINES = 25  # lines of a failed process's log quoted in its error
DRAIN_S = 2.0  # seconds to wait for the last lines of a stopped training


@dataclass
class Checkpoint:
    step: int  # EventNeRF's step number (its file name); steps 0..step are done
    path: Path
    train_s: float  # summed iter_time of steps 0..step
    wall_s: float  # seconds from the training's launch to the file's last write


@dataclass
class TrainRun:
    launched: float  # time.time() at the launch
    returncode: int | None  # None: stopped at the budget by this script
    stopped_at_budget: bool
    step_times: dict[int, float] = field(default_factory=dict)  # step -> iter_time s
    first_step_wall_s: float | None = None  # launch -> the first step's log line, less its iter_time
    view_renders_s: list[tuple[str, float]] = field(default_factory=list)  # its logged view renders

    def train_s(self, step: int) -> float:
        """Summed iter_time of the logged steps up to ``step``."""
        return sum(t for s, t in self.step_times.items() if s <= step)


def environment(base: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of EventNeRF's processes: the shim first on PYTHONPATH, unbuffered output."""
    env = dict(os.environ if base is None else base)
    env["PYTHONPATH"] = os.pathsep.join([str(SHIM_DIR), *filter(None, [env.get("PYTHONPATH")])])
    env["PYTHONUNBUFFERED"] = "1"
    return env


def train_command(python: str, config: Path) -> list[str]:
    return [python, "ddp_train_nerf.py", "--config", str(config)]


def render_command(python: str, config: Path, ckpt: Path, splits: list[str]) -> list[str]:
    return [
        python,
        "ddp_test_nerf.py",
        "--config",
        str(config),
        "--ckpt_path",
        str(ckpt),
        "--render_splits",
        ",".join(splits),
        "--is_cycled",
        "True",
    ]


def _reader(stream, out: queue.Queue) -> None:
    for line in stream:
        out.put((time.time(), line))
    out.put(None)


def _stop(proc: subprocess.Popen) -> None:
    """SIGTERM to the process group this script started (the spawn parent and its workers), then SIGKILL."""
    for sig, wait in ((signal.SIGTERM, STOP_GRACE_S), (signal.SIGKILL, None)):
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue


def _kill_group(pgid: int) -> None:
    try:
        os.killpg(pgid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def _tail(log: Path) -> str:
    lines = log.read_text(errors="replace").splitlines() if log.is_file() else []
    return "\n".join(lines[-TAIL_LINES:])


def train(command: list[str], cwd: Path, env: dict[str, str], log: Path, budget_s: float | None) -> TrainRun:
    """Run EventNeRF's training; stop its process group once its summed iter_time reaches ``budget_s``
    (None: let it end by itself). Its output goes to ``log``, each line after the seconds since launch."""
    launched = time.time()
    proc = subprocess.Popen(
        command,
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        errors="replace",
        bufsize=1,
        start_new_session=True,  # its own process group: the stop reaches torch's spawned workers
    )
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=_reader, args=(proc.stdout, lines), daemon=True).start()
    run = TrainRun(launched, None, False)
    clock, item = 0.0, ()
    with open(log, "w") as out:
        try:
            while (item := lines.get()) is not None:
                stamp, line = item
                out.write(f"[{stamp - launched:10.3f}] {line}")
                m = _STEP.search(line)
                if m:
                    step, dt = int(m.group(1)), float(m.group(2))
                    if not run.step_times:
                        run.first_step_wall_s = stamp - launched - dt
                    if step not in run.step_times:
                        clock += dt
                    run.step_times[step] = dt
                    if budget_s is not None and clock >= budget_s:
                        run.stopped_at_budget = True
                        break
                v = _VIEW_RENDER.search(line)
                if v:
                    run.view_renders_s.append((v.group(1), float(v.group(2))))
        finally:
            if proc.poll() is None:
                _stop(proc)
            proc.wait()
            _kill_group(proc.pid)  # a worker left behind by its parent would hold the GPU and the pipe
            while item is not None:  # the rest of its output, after a stop
                try:
                    item = lines.get(timeout=DRAIN_S)
                except queue.Empty:
                    break
                if item is not None:
                    out.write(f"[{item[0] - launched:10.3f}] {item[1]}")
    rc = proc.wait()
    run.returncode = None if run.stopped_at_budget else rc
    if not run.stopped_at_budget and rc != 0:
        raise TrainingError(f"{command[1]} exited with status {rc}; its log {log} ends:\n{_tail(log)}")
    if not run.step_times:
        raise TrainingError(
            f"{command[1]} exited 0 having logged no training step (it does when it starts no worker: "
            f"world_size -1 on a machine where torch sees no CUDA device); its log {log} ends:\n{_tail(log)}"
        )
    return run


def _complete(path: Path) -> bool:
    """Whether torch.save finished the file (its zip directory is there and every member reads)."""
    try:
        with zipfile.ZipFile(path) as z:
            return z.testzip() is None
    except (zipfile.BadZipFile, OSError):
        return False


def checkpoints(exp_dir: Path, run: TrainRun) -> list[Checkpoint]:
    """EventNeRF's complete checkpoints of ``run``, by step."""
    out = []
    for f in exp_dir.glob("model_*.pth"):
        m = _CKPT.match(f.name)
        if m and _complete(f):
            step = int(m.group(1))
            out.append(Checkpoint(step, f, run.train_s(step), f.stat().st_mtime - run.launched))
    return sorted(out, key=lambda c: c.step)


def pick(ckpts: list[Checkpoint], every_s: float, until_s: float | None) -> list[Checkpoint]:
    """For each multiple of ``every_s`` (up to ``until_s``, and ``until_s`` itself), the latest checkpoint
    at or before it on the training clock; the last checkpoint always."""
    if not ckpts:
        return []
    end = until_s if until_s is not None else ckpts[-1].train_s
    marks = [every_s * k for k in range(1, int(end // every_s) + 1)] + [end]
    chosen = {ckpts[-1].step: ckpts[-1]}
    for mark in marks:
        before = [c for c in ckpts if c.train_s <= mark + 1e-9]
        if before:
            chosen[before[-1].step] = before[-1]
    return [chosen[s] for s in sorted(chosen)]


def render_dir(exp_dir: Path, split: str, step: int) -> Path:
    """Where ddp_test_nerf.py writes the renders of ``split`` from the checkpoint of ``step``."""
    return exp_dir / f"render_{split}_{step:06d}"


def render(command: list[str], cwd: Path, env: dict[str, str], log: Path) -> float:
    """Run one ddp_test_nerf.py call; returns its wall seconds. Its output goes to ``log``."""
    t0 = time.perf_counter()
    with open(log, "w") as out:
        rc = subprocess.run(command, cwd=cwd, env=env, stdout=out, stderr=subprocess.STDOUT).returncode
    if rc != 0:
        raise TrainingError(f"{command[1]} exited with status {rc}; its log {log} ends:\n{_tail(log)}")
    return time.perf_counter() - t0
