"""tools/bench_sampler.py (the command behind the sampler's per-step figures) at a tiny size."""

from __future__ import annotations

import re

import pytest

from tool_loader import load_tool


def _tool():
    return load_tool("bench_sampler")


def test_windows_lie_inside_the_stream():
    cum, start, end = _tool().synthetic_cumulative(12, 8, 10)
    assert cum.shape == (12, 8, 10) and len(start) == len(end) == 10
    assert int(start.min()) >= 0 and int(end.max()) <= 11 and bool(((end - start) >= 1).all())


def test_times_each_strategy_and_the_old_file(tmp_path, capsys):
    tool = _tool()
    assert tool.main(["--shape", "12", "24", "32", "--pixels", "64", "--windows", "2", "--repeats", "2"]) == 0
    out = capsys.readouterr().out
    ms = re.findall(r"^(\w+): ([0-9.]+) ms per step", out, flags=re.M)
    assert [name for name, _ in ms] == ["density_patches", "eventnerf_pixels"] and all(float(v) > 0 for _, v in ms)
    # --module times another sampling.py (here the installed one, loaded from its file)
    import fastev.sampling

    assert (
        tool.main(
            [
                "--shape",
                "12",
                "24",
                "32",
                "--pixels",
                "64",
                "--repeats",
                "1",
                "--strategies",
                "density_patches",
                "--module",
                fastev.sampling.__file__,
            ]
        )
        == 0
    )
    assert "density_patches:" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        tool.main(["--shape", "2", "24", "32"])
