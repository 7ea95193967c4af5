"""Backend selection shared by every kernel in this package.

Taichi and Warp are initialised lazily, the first time a kernel runs, on the arch that matches
the device of the tensors handed to it (``cpu`` tensors -> ``ti.cpu`` / Warp ``cpu``; ``cuda``
tensors -> ``ti.cuda`` / Warp ``cuda``). Nothing is initialised at import time.

Taichi can only be initialised for one arch per process: a later call with tensors on another
device raises a clear error instead of silently copying between host and device (the Taichi
trap described in DESIGN.md section 2).
"""
# no `from __future__ import annotations`: Taichi reads the annotations of taichi_nonfinite_row's function

import contextlib
import functools
import numbers
import os
import re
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
    "fetch_checked",
    "check_int",
    "value_checks",
    "value_checks_enabled",
    "taichi_nonfinite_row",
    "F32_INF_BITS",
    "F32_NAN_BITS",
]

_lock = threading.Lock()
_taichi_device: str | None = None
_warp_ready = False
_switch = threading.local()  # .enabled: this thread's value_checks state (absent: the default, on)


# "ARGUMENT: expected ...": one name or several, comma-separated (``near, far``, ``grid.bitfield``, ``patch_grid[0]``)
_ARGUMENT = re.compile(r"([A-Za-z_][\w.\[\]]*(?:, [A-Za-z_][\w.\[\]]*)*): expected ")


class KernelInputError(ValueError):
    """An argument handed to a kernel has the wrong device, dtype, shape or layout.

    Also raised for a wrong value when the value checks are on (:func:`value_checks`). A
    ``ValueError``: its message names the argument and what was expected, as
    ``"ARGUMENT: expected ..., got ..."``; ``argument`` holds that name for code (and tests) that
    ask which argument was refused without reading the wording.

    Args:
        message: the error's text, starting with the argument(s) it names and ``": expected "``
            (e.g. ``"rays_d: expected unit directions ..."``, ``"near, far: expected 0 <= near <= far ..."``).

    Attributes:
        argument: the argument(s) the message names, as it writes them (``"rays_d"``, ``"near, far"``).

    Raises:
        TypeError: for a message that does not start ``"ARGUMENT: expected "`` (a bug of the raise site).
    """

    def __init__(self, message: str):
        named = _ARGUMENT.match(message) if isinstance(message, str) else None
        if named is None:
            raise TypeError(f"KernelInputError: expected a message 'ARGUMENT: expected ...', got {message!r}")
        self.argument = named.group(1)
        super().__init__(message)


def force_reference() -> bool:
    """Whether the public ops run their torch reference instead of the kernels.

    Meant for debugging and for comparing against the kernels; never the default.

    Returns:
        True when ``FASTEV_KERNELS_REFERENCE=1``: public ops then run their torch reference.
    """
    return os.environ.get("FASTEV_KERNELS_REFERENCE", "0") == "1"


def first_order_backward(op: str):
    """Decorator for the ``backward`` of a kernel's autograd Function: first derivatives only.

    A kernel's backward builds no autograd graph, so a backward asked for one (``create_graph=True``,
    e.g. a penalty on the gradient of an encoding with respect to its positions) would hand back
    gradients whose own derivatives are silently zero -- torch's ``once_differentiable`` only raises
    when a gradient flowing in requires grad. This raises instead, naming ``op`` and the way out (its
    torch reference, ``FASTEV_KERNELS_REFERENCE=1``); an ordinary backward runs under ``no_grad``.

    Args:
        op: the op's name, as the error message gives it (e.g. ``"hash_encode"``).

    Returns:
        A decorator for ``backward(ctx, *grads)``: the wrapped backward raises ``RuntimeError`` when
        called with grad mode on (``create_graph=True``), else runs under ``torch.no_grad()``.
    """

    def wrap(fn):
        @functools.wraps(fn)
        def backward(ctx, *grads):
            if torch.is_grad_enabled():
                raise RuntimeError(
                    f"{op}: the kernel has first derivatives only, and this backward was asked to build "
                    "a graph for second ones (create_graph=True); set FASTEV_KERNELS_REFERENCE=1 to run "
                    "the torch reference, which has them"
                )
            return fn(ctx, *grads)  # grad mode is off here already: no torch.no_grad() block needed

        return backward

    return wrap


def detached(t: torch.Tensor) -> torch.Tensor:
    """``t.detach()``, or ``t`` itself where it needs no grad (the same tensor data, one torch call less).

    Args:
        t: a tensor handed to a kernel (kernels read raw memory: no autograd history is wanted).

    Returns:
        A tensor of ``t``'s data that does not require grad.
    """
    return t.detach() if t.requires_grad else t


