"""One manifest entry's whole pipeline: convert (a source) -> priors -> train -> eval -> render.

:func:`run_entry` is what a batch task runs (on any node; every path is on the shared filesystem).
Each stage picks up what an earlier attempt left, so that a task re-run after its worker died loses
only the steps since the newest checkpoint and repeats nothing finished:

- convert: skipped when ``OUT/scenes/NAME`` exists (convert writes it atomically) and loads;
- priors: cached in the scene folder by the library (a matching cache is loaded, not recomputed);
- train: skipped when ``summary.json`` is there; resumed from the newest checkpoint when one is;
- eval: skipped when ``eval/metrics.json`` is of the final checkpoint's step; skipped for a scene
  without ground-truth views (the row says so);
- render: re-run (a dead attempt may have left some of its frames).

The entry's result row is written last, as ``RUN/batch_result.json``: a run folder holding it is
finished, and a batch started again does not run it.
"""

from __future__ import annotations

import json
import os
import socket
import time
from pathlib import Path

import yaml

from .io_utils import write_json
from .manifest import BatchEntry, entry_config
from .progress import PROGRESS_EVERY_S, ProgressFile

__all__ = [
    "run_entry",
    "entry_run_dir",
    "entry_scene_dir",
    "finished_result",
    "RESULT_FILE",
    "ENTRY_FILE",
    "ATTEMPTS_FILE",
]

RESULT_FILE = "batch_result.json"  # the finished entry's row (written last)
ENTRY_FILE = "batch_entry.json"  # the entry's settings the run folder was made with
ATTEMPTS_FILE = "batch_attempts.jsonl"  # one line per task attempt: host, pid, the newest checkpoint it found,
# the records log.jsonl held then


def entry_run_dir(out: str | Path, name: str) -> Path:
    return Path(out) / "runs" / name


def entry_scene_dir(out: str | Path, name: str) -> Path:
    """Where an entry's source recording is converted to."""
    return Path(out) / "scenes" / name


