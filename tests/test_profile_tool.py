"""tools/profile_step.py: ms per training step, whole and by phase, and its switch to the atomic
hash-encoding backward (the counters say which backward kernel ran)."""

from __future__ import annotations

import gc
import json

import pytest

from conftest import TINY_TRAIN
from fastev_kernels import taichi_launch, testing
from tool_loader import load_tool


@pytest.mark.parametrize("atomic", [False, True])
def test_profile_step_times_blocks_and_phases(tiny_scene, tmp_path, atomic):
    tool = load_tool("profile_step")
    out = tmp_path / "p.json"
    argv = [
        str(tiny_scene),
        *TINY_TRAIN,
        "--warmup",
        "1",
        "--steps",
        "1",
        "--repeats",
        "2",
        "--json",
        str(out),
        "--torch-profile",
        "1",
    ]
    with testing.count_launches() as launches:
        assert tool.main(argv + (["--atomic-hash-backward"] if atomic else [])) == 0
    result = json.loads(out.read_text())
    assert len(result["ms_per_step_blocks"]) == 2 and all(ms > 0 for ms in result["ms_per_step_blocks"])
    assert min(result["ms_per_step_blocks"]) <= result["ms_per_step_median"] <= max(result["ms_per_step_blocks"])
    assert result["phases_ms"]["backward"] > 0 and result["phases_ms"]["field (encoding + MLP)"] > 0
    assert "_HashEncode" in result["torch_profile"]  # the kernel's autograd function is in the table
    assert result["device"] == "cpu" and result["hash_backward"] == ("atomic" if atomic else "default")
    ran_by_level = launches["hash_encode.backward_by_level"]
    assert launches["hash_encode.backward"] > 0
    assert (ran_by_level == 0) if atomic else (ran_by_level > 0)
    assert testing.hash_cpu_backward_by_level()  # the default is back after the tool


def test_profile_step_counts_the_aten_ops_of_a_step_by_phase(tiny_scene, tmp_path, capsys):
    out = tmp_path / "ops.json"
    argv = [str(tiny_scene), *TINY_TRAIN, "--warmup", "1", "--steps", "1", "--repeats", "1", "--ops"]
    argv += ["--json", str(out)]
    assert load_tool("profile_step").main(argv) == 0
    ops = json.loads(out.read_text())["ops_per_step"]
    assert ops["prior lookup"]["ops"] > 0 and ops["prior lookup"]["backward ops"] == 0  # the prior has no gradient
    assert ops["losses"]["ops"] > 0 and ops["losses"]["backward ops"] > 0
    assert ops["field (encoding + MLP)"]["backward ops"] > 0
    # the sampler draws on its worker thread (train.sampling.prefetch), whose ops the step does not wait for
    assert "sampling" not in ops or ops["sampling"]["ops"] == 0
    phases = [name for name in ops if name != "step"]
    for key in ("ops", "backward ops", "views"):
        assert ops["step"][key] == sum(ops[name][key] for name in phases)
    assert "| losses |" in capsys.readouterr().out


def test_profile_step_times_the_host_by_phase_and_profiles_python(tiny_scene, tmp_path, capsys):
    out = tmp_path / "host.json"
    argv = [str(tiny_scene), *TINY_TRAIN, "--warmup", "1", "--steps", "1", "--repeats", "1", "--host-phases"]
    assert load_tool("profile_step").main(argv + ["--cprofile", "1", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    host = result["host_phases_ms"]
    assert host["backward"] > 0 and host["field (encoding + MLP)"] > 0 and "(no phase)" in host
    assert "tottime" in result["cprofile"] and "function calls" in result["cprofile"]
    assert "fastev" in result["cprofile"] or "kernels" in result["cprofile"]  # the step's own code is profiled
    printed = capsys.readouterr().out
    assert "host time by phase, not synchronised:" in printed and "cProfile over 1 steps" in printed


def test_profile_step_refuses_empty_blocks(tiny_scene):
    tool = load_tool("profile_step")
    with pytest.raises(SystemExit):
        tool.main([str(tiny_scene), "--steps", "0"])


def test_profile_start_times_each_part_of_a_new_process(capsys):
    """tools/profile_start.py prints every part of a start, each a non-negative number of seconds, and a
    total that is their sum (in this process the imports are already paid, the order and sum still hold)."""
    assert load_tool("profile_start").main(["--device", "cpu"]) == 0
    lines = [line.rsplit(None, 2) for line in capsys.readouterr().out.splitlines()]
    parts = {name.strip(): float(s) for name, s, unit in lines if unit == "s"}
    assert list(parts)[:3] == ["import torch", "cpu context", "fastev imports (parser)"]
    assert {"Warp init", "Taichi init", "first hash encoding (compile or cache)", "total"} <= set(parts)
    assert all(v >= 0 for v in parts.values())
    assert parts["total"] == pytest.approx(sum(v for k, v in parts.items() if k != "total"), abs=0.02)


def test_bench_host_overhead_times_and_counts_each_op(tmp_path, capsys):
    out = tmp_path / "host.json"
    assert load_tool("bench_host_overhead").main(["--repeat", "3", "--rounds", "1", "--json", str(out)]) == 0
    figures = json.loads(out.read_text())
    assert {"composite forward", "composite forward+backward", "march_rays forward"} <= set(figures)
    assert all(f["us"] > 0 and f["aten_ops"] > 0 and 0 <= f["host_us"] <= f["us"] for f in figures.values())
    assert "launch_kernel" in capsys.readouterr().out
    plans = [p for o in gc.get_objects() if type(o) is taichi_launch._Planned for p in o.plans.values()]
    assert plans and not any(type(p.program).__name__ == "_TimedProgram" for p in plans)  # the tool's wrappers gone
