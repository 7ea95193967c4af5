"""fastev.progress_bars: a bar on a terminal, plain lines in a log, nothing when off (the trainer's and the
evaluation's bars: tests/test_cli.py)."""

from __future__ import annotations

import io

import fastev.progress_bars as progress
from fastev.progress_bars import advance_to, progress_bar


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_log_gets_one_plain_line_per_redraw(monkeypatch, capsys):
    monkeypatch.setattr(progress, "LOG_INTERVAL_S", 0.0)
    bar = progress_bar(3, "eval", "view")
    for i in range(3):
        bar.set_postfix_str(f"view {i}", refresh=False)
        bar.update()
    bar.close()
    err = capsys.readouterr().err
    assert "\r" not in err and "\x1b" not in err
    lines = err.splitlines()
    assert lines[0].startswith("eval: 0/3 view [00:00<?")
    assert [ln.split(" view [")[0] for ln in lines[1:4]] == ["eval: 1/3", "eval: 2/3", "eval: 3/3"]
    assert lines[-1].startswith("eval: 3/3 view [") and lines[-1].endswith("view 2]")  # time, rate, postfix


def test_a_log_line_waits_for_the_interval(capsys):
    bar = progress_bar(1000, "train", "step")
    for _ in range(1000):
        bar.update()
    bar.close()
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 2 and lines[0].startswith("train: 0/1000") and lines[1].startswith("train: 1000/1000")
    # the redraw that closes a bar adds no copy of a line that has not changed
    log = io.StringIO()
    lines_out = progress._Lines(log)
    for text in ("\rpriors: 0/19  ", "\rpriors: 19/19 [01:30<00:00]", "\rpriors: 19/19 [01:30<00:00]", "\n"):
        lines_out.write(text)
    assert log.getvalue() == "priors: 0/19\npriors: 19/19 [01:30<00:00]\n"


def test_a_terminal_gets_a_bar_redrawn_in_place(monkeypatch):
    term = _Terminal()
    monkeypatch.setattr("sys.stderr", term)
    bar = progress_bar(4, "simulate: events", "view", initial=1)
    advance_to(bar, 4)
    advance_to(bar, 2)  # a training rollback: the count goes back
    assert bar.n == 2
    bar.close()
    out = term.getvalue()
    assert out.count("\r") >= 2 and "simulate: events:" in out and "|" in out and out.endswith("\n")


def test_off_writes_nothing(capsys, monkeypatch):
    term = _Terminal()
    monkeypatch.setattr("sys.stderr", term)
    bar = progress_bar(2, "render", "view", enabled=False)
    bar.update(2)
    bar.close()
    assert term.getvalue() == ""
