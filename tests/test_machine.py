"""What a figure's machine line says about the code that ran: the commit, marked when the files differ."""

from __future__ import annotations

import shutil
import subprocess

import pytest

from fastev import machine


def test_commit_names_head_and_marks_changed_tracked_files(tmp_path):
    if shutil.which("git") is None:
        pytest.skip("no git on this machine")
    run = lambda *a: subprocess.run(["git", *a], cwd=tmp_path, check=True, capture_output=True, text=True)  # noqa: E731
    run("init", "-q")
    (tmp_path / "f.txt").write_text("a\n")
    run("add", "f.txt")
    run("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "one")
    head = run("rev-parse", "--short", "HEAD").stdout.strip()
    assert machine._git_commit(tmp_path) == head
    (tmp_path / "new.txt").write_text("untracked files do not count\n")
    assert machine._git_commit(tmp_path) == head
    (tmp_path / "f.txt").write_text("b\n")
    assert machine._git_commit(tmp_path) == f"{head}+local changes"


def test_commit_outside_git_is_unknown(tmp_path):
    assert machine._git_commit(tmp_path) == "unknown"


def test_fastev_commit_names_the_commit(monkeypatch):
    monkeypatch.setenv("FASTEV_COMMIT", "abc1234")
    assert machine.machine_info()["commit"] == "abc1234"
