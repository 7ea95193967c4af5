"""Backend selection shared by every kernel in this package.

Taichi and Warp are initialised lazily, the first time a kernel runs, on the arch that matches
the device of the tensors handed to it (``cpu`` tensors -> ``ti.cpu`` / Warp ``cpu``; ``cuda``
tensors -> ``ti.cuda`` / Warp ``cuda``). Nothing is initialised at import time.

Taichi can only be initialised for one arch per process: a later call with tensors on another
device raises a clear error instead of silently copying between host and device (the Taichi
trap described in DESIGN.md section 2).
"""
from __future__ import annotations

import contextlib
import functools
import numbers
import os
import sys
import threading

import torch

__all__ = [
    "KernelInputError",
    "ensure_taichi",
    "ensure_warp",
    "taichi_arch_name",
    "check_tensor",
    "force_reference",
    "first_order_backward",
    "check_values",
    "check_int",
]

_lock = threading.Lock()
_taichi_device: str | None = None
_warp_ready = False


class KernelInputError(ValueError):
    """An argument handed to a kernel has the wrong device, dtype, shape or layout."""


def force_reference() -> bool:
    """True when ``FASTEV_KERNELS_REFERENCE=1``: public ops then run their torch reference.

    Meant for debugging and for comparing against the kernels; never the default.
    """
    return os.environ.get("FASTEV_KERNELS_REFERENCE", "0") == "1"


def first_order_backward(op: str):
    """Decorator for the ``backward`` of a kernel's autograd Function: first derivatives only.

    A kernel's backward builds no autograd graph, so a backward asked for one (``create_graph=True``,
    e.g. a penalty on the gradient of an encoding with respect to its positions) would hand back
    gradients whose own derivatives are silently zero -- torch's ``once_differentiable`` only raises
    when a gradient flowing in requires grad. This raises instead, naming ``op`` and the way out (its
    torch reference, ``FASTEV_KERNELS_REFERENCE=1``); an ordinary backward runs under ``no_grad``.
    """
    def wrap(fn):
        @functools.wraps(fn)
        def backward(ctx, *grads):
            if torch.is_grad_enabled():
                raise RuntimeError(
                    f"{op}: the kernel has first derivatives only, and this backward was asked to build "
                    "a graph for second ones (create_graph=True); set FASTEV_KERNELS_REFERENCE=1 to run "
                    "the torch reference, which has them")
            with torch.no_grad():
                return fn(ctx, *grads)
        return backward
    return wrap


def check_int(name: str, v, low: int, high: int | None = None) -> int:
    """``v`` as an int when it is an integer (numpy's too, never a bool) in [low, high] (``high`` None: no
    upper bound); else a :class:`KernelInputError` naming ``name``."""
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < low or (high is not None and v > high):
        bound = f"in [{low}, {high}]" if high is not None else f">= {low}"
        raise KernelInputError(f"{name}: expected an integer {bound}, got {v!r}")
    return int(v)


def check_values(*checks: tuple[torch.Tensor, str | None]) -> list[bool]:
    """Raise :class:`KernelInputError` with the message of the first ``(bad, message)`` whose ``bad``
    (a 0-d bool tensor: "some value is wrong") is true; a ``None`` message only reports its flag. All
    flags come to the host in one transfer, so an op's value checks cost one synchronisation of a CUDA
    stream, not one each. Returns the flags."""
    if not checks:
        return []
    flags = torch.stack([bad.reshape(()) for bad, _ in checks]).tolist()
    for flag, (_, message) in zip(flags, checks):
        if flag and message is not None:
            raise KernelInputError(message)
    return flags


def ensure_taichi(device: torch.device) -> None:
    """Initialise Taichi once, on the arch that matches ``device`` (cpu or cuda)."""
    global _taichi_device
    kind = torch.device(device).type
    if kind not in ("cpu", "cuda"):
        raise KernelInputError(f"Taichi kernels run on cpu or cuda tensors, got device {device}")
    with _lock:
        if _taichi_device is None:
            # Taichi prints its banner on stdout; keep stdout for the program's own output
            with contextlib.redirect_stdout(sys.stderr):
                import taichi as ti

                arch = ti.cuda if kind == "cuda" else ti.cpu
                # offline cache keeps compiled kernels across processes (fast test start-up)
                extra = {"device_memory_GB": 1.0} if kind == "cuda" else {}
                ti.init(arch=arch, default_fp=ti.f32, default_ip=ti.i32, offline_cache=True,
                        log_level=ti.WARN, **extra)
            _taichi_device = kind
        elif _taichi_device != kind:
            raise KernelInputError(
                f"Taichi was initialised for {_taichi_device} tensors in this process; got a {kind} "
                "tensor. Keep all tensors given to fastev_kernels on one device per process.")


def taichi_arch_name() -> str | None:
    """'cpu' or 'cuda' once Taichi is initialised, else None."""
    return _taichi_device


def ensure_warp() -> None:
    """Initialise Warp once (quietly). Warp serves cpu and cuda devices from one init."""
    global _warp_ready
    with _lock:
        if not _warp_ready:
            import warp as wp

            wp.config.log_level = wp.LOG_WARNING  # no banner or module-load lines on stdout
            wp.init()
            _warp_ready = True


def check_tensor(name: str, t: torch.Tensor, *, dtype: torch.dtype | tuple[torch.dtype, ...] | None = None,
                 shape: tuple[int | None, ...] | None = None, device: torch.device | None = None) -> None:
    """Raise :class:`KernelInputError` naming ``name`` unless ``t`` matches.

    ``shape`` entries that are ``None`` match any size. Non-contiguous tensors are refused
    (Taichi and Warp read raw memory).
    """
    if not isinstance(t, torch.Tensor):
        raise KernelInputError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if dtype is not None:
        allowed = dtype if isinstance(dtype, tuple) else (dtype,)
        if t.dtype not in allowed:
            raise KernelInputError(f"{name}: expected dtype {' or '.join(map(str, allowed))}, got {t.dtype}")
    if shape is not None:
        ok = t.dim() == len(shape) and all(s is None or s == d for s, d in zip(shape, t.shape))
        if not ok:
            want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
            raise KernelInputError(f"{name}: expected shape {want}, got {list(t.shape)}")
    if device is not None and t.device != torch.device(device):
        raise KernelInputError(f"{name}: expected a tensor on {device}, got {t.device}")
    if not t.is_contiguous():
        raise KernelInputError(f"{name}: expected a contiguous tensor (call .contiguous())")
