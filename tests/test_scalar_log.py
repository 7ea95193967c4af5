"""The run's scalar log: JSON lines always, TensorBoard scalars when asked for and installed."""

from __future__ import annotations

import importlib.util
import json
import sys
import types

import pytest

from error_support import input_error
from fastev.errors import InputError
from fastev.train.scalar_log import ScalarLog, tensorboard_writer


class _Writer:
    """Records add_scalar calls as a SummaryWriter would receive them."""

    def __init__(self):
        self.scalars, self.flushed, self.closed = [], 0, False

    def add_scalar(self, tag, value, step):
        self.scalars.append((tag, value, step))

    def flush(self):
        self.flushed += 1

    def close(self):
        self.closed = True


def test_records_go_to_json_lines_and_numeric_entries_to_the_writer(tmp_path):
    w = _Writer()
    log = ScalarLog(tmp_path, writer=w)
    log.write({"step": 20, "total": 0.5, "event": 0.25, "rays": 2048, "occupancy": float("nan"), "device": "cpu"})
    log.write({"event": "rollback", "bad_step": 31, "loss": 1e9, "to_step": 20, "lr_scale": 0.5})
    lines = [json.loads(x) for x in (tmp_path / "log.jsonl").read_text().splitlines()]
    assert lines[0]["total"] == 0.5 and lines[1]["event"] == "rollback"
    # the training record: numbers only (NaN and strings left out), tagged by step
    assert ("train/total", 0.5, 20) in w.scalars and ("train/rays", 2048, 20) in w.scalars
    assert not any(t in ("train/occupancy", "train/device") for t, _, _ in w.scalars)
    # 'event' is a loss in training records but the kind in event records: an event record's numbers go
    # under event/ at its bad step
    assert ("train/event", 0.25, 20) in w.scalars
    assert ("event/loss", 1e9, 31) in w.scalars and ("event/to_step", 20, 31) in w.scalars
    assert w.flushed == 2
    log.close()
    assert w.closed and log.writer is None


def test_the_setting_is_checked_and_false_writes_no_tensorboard(tmp_path):
    with input_error("tensorboard"):
        tensorboard_writer("yes", tmp_path)
    assert tensorboard_writer(False, tmp_path) is None
    ScalarLog(tmp_path, tensorboard=False).write({"step": 1, "total": 1.0})
    assert not (tmp_path / "tensorboard").exists() and (tmp_path / "log.jsonl").exists()


@pytest.mark.skipif(importlib.util.find_spec("tensorboard") is not None, reason="tensorboard is installed")
def test_without_the_package_auto_skips_and_true_says_what_is_missing(tmp_path):
    assert tensorboard_writer("auto", tmp_path) is None
    with pytest.raises(InputError, match="pip install tensorboard"):
        tensorboard_writer(True, tmp_path)


@pytest.mark.skipif(importlib.util.find_spec("tensorboard") is None, reason="the tensorboard package is not installed")
def test_with_the_package_auto_writes_event_files(tmp_path):
    log = ScalarLog(tmp_path, tensorboard="auto")
    log.write({"step": 1, "total": 1.0})
    log.close()
    assert any((tmp_path / "tensorboard").iterdir())


def test_auto_and_true_build_the_summary_writer_when_the_package_imports(tmp_path, monkeypatch):
    """The import path itself, whether or not tensorboard is installed here: a stand-in module."""
    made = []

    class FakeSummaryWriter(_Writer):
        def __init__(self, log_dir):
            super().__init__()
            made.append(log_dir)

    fake = types.ModuleType("torch.utils.tensorboard")
    fake.SummaryWriter = FakeSummaryWriter
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", fake)
    for setting in ("auto", True):
        assert isinstance(tensorboard_writer(setting, tmp_path / "tb"), FakeSummaryWriter)
    assert made == [str(tmp_path / "tb")] * 2
    log = ScalarLog(tmp_path, tensorboard="auto")
    log.write({"step": 3, "total": 0.5})
    assert log.writer.scalars == [("train/total", 0.5, 3)]
    log.close()
    assert tensorboard_writer(False, tmp_path) is None
