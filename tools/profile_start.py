#!/usr/bin/env python3
"""Where a new process's start goes, part by part, before its first training step.

    python tools/profile_start.py [--device cuda]

Run it in a fresh process (it times imports, so a second run in the same interpreter means nothing).
Each part is timed alone, in the order a `fastev train` pays for them: importing torch, the device's
context (CUDA's, on a GPU), fastev's own imports (the command line's parser imports every command), Warp's
and Taichi's initialisation on the device, and the first hash encoding (its kernels compiled, or read from
Taichi's offline cache when a run before filled it). Prints seconds per part and their sum.
"""

from __future__ import annotations

import argparse
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default=None, help="cuda or cpu (default: cuda where available)")
    args = ap.parse_args(argv)
    marks = [("launch", time.perf_counter())]

    def mark(name: str) -> None:
        marks.append((name, time.perf_counter()))

    import torch

    mark("import torch")
    device = torch.device(args.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    torch.empty(1, device=device)
    sync()
    mark(f"{device.type} context")
    from fastev.cli import build_parser

    build_parser()
    mark("fastev imports (parser)")
    from fastev_kernels.backend import ensure_taichi, ensure_warp

    ensure_warp()
    mark("Warp init")
    ensure_taichi(device)
    mark("Taichi init")
    from fastev_kernels.hash_encoding import HashGridEncoding

    encoding = HashGridEncoding().to(device)
    encoding(torch.rand(1000, 3, device=device))
    sync()
    mark("first hash encoding (compile or cache)")
    for (_, before), (name, at) in zip(marks, marks[1:]):
        print(f"{name:40s} {at - before:6.2f} s")
    print(f"{'total':40s} {marks[-1][1] - marks[0][1]:6.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
