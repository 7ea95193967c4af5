"""Training one scene on two processes (torch.distributed, gloo on the CPU) takes the steps one process
takes with the same global batch; rank 0 alone writes the run folder; its checkpoint resumes in one process."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import pytest
import torch

from conftest import TINY_TRAIN
from fastev.cli import main
from fastev.config import load_config
from fastev.errors import InputError
from fastev.train import distributed
from fastev.train.checkpoint import load_checkpoint
from fastev.train.trainer import Trainer

# every loss on, the loss's own parameters (log C, per-pixel thresholds) learned too: their gradients
# take the other all-reduce path (averaged, not summed)
_SETTINGS = [
    *TINY_TRAIN,
    "train.val_every=0",
    "train.window.windows_per_step=4",
    "train.event.learn_threshold=true",
    "train.event.pixel_thresholds=true",
]
_PER_RANK_RAYS = 64

# one rank: records which rank saves each checkpoint (rank 0 alone should), then trains
_WORKER = r"""
import json, os, sys
from pathlib import Path
import torch
torch.set_num_threads(1)
import fastev.train.folder as folder_module
import fastev.train.trainer as trainer_module
scene, cfg_file, run, marks = sys.argv[1:5]
save = folder_module.save_checkpoint
def recorded(run_dir, step, *args):
    Path(marks, f"rank{os.environ['RANK']}_step{step}").touch()
    return save(run_dir, step, *args)
folder_module.save_checkpoint = recorded
trainer_module.Trainer(scene, json.loads(Path(cfg_file).read_text()), run).run()
"""


def _cfg(rays: int, *extra: str) -> dict:
    return load_config([], [*_SETTINGS, f"train.sampling.rays_per_step={rays}", *extra])


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _train_two_processes(scene, cfg: dict, run, marks) -> None:
    cfg_file = run.parent / "cfg.json"
    cfg_file.write_text(json.dumps(cfg))
    marks.mkdir()
    port = _free_port()
    procs = []
    for rank in range(2):
        env = os.environ | {
            "MASTER_ADDR": "127.0.0.1",
            "MASTER_PORT": str(port),
            "WORLD_SIZE": "2",
            "RANK": str(rank),
            "LOCAL_RANK": str(rank),
            "OMP_NUM_THREADS": "1",
        }
        cmd = [sys.executable, "-c", _WORKER, str(scene), str(cfg_file), str(run), str(marks)]
        procs.append(subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True))
    for p in procs:
        out, _ = p.communicate(timeout=300)
        assert p.returncode == 0, out[-3000:]


def _max_differences(a: dict, b: dict) -> dict[str, float]:
    return {k: float((a[k].double() - b[k].double()).abs().max()) if a[k].numel() else 0.0 for k in a}


def test_two_processes_train_as_one_with_their_global_batch_and_resume_in_one(tiny_scene, tmp_path):
    two = tmp_path / "two"
    _train_two_processes(tiny_scene, _cfg(_PER_RANK_RAYS), two, tmp_path / "marks")
    one = tmp_path / "one"
    Trainer(tiny_scene, _cfg(2 * _PER_RANK_RAYS), one).run()

    a = load_checkpoint(one / "checkpoints" / "step_0000002.pt")["model"]
    b = load_checkpoint(two / "checkpoints" / "step_0000002.pt")["model"]
    assert set(a) == set(b) and {"renderer.grid.density", "renderer.grid.bitfield", "pixel_log_c"} <= set(a)
    diff = _max_differences(a, b)
    for k, v in diff.items():
        assert v <= 1e-5, f"{k} differs by {v} between one process and two with the same global batch"
    for k in ("renderer.grid.occupied", "renderer.grid.bitfield", "pixel_seen"):
        assert torch.equal(a[k], b[k]), k
    # the comparison can fail: the steps moved the weights far more than the tolerance
    start = load_checkpoint(one / "checkpoints" / "step_0000000.pt")["model"]
    moved = _max_differences(a, start)
    assert moved["renderer.field.encoding.table"] > 1e-3 and moved["pixel_log_c"] > 1e-3

    # rank 0 alone wrote the checkpoints and the log (one record per step: a second writer would add its own)
    assert sorted(p.name for p in (tmp_path / "marks").iterdir()) == ["rank0_step0", "rank0_step2"]
    rows = [json.loads(line) for line in (two / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2] and all(r["rays"] == 2 * 2 * _PER_RANK_RAYS for r in rows)
    one_rows = [json.loads(line) for line in (one / "log.jsonl").read_text().splitlines()]
    for r1, r2 in zip(one_rows, rows):
        for key in ("event", "grad", "geo", "threshold_reg", "total", "samples"):
            assert r2[key] == pytest.approx(r1[key], rel=1e-5, abs=1e-7), key

    # the two-process checkpoint resumes in one process (its per-process ray count carries over)
    summary = Trainer(tiny_scene, _cfg(_PER_RANK_RAYS, "train.steps=3"), two, resume=True).run()
    assert summary["steps"] == 3
    rows = [json.loads(line) for line in (two / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3] and rows[-1]["rays"] == 2 * _PER_RANK_RAYS
    c = load_checkpoint(two / "checkpoints" / "step_0000003.pt")["model"]
    assert all(torch.isfinite(v).all() for v in c.values() if v.is_floating_point())
    assert _max_differences(c, b)["renderer.field.encoding.table"] > 0


def test_gpus_starts_torchrun_with_the_same_command_line(tiny_scene, tmp_path, monkeypatch):
    seen = []
    monkeypatch.setattr(distributed.subprocess, "run", lambda cmd, check: seen.append(cmd) or _Done())
    argv = ["train", str(tiny_scene), "--out", str(tmp_path / "r"), "--gpus", "3", "train.steps=2"]
    assert main(argv) == 0
    assert seen == [
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=3", "-m", "fastev", *argv]
    ]
    assert not (tmp_path / "r").exists()  # the workers write the run, not the launcher


def test_gpus_other_than_the_launchs_process_count_is_refused(tiny_scene, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("WORLD_SIZE", "4")
    assert main(["train", str(tiny_scene), "--out", str(tmp_path / "r"), "--gpus", "2"]) == 2
    assert "field --gpus:" in capsys.readouterr().err and not (tmp_path / "r").exists()
    # more CUDA processes than visible GPUs is refused before torchrun starts; CPU processes are not counted
    with pytest.raises(InputError) as e:
        distributed.check_gpu_count(torch.cuda.device_count() + 1, torch.device("cuda"))
    assert e.value.field == "--gpus"
    distributed.check_gpu_count(4, torch.device("cpu"))


class _Done:
    returncode = 0
