"""The device of the kernel tests (kernel_support.DEVICE, from FASTEV_TEST_DEVICE): refused when unknown,
every test skipped (with the reason) on cuda without a CUDA device, and ``cpu_only`` tests skipped on cuda."""

from __future__ import annotations

import pytest
import torch

from kernel_support import DEVICE, DEVICE_NAME, DEVICE_NAMES, ON_CUDA


def pytest_configure(config):
    if DEVICE_NAME not in DEVICE_NAMES:
        raise pytest.UsageError(f"FASTEV_TEST_DEVICE: expected one of {DEVICE_NAMES}, got {DEVICE_NAME!r}")
    config.addinivalue_line(
        "markers", "cpu_only(reason): a kernel test of the CPU backend alone (skipped with FASTEV_TEST_DEVICE=cuda)"
    )


@pytest.fixture(scope="session", autouse=True)
def taichi_on_the_test_device():
    """Taichi initialised for the test device first: a test that hands a CPU tensor to a Taichi op in a
    cuda run then fails alone, naming the device, instead of initialising Taichi for the CPU under the
    tests after it."""
    if not ON_CUDA or torch.cuda.is_available():
        from fastev_kernels.backend import ensure_taichi

        ensure_taichi(DEVICE)


@pytest.fixture(autouse=True)
def kernel_device(request):
    """Skips a test that cannot run on this process's device; else the device (also kernel_support.DEVICE)."""
    if ON_CUDA and not torch.cuda.is_available():
        pytest.skip("FASTEV_TEST_DEVICE=cuda, but torch sees no CUDA device")
    marker = request.node.get_closest_marker("cpu_only")
    if ON_CUDA and marker is not None:
        pytest.skip(f"CPU only: {marker.args[0] if marker.args else 'the CPU backend'}")
    return DEVICE
