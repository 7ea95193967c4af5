"""One batch entry's pipeline in this process (what a Ray task runs): an attempt that died after a
checkpoint is resumed from it, and a finished stage is not run again."""

from __future__ import annotations

import json
import math

import pytest
import yaml

from conftest import TINY_TRAIN
from fastev.manifest import entry_config, read_manifest
from fastev.pipeline import ATTEMPTS_FILE, RESULT_FILE, entry_run_dir, run_entry
from fastev.train.trainer import Trainer


class _Died(Exception):
    """Stands for the worker's death (the trainer lets anything but a TrainingError through)."""


def test_an_entry_resumes_from_the_checkpoint_a_dead_attempt_left(tiny_scene, tmp_path):
    manifest = tmp_path / "m.yaml"
    overrides = [*TINY_TRAIN, "train.steps=4", "train.checkpoint_every=2", "train.val_every=0"]
    manifest.write_text(yaml.safe_dump([{"name": "a", "scene": str(tiny_scene), "overrides": overrides}]))
    (entry,) = read_manifest(manifest)
    out = tmp_path / "out"
    run = entry_run_dir(out, "a")

    def die_at_2(trainer):
        if trainer.step == 2:
            raise _Died

    with pytest.raises(_Died):  # the first attempt: its step-2 checkpoint, then gone without a summary
        Trainer(tiny_scene, entry_config(entry), run, progress=False).run(callback=die_at_2, callback_every=1)
    assert not (run / "summary.json").exists()
    row = run_entry(entry, str(out), progress_every_s=0.0)
    assert row["resumed_from_step"] == 2 and row["steps"] == 4 and math.isfinite(row["psnr_db"])
    (attempt,) = [json.loads(line) for line in (run / ATTEMPTS_FILE).read_text().splitlines()]
    assert attempt["checkpoint_step"] == 2 and attempt["training_done"] is False
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log if "step" in r] == [1, 2, 3, 4]  # 3 and 4 came after the checkpoint
    assert attempt["log_records"] == 2 and json.loads((run / RESULT_FILE).read_text()) == json.loads(json.dumps(row))
    # a task run again on the finished folder (a retry that came late) trains and evaluates nothing again
    kept = {
        p: p.stat().st_mtime_ns
        for p in [*run.glob("checkpoints/*"), run / "summary.json", run / "eval" / "metrics.json"]
    }
    again = run_entry(entry, str(out), progress_every_s=0.0)
    assert {p: p.stat().st_mtime_ns for p in kept} == kept and again["psnr_db"] == row["psnr_db"]
    assert json.loads((run / ATTEMPTS_FILE).read_text().splitlines()[-1])["training_done"] is True
