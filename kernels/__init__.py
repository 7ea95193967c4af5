"""fastev_kernels: Taichi and Warp kernels for event-based neural rendering.

Installed under the import name ``fastev_kernels`` (the folder is ``kernels/`` in the fastev
repository; the name avoids the unrelated PyPI distribution ``kernels``). This package never
imports ``fastev``: another renderer can use it alone.

Every op is a public function with a private ``torch.autograd.Function`` and an
underscore-prefixed pure-torch reference beside it.
"""
from .backend import KernelInputError

__all__ = ["KernelInputError"]