def check_int(name: str, v, low: int, high: int | None = None) -> int:
    """Check a scalar integer argument of an op (host-side, no tensor involved).

    Args:
        name: the argument's name, for the error message.
        v: the value: a Python or numpy integer (never a bool).
        low: smallest value allowed.
        high: largest value allowed; None: no upper bound.

    Returns:
        ``v`` as an int when it is an integer (numpy's too, never a bool) in [low, high].

    Raises:
        KernelInputError: naming ``name``, when ``v`` is not such an integer.
    """
    if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < low or (high is not None and v > high):
        bound = f"in [{low}, {high}]" if high is not None else f">= {low}"
        raise KernelInputError(f"{name}: expected an integer {bound}, got {v!r}")
    return int(v)


def value_checks_enabled() -> bool:
    """Whether the ops check the values of their inputs in this thread (see :func:`value_checks`).

    Returns:
        True unless a :func:`value_checks` block of this thread turned the checks off.
    """
    return getattr(_switch, "enabled", True)


@contextlib.contextmanager
def value_checks(enabled: bool):
    """Turn the ops' value checks on or off in this thread for the ``with`` block (default: on).

    Skipped when off: the value checks, i.e. the device reductions over the inputs (finite
    positions and rays, unit directions, jitter in [0, 1), densities >= 0, ordered intervals,
    packed ranges inside the samples, window ids in range, finite vote weights, mask weights >= 0)
    and the one host synchronisation per op call that brings their flags back. They are not even
    launched. What always runs: the dtype, shape, device and contiguity checks of the tensors and
    the checks of scalar arguments (host-side, free), and the range check of ``hash_encode``'s
    ``resolutions`` (a kernel cannot clamp a resolution cheaply; it is cached per tensor and
    version, so a module's buffer is reduced once).

    With the checks off no op reads or writes out of bounds or loops unbounded; a bad value gives
    the defined result its op documents (e.g. a NaN position: NaN features; a ray with a NaN or a
    jitter outside [0, 1): no samples; a packed range outside the samples: clamped; an event of no
    window: no vote), and purely numeric ones (negative densities, NaN weights) give whatever the
    arithmetic gives. A training loop that turns them off should watch its loss for NaN.

    Nestable; the previous state comes back on exit, also after an exception. The state is per
    thread: other threads keep theirs.

    Args:
        enabled: True runs the value checks in the block, False skips them.

    Yields:
        Nothing (``with value_checks(False):`` binds no name); the switch holds until the block ends.

    Example::

        >>> with value_checks(False):
        ...     value_checks_enabled()
        False
        >>> value_checks_enabled()
        True
    """
    previous = value_checks_enabled()
    _switch.enabled = bool(enabled)
    try:
        yield
    finally:
        _switch.enabled = previous


def check_values(*checks: tuple[torch.Tensor, str | None]) -> list[bool]:
    """Raise :class:`KernelInputError` with the message of the first ``(bad, message)`` whose ``bad``
    (a 0-d bool tensor: "some value is wrong") is true; a ``None`` message only reports its flag. All
    flags come to the host in one transfer, so an op's value checks cost one synchronisation of a CUDA
    stream, not one each.

    Value checks are optional (:func:`value_checks`): a caller builds the flags only under ``if
    value_checks_enabled():``, so that with the checks off no reduction is launched either.

    Args:
        *checks: ``(bad, message)`` pairs: ``bad`` a 0-d (or one-element) bool tensor on the op's device,
            ``message`` the error's text, or None for a flag the caller only wants to read.

    Returns:
        The flags, one bool per check, in order (``[]`` for no checks).

    Raises:
        KernelInputError: with the message of the first true flag that has one.
    """
    if not checks:
        return []
    flags = torch.stack([bad.reshape(()) for bad, _ in checks]).tolist()
    for flag, (_, message) in zip(flags, checks):
        if flag and message is not None:
            raise KernelInputError(message)
    return flags


def fetch_checked(value: torch.Tensor, *checks: tuple[torch.Tensor, str | None]) -> int:
    """``int(value)`` of a 0-d integer tensor that an op needs on the host anyway (e.g. a packed size),
    brought there in the one transfer that also reads the flags of ``checks``: then the value checks cost
    no synchronisation of their own. Raises as :func:`check_values` does (before returning).

    Args:
        value: 0-d (or one-element) integer tensor on the op's device.
        *checks: ``(bad, message)`` pairs, as :func:`check_values` takes them.

    Returns:
        ``int(value)``.

    Raises:
        KernelInputError: with the message of the first true flag that has one.
    """
    if not checks:
        return int(value.item())  # the same one transfer, without the stack
    got = torch.stack([value.reshape(()).to(torch.int64)] + [bad.reshape(()).to(torch.int64) for bad, _ in checks])
    first, *flags = got.tolist()
    for flag, (_, message) in zip(flags, checks):
        if flag and message is not None:
            raise KernelInputError(message)
    return first


F32_INF_BITS = 0x7F800000  # float32 exponent bits: |x|'s bits >= this <=> x is NaN or +-inf
F32_NAN_BITS = 0x7FC00000  # a quiet float32 NaN


