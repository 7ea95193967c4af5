"""Hooks for tests and profiling: count the ops' kernel launches, pick the hash encoding's CPU backward.

Nothing here is needed to use the ops, and both hooks are off unless a ``with`` block turns them on
(then the ops pay one empty-list check per launch). They are process-wide: launches from every
thread count, and a forced backward holds for every thread, so use them from one thread at a time.

- :func:`count_launches` proves that a kernel ran (and that ``FASTEV_KERNELS_REFERENCE=1`` made the
  torch reference run instead): inside the block, every Taichi or Warp launch of an op adds one to
  its entry, named ``"op.pass"``:

  ========================================  =====================================================
  ``hash_encode.forward``                    the encoding
  ``hash_encode.backward``                   its backward, whichever kernel
  ``hash_encode.backward_by_level``          the CPU's table-only backward, one task per level
  ``composite.forward``, ``.backward``       volume compositing
  ``march_rays.count``, ``.write``           marching: the pass that counts samples, the one that
                                             writes them (none when there are no samples)
  ``open_along_rays.walk``                   the occupancy grid's ray walk
  ``patch_gradient.forward``, ``.backward``  patch finite differences
  ``warp_events.forward``, ``.backward``     event warping (one per call, however many CPU threads)
  ========================================  =====================================================

- :func:`count_host_syncs` counts the torch calls in the block that make the host wait for the device
  when their tensor is on a GPU: values read on the host (``.item()``, ``bool()``, ``int()``, ``float()``,
  ``.tolist()``), copies to the host (``.cpu()``, ``.numpy()``), shapes that depend on values (a boolean
  mask's indexing, ``nonzero``, ``unique``, ``repeat_interleave`` without ``output_size``) and copies to a
  device (``.to(device)``, ``torch.as_tensor(..., device=...)``). It counts them on any device, so a CPU run
  counts what a GPU run of the same code would pay (and over-counts tensors that stay on the host there).

- :func:`hash_cpu_backward` forces the CPU's table-only backward of ``hash_encode`` to the atomic
  kernel that CUDA runs (``"atomic"``) instead of its default, one task per level (``"by_level"``),
  so both can be tested and timed on one machine. Positions that need a gradient, and CUDA, always
  take the atomic kernel.

Example::

    >>> import torch
    >>> from fastev_kernels import testing
    >>> from fastev_kernels.hash_encoding import hash_encode
    >>> table = torch.zeros(2, 2**6, 2, requires_grad=True)
    >>> res = torch.tensor([2, 8], dtype=torch.int32)
    >>> with testing.count_launches() as launches, testing.hash_cpu_backward("atomic"):
    ...     hash_encode(torch.rand(4, 3), table, res).sum().backward()
    >>> launches["hash_encode.forward"], launches["hash_encode.backward"], launches["hash_encode.backward_by_level"]
    (1, 1, 0)
"""

import collections
import contextlib

import torch
from torch.overrides import TorchFunctionMode

__all__ = ["count_launches", "count_host_syncs", "hash_cpu_backward", "HASH_CPU_BACKWARDS", "SYNC_KINDS"]

SYNC_KINDS = ("read", "to host", "value shape", "to device")  # the keys of count_host_syncs' Counter
_SCALAR_READS = {"__bool__", "item", "__int__", "__float__", "__index__", "tolist"}
_HOST_COPIES = {"cpu", "numpy"}
_VALUE_SHAPES = {"nonzero", "masked_select", "unique", "unique_consecutive", "argwhere"}

HASH_CPU_BACKWARDS = ("by_level", "atomic")

_counters: tuple = ()  # the Counters of the open count_launches blocks (rebound, never changed in place)
_hash_cpu_backward = "by_level"


