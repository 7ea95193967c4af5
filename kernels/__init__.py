"""fastev_kernels: Taichi and Warp kernels for event-based neural rendering.

The distribution ``fastev-kernels`` (``pip install ./kernels`` from the fastev repository, whose folder
``kernels/`` it is), imported as ``fastev_kernels`` (the name avoids the unrelated PyPI distribution
``kernels``). This package never imports ``fastev``: another renderer can use it alone
(``fastev_kernels.examples.event_loss`` is one).

Every op is a public function with a private ``torch.autograd.Function`` and an
underscore-prefixed pure-torch reference beside it. ``with value_checks(False):`` skips the ops'
checks of input values (device reductions and a host sync per call) in hot loops;
``fastev_kernels.testing`` counts the ops' kernel launches, for tests.
"""

from .backend import KernelInputError, value_checks, value_checks_enabled

__all__ = ["KernelInputError", "value_checks", "value_checks_enabled"]