@functools.cache
def taichi_nonfinite_row():
    """Taichi function ``nonfinite_row(a, i, n)``: whether one of ``a[i, 0:n]`` (float32) is NaN or
    infinite, tested on the float bits, which fast math cannot fold away as it may ``x != x``. Shared by
    the kernels that must not let such a value index memory or steer a loop (built on first use, so that
    Taichi is imported only when a kernel runs).

    Returns:
        The ``@ti.func`` ``nonfinite_row(a, i, n)`` (``a`` a 2-D float32 ndarray, ``i`` its row, ``n`` a
        compile-time column count), for use inside Taichi kernels only; cached: the same one every call.
    """
    import taichi as ti

    @ti.func
    def nonfinite_row(a: ti.template(), i, n: ti.template()):
        m = 0
        for q in ti.static(range(n)):
            m = ti.max(m, ti.bit_cast(a[i, q], ti.i32) & 0x7FFFFFFF)
        return m >= F32_INF_BITS

    return nonfinite_row


def ensure_taichi(device: torch.device) -> None:
    """Initialise Taichi once, on the arch that matches ``device`` (cpu or cuda).

    Args:
        device: the device of the tensors a kernel is about to read (``torch.device`` or its name).

    Raises:
        KernelInputError: for a device other than cpu or cuda, or when Taichi was already initialised
            for the other one in this process (one arch per process).
    """
    global _taichi_device
    if _taichi_device is not None and getattr(device, "type", None) == _taichi_device:
        return  # the common case, once initialised: no lock, no torch.device()
    kind = torch.device(device).type
    if kind not in ("cpu", "cuda"):
        raise KernelInputError(f"device: expected cpu or cuda tensors (Taichi kernels run on those), got {device}")
    with _lock:
        if _taichi_device is None:
            # Taichi prints its banner on stdout; keep stdout for the program's own output. With stdout
            # redirected at its import, Taichi would take the process for a notebook and wrap every launch
            os.environ.setdefault("TI_ENABLE_PYBUF", "0")
            with contextlib.redirect_stdout(sys.stderr):
                import taichi as ti

                arch = ti.cuda if kind == "cuda" else ti.cpu
                # offline cache keeps compiled kernels across processes (fast test start-up)
                extra = {"device_memory_GB": 1.0} if kind == "cuda" else {}
                ti.init(arch=arch, default_fp=ti.f32, default_ip=ti.i32, offline_cache=True, log_level=ti.WARN, **extra)
            _taichi_device = kind
        elif _taichi_device != kind:
            raise KernelInputError(
                f"device: expected {_taichi_device} tensors (Taichi was initialised for them in this process), "
                f"got a {kind} tensor. Keep all tensors given to fastev_kernels on one device per process."
            )


def taichi_arch_name() -> str | None:
    """The arch Taichi was initialised for in this process.

    Returns:
        'cpu' or 'cuda' once Taichi is initialised, else None.
    """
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


def check_tensor(
    name: str,
    t: torch.Tensor,
    *,
    dtype: torch.dtype | tuple[torch.dtype, ...] | None = None,
    shape: tuple[int | None, ...] | None = None,
    device: torch.device | None = None,
) -> None:
    """Raise :class:`KernelInputError` naming ``name`` unless ``t`` matches.

    ``shape`` entries that are ``None`` match any size. Non-contiguous tensors are refused
    (Taichi and Warp read raw memory).

    Args:
        name: the argument's name, for the error message.
        t: the tensor to check (anything else is refused).
        dtype: the dtype, or a tuple of allowed dtypes; None: any.
        shape: the sizes per dimension (``None`` entries: any size); None: any shape.
        device: the device ``t`` must be on; None: any.

    Raises:
        KernelInputError: naming ``name``, for a non-tensor or a wrong dtype, shape, device or layout.
    """
    # runs on every op call: plain comparisons first, the messages built only on failure
    if not isinstance(t, torch.Tensor):
        raise KernelInputError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if dtype is not None and t.dtype is not dtype:
        allowed = dtype if isinstance(dtype, tuple) else (dtype,)
        if t.dtype not in allowed:
            raise KernelInputError(f"{name}: expected dtype {' or '.join(map(str, allowed))}, got {t.dtype}")
    if shape is not None:
        sizes = t.shape
        ok = len(sizes) == len(shape)
        if ok:
            for s, d in zip(shape, sizes):
                if s is not None and s != d:
                    ok = False
                    break
        if not ok:
            want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
            raise KernelInputError(f"{name}: expected shape {want}, got {list(t.shape)}")
    if device is not None and t.device != (device if type(device) is torch.device else torch.device(device)):
        raise KernelInputError(f"{name}: expected a tensor on {device}, got {t.device}")
    if not t.is_contiguous():
        raise KernelInputError(f"{name}: expected a contiguous tensor (call .contiguous())")
