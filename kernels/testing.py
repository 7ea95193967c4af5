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

__all__ = ["count_launches", "hash_cpu_backward", "HASH_CPU_BACKWARDS"]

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
