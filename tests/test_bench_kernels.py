"""tools/bench_kernels.py (the command behind the GPU kernel table) at its --quick sizes on the CPU."""

from __future__ import annotations

import json
import math

from tool_loader import load_tool


def _tool():
    return load_tool("bench_kernels")


def test_quick_table_times_kernels_and_references(tmp_path, capsys):
    md, js = tmp_path / "k.md", tmp_path / "k.json"
    assert (
        _tool().main(
            [
                "--device",
                "cpu",
                "--quick",
                "--repeats",
                "1",
                "--groups",
                "patch_grad",
                "contrast",
                "launch",
                "--markdown",
                str(md),
                "--json",
                str(js),
            ]
        )
        == 0
    )
    rows = json.loads(js.read_text())["rows"]
    ops = [r["op"] for r in rows]
    assert ops == [
        "patch_gradient",
        "iwe_contrast",
        "taichi launch, 1 ndarray arg",
        "taichi launch from a plan, 1 ndarray arg",
        "taichi launch, 8 ndarray args",
        "taichi launch from a plan, 8 ndarray args",
    ]
    for r in rows:
        assert r["kernel_fwd_ms"] > 0 and r["ref_fwd_ms"] > 0 and math.isfinite(r["ratio_fwd"])
    assert rows[0]["kernel_fwdbwd_ms"] > 0 and rows[1]["kernel_fwdbwd_ms"] > 0
    assert rows[2]["kernel_fwdbwd_ms"] is None  # a launch has no backward
    table = md.read_text()
    assert table.count("\n| ") == 7 and "| - |" in table  # header + 6 rows; "-" where there is no backward
    assert "patch_gradient" in capsys.readouterr().out


def test_backward_column_names_timing_noise_instead_of_a_negative_time():
    tool = _tool()
    row = {
        "op": "x",
        "size": "s",
        "kernel_fwd_ms": 2.0,
        "kernel_fwdbwd_ms": 1.5,
        "ref_fwd_ms": 1.0,
        "ref_fwdbwd_ms": 3.0,
        "ratio_fwd": 0.5,
        "ratio_fwdbwd": 2.0,
        "throughput_fwd_per_s": 1e6,
        "unit": "points",
    }
    assert "| < noise |" in tool._fmt_row(row) and "-0.500" not in tool._fmt_row(row)
    row["kernel_fwdbwd_ms"] = 2.75
    assert "| 2.000 | 0.750 |" in tool._fmt_row(row)


def test_a_case_that_asks_is_timed_again_with_the_value_checks_off():
    from fastev_kernels import value_checks_enabled

    tool = _tool()
    seen = []
    fn = lambda: seen.append(value_checks_enabled())  # noqa: E731
    case = {
        "op": "op",
        "size": "s",
        "items": 1,
        "unit": "points",
        "kernel_fwd": fn,
        "kernel_fwdbwd": fn,
        "ref_fwd": fn,
        "ref_fwdbwd": fn,
    }
    assert tool._with_checks_off(case) == [case]  # not asked: the case alone
    checked, off = tool._with_checks_off({**case, "checks_off": True})
    assert checked["op"] == "op" and off["op"] == "op, value checks off"
    assert off["ref_fwd"] is None and off["ref_fwdbwd"] is None  # the kernel only
    checked["kernel_fwd"](), off["kernel_fwd"](), off["kernel_fwdbwd"]()
    assert seen == [True, False, False] and value_checks_enabled()
