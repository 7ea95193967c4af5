#!/usr/bin/env python3
"""Time every kernel against its torch reference on the same inputs; print a table.

    python tools/bench_kernels.py [--device cuda] [--quick] [--repeats 20] [--markdown OUT.md] [--json OUT.json]

Each tools/bench/<group>.py exposes ``bench_cases(device, quick)``; every case is timed forward and
forward + backward, kernel and reference, as the median of ``--repeats`` runs after warm-up
(CUDA-synchronised). Ratio = reference ms / kernel ms (forward + backward).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import statistics
import sys
import time
from datetime import date
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # fastev.machine without installing
from fastev.io_utils import write_json, write_text  # noqa: E402
from fastev.machine import machine_info  # noqa: E402
from fastev_kernels import value_checks  # noqa: E402

GROUPS = ("hash_encoding", "patch_grad", "rendering", "event_warp", "contrast", "launch")


def _load(group: str):
    path = Path(__file__).resolve().parent / "bench" / f"{group}.py"
    spec = importlib.util.spec_from_file_location(f"fastev_bench_{group}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _time(fn, device: str, repeats: int) -> float:
    """Median milliseconds of ``fn()`` over ``repeats`` runs (two warm-up runs first)."""
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    for _ in range(2):
        fn()
    sync()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def _with_checks_off(case: dict) -> list[dict]:
    """``case``, and where it asks for it (``"checks_off": True``) its kernel on the same inputs timed
    inside ``value_checks(False)``, without references: the difference between the two rows is the cost
    of the op's value checks (device reductions and a host sync a call)."""
    if not case.get("checks_off"):
        return [case]

    def off(fn):
        def run():
            with value_checks(False):
                return fn()

        return run

    return [
        case,
        {
            **case,
            "op": case["op"] + ", value checks off",
            "kernel_fwd": off(case["kernel_fwd"]),
            "kernel_fwdbwd": off(case["kernel_fwdbwd"]),
            "ref_fwd": None,
            "ref_fwdbwd": None,
        },
    ]


def run(device: str, quick: bool, repeats: int, groups=GROUPS) -> list[dict]:
    rows = []
    for g in groups:
        for case in (c for listed in _load(g).bench_cases(device, quick) for c in _with_checks_off(listed)):
            r = {"op": case["op"], "size": case["size"], "items": case["items"], "unit": case["unit"]}
            for key in ("kernel_fwd", "kernel_fwdbwd", "ref_fwd", "ref_fwdbwd"):
                r[key + "_ms"] = _time(case[key], device, repeats) if case.get(key) else None
            kf, rf = r["kernel_fwdbwd_ms"], r["ref_fwdbwd_ms"]
            r["ratio_fwdbwd"] = rf / kf if kf and rf else None
            r["ratio_fwd"] = r["ref_fwd_ms"] / r["kernel_fwd_ms"] if r["kernel_fwd_ms"] and r["ref_fwd_ms"] else None
            r["throughput_fwd_per_s"] = case["items"] / (r["kernel_fwd_ms"] / 1e3) if r["kernel_fwd_ms"] else None
            rows.append(r)
            print(_fmt_row(r), flush=True)
            del case
            if device == "cuda":
                torch.cuda.empty_cache()
    return rows


def _f(v, spec=".3f"):
    return "-" if v is None else format(v, spec)


def _x(ratio) -> str:
    return "-" if ratio is None else f"{ratio:.1f}x"


def _bwd(r: dict) -> str:
    """The backward's ms as the median forward + backward less the median forward; where timing noise
    makes that negative, saying so instead of printing a negative time."""
    if r["kernel_fwdbwd_ms"] is None or r["kernel_fwd_ms"] is None:
        return "-"
    bwd = r["kernel_fwdbwd_ms"] - r["kernel_fwd_ms"]
    return _f(bwd) if bwd >= 0 else "< noise"


def _fmt_row(r: dict) -> str:
    return (
        f"| {r['op']} | {r['size']} | {_f(r['kernel_fwd_ms'])} | {_bwd(r)} | {_f(r['ref_fwd_ms'])} | "
        f"{_f(r['ref_fwdbwd_ms'])} | {_x(r['ratio_fwd'])} | {_x(r['ratio_fwdbwd'])} | "
        f"{_f(r['throughput_fwd_per_s'], '.3g')} {r['unit']}/s |"
    )


HEADER = (
    "| op | size | kernel fwd ms | kernel bwd ms | ref fwd ms | ref fwd+bwd ms | ratio fwd | ratio fwd+bwd | "
    "kernel throughput (fwd) |\n|---|---|---|---|---|---|---|---|---|"
)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--quick", action="store_true", help="tiny sizes (CPU smoke run)")
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--groups", nargs="*", default=list(GROUPS), choices=GROUPS)
    ap.add_argument("--markdown", type=Path)
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    info = machine_info()
    print(json.dumps(info), flush=True)
    print(HEADER, flush=True)
    rows = run(a.device, a.quick, a.repeats, a.groups)
    cmd = "python tools/bench_kernels.py " + " ".join(sys.argv[1:])
    if a.markdown:
        md = [
            f"Kernels vs torch references, {date.today()}, commit {info['commit']}, "
            f"{info.get('gpu', info['cpu'])} (torch {info['torch']}, taichi {info['taichi']}, warp {info['warp']}"
            f"{', CUDA ' + str(info.get('cuda')) + ', driver ' + info.get('driver', '') if 'gpu' in info else ''}); "
            f"`{cmd}`; medians of {a.repeats} runs; kernel bwd = median fwd+bwd - median fwd.",
            "",
            HEADER,
            *(_fmt_row(r) for r in rows),
            "",
        ]
        write_text(a.markdown, "\n".join(md))
    if a.json:
        write_json(a.json, {"machine": info, "rows": rows, "command": cmd})
    return 0


if __name__ == "__main__":
    from fastev.errors import run_reporting_errors

    sys.exit(run_reporting_errors("bench_kernels.py", main))
