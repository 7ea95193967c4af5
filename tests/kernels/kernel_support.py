"""What the kernel tests share: the device they run on, and the tolerances that hold on both.

``FASTEV_TEST_DEVICE`` (``cpu``, the default, or ``cuda``) picks the device of every tensor the tests
hand to the ops, so the same tests check the CPU and the CUDA backends: one device per process, since
Taichi is initialised for one arch per process (``FASTEV_TEST_DEVICE=cuda python -m pytest tests/kernels``).
Where CUDA rounds differently (fused multiply-adds, atomics in another order), a test takes the
tolerance of its device from here, saying why. A test of a refusal asserts which argument it names
(:func:`refused`), not its wording, so that messages can be improved without breaking tests.
"""

from __future__ import annotations

import contextlib
import os

import pytest
import torch

from fastev_kernels import KernelInputError

DEVICE_NAMES = ("cpu", "cuda")
DEVICE_NAME = os.environ.get("FASTEV_TEST_DEVICE", "cpu")
DEVICE = torch.device(DEVICE_NAME if DEVICE_NAME in DEVICE_NAMES else "cpu")  # conftest refuses others
ON_CUDA = DEVICE.type == "cuda"


def close_scaled(
    actual: torch.Tensor, expected: torch.Tensor, rtol: float = 1e-4, atol_rel: float = 1e-5, name: str = ""
) -> float:
    """assert_close with an absolute tolerance of ``atol_rel`` times the reference's largest magnitude (at
    least 1): float32 sums of many terms (position gradients: terms of size ~resolution) err in proportion
    to their size, not to each entry's. Returns the largest difference."""
    scale = max(1.0, expected.abs().max().item()) if expected.numel() else 1.0
    torch.testing.assert_close(
        actual, expected, rtol=rtol, atol=atol_rel * scale, msg=(lambda m: f"{name}: {m}") if name else None
    )
    return (actual - expected).abs().max().item() if actual.numel() else 0.0


def no_further_than_float32(
    kernel: torch.Tensor,  # the kernel's float32 result
    ref32: torch.Tensor,  # the float32 torch reference's
    ref64: torch.Tensor,  # the float64 reference's (the yardstick)
    atol: float,
    name: str,
) -> float:
    """The kernel held to a float64 reference: no further from it than the float32 reference is, plus 10 %
    and ``atol``. For results where the float32 reference is no exact yardstick (it rounds p * res - cell
    before using it, which a GPU may fuse into one exact operation); returns the kernel's largest error."""
    err_kernel = (kernel.double() - ref64).abs().max().item()
    err_ref32 = (ref32.double() - ref64).abs().max().item()
    if not err_kernel <= 1.1 * err_ref32 + atol:
        raise AssertionError(
            f"{name}: kernel {err_kernel:.3g} from the float64 reference, the float32 reference {err_ref32:.3g}"
        )
    return err_kernel


@contextlib.contextmanager
def refused(argument: str):
    """``pytest.raises(KernelInputError)`` whose error must name ``argument`` (its ``.argument``, e.g.
    ``"rays_d"`` or ``"near, far"``), never its wording; a refusal of another argument fails, showing its
    message. Yields the ``ExceptionInfo``."""
    with pytest.raises(KernelInputError) as e:
        yield e
    assert e.value.argument == argument, f"refused {e.value.argument!r}, expected {argument!r}: {e.value}"