def finished_result(run_dir: str | Path) -> dict | None:
    """The result row of a finished entry's run folder, or None."""
    try:
        doc = json.loads((Path(run_dir) / RESULT_FILE).read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def run_entry(entry: BatchEntry, out: str, progress_every_s: float = PROGRESS_EVERY_S) -> dict:
    """Run (or finish) ``entry``'s pipeline into ``OUT/runs/NAME``; its result row (also written to
    ``RUN/batch_result.json``): PSNR dB and SSIM (EventNeRF protocol), depth AbsRel, training seconds
    (over every attempt), steps, device, host, and the step this attempt resumed from."""
    from .train.checkpoint import latest_checkpoint

    run_dir = entry_run_dir(out, entry.name)
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json(run_dir / ENTRY_FILE, entry.settings())
    ck, trained = latest_checkpoint(run_dir), (run_dir / "summary.json").is_file()
    _record_attempt(run_dir, None if ck is None else _checkpoint_step(ck), trained)
    pf = ProgressFile(run_dir, entry.name, progress_every_s)
    pf.stage("start")
    cfg = entry_config(entry)
    scene = Path(entry.scene) if entry.scene is not None else _converted_scene(entry, out, pf)
    L = cfg["train"]["losses"]
    if not trained and (L["grad"]["weight"] > 0 or L["geo"]["weight"] > 0):
        from .priors.scene_prior import compute_scene_prior

        pf.stage("priors")
        compute_scene_prior(scene, cfg, progress=False, n_images=0)
    summary, resumed_from = _train(scene, cfg, run_dir, pf)
    metrics = _evaluate(scene, cfg, run_dir, summary, pf)
    pf.stage("render")
    from .evaluation.novel import render_run

    written = render_run(run_dir, cfg["render"], progress=False)
    eventnerf = (metrics or {}).get("eventnerf", {})
    row = {
        "name": entry.name,
        "scene": str(scene),
        "psnr_db": eventnerf.get("psnr_db"),
        "ssim": eventnerf.get("ssim"),
        "depth_abs_rel": ((metrics or {}).get("depth") or {}).get("abs_rel"),
        "eval": "done" if metrics is not None else "no ground-truth views in the scene",
        "train_time_s": summary.get("train_time_s"),
        "steps": summary.get("steps"),
        "device": _device_name(),
        "host": socket.gethostname(),
        "resumed_from_step": resumed_from,
        "run": str(run_dir),
        "render": {"images": len(written["images"]), "video": written["video"]},
    }
    write_json(run_dir / RESULT_FILE, row)
    pf.stage("done")
    return row


def _device_name() -> str:
    """The GPU's name where the task has one, else "cpu"."""
    import torch

    return torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"


def _converted_scene(entry: BatchEntry, out: str, pf: ProgressFile) -> Path:
    """The entry's source converted into OUT/scenes/NAME (kept from an earlier attempt when it is there)."""
    from .scene import Scene
    from .scene.convert import convert

    dst = entry_scene_dir(out, entry.name)
    if (dst / "scene.yaml").is_file():
        Scene.load(dst, load_gt=False)  # written atomically: there means whole; a damaged one is named
        return dst
    pf.stage("convert")
    convert(entry.source, dst, progress=False, **entry.convert)
    return dst


def _checkpoint_step(path: Path) -> int:
    return int(path.stem.split("_")[1])


def _train(scene: Path, cfg: dict, run_dir: Path, pf: ProgressFile) -> tuple[dict, int | None]:
    """(the training summary, the checkpoint step this attempt resumed from or None)."""
    from .train.checkpoint import latest_checkpoint
    from .train.trainer import Trainer

    summary_path = run_dir / "summary.json"
    ck = latest_checkpoint(run_dir)
    if summary_path.is_file() and ck is not None:
        return json.loads(summary_path.read_text()), None
    resumed_from = _checkpoint_step(ck) if ck is not None else None
    if ck is not None and _training_complete(ck, cfg["train"]):
        # the worker died between the final checkpoint and summary.json: the summary from the checkpoint
        return _summary_from_checkpoint(ck, cfg, summary_path), resumed_from
    pf.stage("train", resumed_from_step=resumed_from)
    trainer = Trainer(scene, cfg, run_dir, resume=ck is not None, progress=False)
    return trainer.run(callback=pf, callback_every=1), resumed_from


def _record_attempt(run_dir: Path, checkpoint_step: int | None, trained: bool) -> None:
    """One line in ATTEMPTS_FILE for this task attempt: where it runs and what it found."""
    log = run_dir / "log.jsonl"
    records = sum(1 for _ in open(log, "rb")) if log.is_file() else 0  # where this attempt's steps start
    rec = {
        "time": time.time(),
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "checkpoint_step": checkpoint_step,
        "training_done": trained,
        "log_records": records,
    }
    with open(run_dir / ATTEMPTS_FILE, "a") as f:
        f.write(json.dumps(rec) + "\n")


def _training_complete(ck: Path, tcfg: dict) -> bool:  # tcfg: the train settings' mapping
    """Whether checkpoint ``ck`` already reached train.steps or train.time_budget_s (the trainer's end)."""
    import torch

    if _checkpoint_step(ck) >= int(tcfg["steps"]):
        return True
    budget = tcfg["time_budget_s"]
    if budget is None:
        return False
    state = torch.load(ck, map_location="cpu", weights_only=False)
    return float(state.get("elapsed", 0.0)) >= float(budget)


def _summary_from_checkpoint(ck: Path, cfg: dict, path: Path) -> dict:
    import torch

    state = torch.load(ck, map_location="cpu", weights_only=False)
    summary = {
        "steps": int(state["step"]),
        "train_time_s": float(state.get("elapsed", 0.0)),
        "arch": cfg["train"]["arch"],
        "checkpoint": str(ck),
        "rollbacks": int(state.get("rollbacks", 0)),
        "device": "unknown (summary rebuilt from the final checkpoint)",
    }
    write_json(path, summary)
    return summary


def _has_ground_truth(scene: Path) -> bool:
    doc = yaml.safe_load((scene / "scene.yaml").read_text())
    return isinstance(doc, dict) and doc.get("ground_truth") is not None


def _evaluate(scene: Path, cfg: dict, run_dir: Path, summary: dict, pf: ProgressFile) -> dict | None:
    """The run's metrics (None for a scene without ground-truth views)."""
    from .evaluation.run import evaluate_run

    if not _has_ground_truth(scene):
        return None
    path = run_dir / "eval" / "metrics.json"
    if path.is_file():
        metrics = json.loads(path.read_text())
        if metrics.get("step") == summary.get("steps"):
            return metrics
    pf.stage("eval")
    return evaluate_run(run_dir, cfg["eval"], progress=False)
