"""fastev_kernels: Taichi and Warp kernels for event-based neural rendering.

Installed under the import name ``fastev_kernels`` (the folder is ``kernels/`` in the fastev
repository; the name avoids the unrelated PyPI distribution ``kernels``). This package never
imports ``fastev``: another renderer can use it alone.

Every op is a public function with a private ``torch.autograd.Function`` and an
underscore-prefixed pure-torch reference beside it. ``with value_checks(False):`` skips the ops'
checks of input values (device reductions and a host sync per call) in hot loops.
"""
from .backend import KernelInputError, value_checks, value_checks_enabled

__all__ = ["KernelInputError", "value_checks", "value_checks_enabled"]