@contextlib.contextmanager
def count_launches():
    """Count the ops' kernel launches in the ``with`` block. Nestable: each open block counts every launch.

    Yields:
        A :class:`collections.Counter` keyed ``"op.pass"`` (the names in the module docstring; absent keys
        read 0), counting the launches of every thread until the block ends.
    """
    global _counters
    counter = collections.Counter()
    _counters = _counters + (counter,)
    try:
        yield counter
    finally:
        _counters = tuple(c for c in _counters if c is not counter)


def _bool_index(args) -> bool:
    """Whether a __getitem__ / __setitem__ index holds a bool tensor (its result's shape depends on values)."""
    idx = args[1] if len(args) > 1 else None
    parts = idx if isinstance(idx, tuple) else (idx,)
    return any(isinstance(p, torch.Tensor) and p.dtype == torch.bool for p in parts)


def _sync_kind(func, args, kwargs) -> str | None:
    """The :data:`SYNC_KINDS` entry of one torch call, or None for a call that needs no host sync."""
    name = getattr(func, "__name__", "")
    if name in _SCALAR_READS:
        return "read"
    if name in _HOST_COPIES:
        return "to host"
    if name in _VALUE_SHAPES or (name in ("__getitem__", "__setitem__") and _bool_index(args)):
        return "value shape"
    if name == "repeat_interleave":
        repeats = args[1] if len(args) > 1 else kwargs.get("repeats")
        return "value shape" if isinstance(repeats, torch.Tensor) and kwargs.get("output_size") is None else None
    if name == "to" and any(isinstance(a, (torch.device, str)) for a in (*args[1:], kwargs.get("device"))):
        return "to device"
    if name == "as_tensor" and kwargs.get("device") is not None:
        return "to device"
    return None


class _SyncCounter(TorchFunctionMode):
    def __init__(self, counter: collections.Counter):
        super().__init__()
        self.counter = counter

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        kind = _sync_kind(func, args, kwargs)
        if kind is not None:
            self.counter[kind] += 1
        return func(*args, **kwargs)


@contextlib.contextmanager
def count_host_syncs():
    """Count the torch calls in the ``with`` block that make the host wait for the device (module docstring).

    Counts this thread's Python-level torch calls (a torch function mode), nestable: each open block counts
    every call. Kernel launches are :func:`count_launches`' business.

    Yields:
        A :class:`collections.Counter` keyed by :data:`SYNC_KINDS` (absent keys read 0).

    Example::

        >>> import torch
        >>> from fastev_kernels import testing
        >>> x = torch.arange(4.0)
        >>> with testing.count_host_syncs() as syncs:
        ...     _ = float(x.sum()), x[x > 1], x.to("cpu"), x * 2
        >>> syncs["read"], syncs["value shape"], syncs["to device"]
        (1, 1, 1)
    """
    counter = collections.Counter()
    with _SyncCounter(counter):
        yield counter


@contextlib.contextmanager
def hash_cpu_backward(kind: str):
    """Run the CPU's table-only backward of ``hash_encode`` as ``kind`` (one of
    :data:`HASH_CPU_BACKWARDS`) in the ``with`` block; the previous choice comes back on exit.

    Args:
        kind: ``"by_level"`` (the default: one task per level) or ``"atomic"`` (the kernel CUDA runs).

    Yields:
        Nothing; the choice holds for every thread until the block ends.

    Raises:
        ValueError: for a ``kind`` not in :data:`HASH_CPU_BACKWARDS`.
    """
    global _hash_cpu_backward
    if kind not in HASH_CPU_BACKWARDS:
        raise ValueError(f"kind: expected one of {HASH_CPU_BACKWARDS}, got {kind!r}")
    previous, _hash_cpu_backward = _hash_cpu_backward, kind
    try:
        yield
    finally:
        _hash_cpu_backward = previous


def note_launch(name: str) -> None:
    """Called by the ops after each kernel launch (``name``: ``"op.pass"``)."""
    for counter in _counters:
        counter[name] += 1


def hash_cpu_backward_by_level() -> bool:
    """Whether the CPU's table-only backward of ``hash_encode`` takes one task per level (the default)."""
    return _hash_cpu_backward == "by_level"
