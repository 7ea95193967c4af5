"""Launch plans for Taichi kernels: Taichi's per-call Python work done once per kind of arguments.

Calling a ``@ti.kernel`` rebuilds, in Python, on every call what the launch needs: the template
key of all arguments, each argument's type checks, two environment lookups and a numpy limit per
array. For the small kernels of a training step that work costs more host time than the launch
itself, and a GPU training step is bound by its host. :func:`planned` wraps a kernel so that the
first call for each kind of arguments (dtypes, dimensions, template values) goes through Taichi as
usual -- compiling, checking and launching -- and later calls of that kind launch from a plan made
then: one launch context and one setter per argument. Written by hand because Taichi has no public
fast-launch path for external (torch) arrays; ``FASTEV_TAICHI_PLANS=0`` turns the plans off (every
call through Taichi).

Plans are dropped when Taichi is initialised again (``ti.init``, ``ti.reset``). Kept on Taichi's own
path, call after call: tensors that require grad (Taichi gives them a ``.grad`` and passes it),
tensors on a device the arch does not run (Taichi copies them), numpy arrays and anything but
tensors and scalars, template values other than numbers, booleans and strings, and kernels with
returns, prints or argument kinds other than arrays, scalars and templates.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import torch

__all__ = ["planned", "plans_enabled"]

_ARRAY, _FLOAT, _INT, _UINT, _TEMPLATE = range(5)


def plans_enabled() -> bool:
    """Whether :func:`planned` kernels launch from plans (default) or through Taichi every call.

    Returns:
        False when ``FASTEV_TAICHI_PLANS=0``, else True.
    """
    return os.environ.get("FASTEV_TAICHI_PLANS", "1") != "0"


def _argument_kinds(primal) -> list[tuple[int, int]] | None:
    """Each parameter's kind and, for arrays, its element dimensions; None when one cannot be planned."""
    from taichi.lang.enums import AutodiffMode, Layout
    from taichi.lang.util import cook_dtype
    from taichi.types import ndarray_type, primitive_types, template
    from taichi.types.utils import is_signed

    if primal.return_type is not None or primal.has_print or primal.autodiff_mode != AutodiffMode.NONE:
        return None
    kinds = []
    for argument in primal.arguments:
        needed = argument.annotation
        if isinstance(needed, template):
            kinds.append((_TEMPLATE, 0))
        elif isinstance(needed, ndarray_type.NdarrayType):
            if needed.layout == Layout.SOA:
                return None
            element_dim = (
                0 if needed.dtype is None or id(needed.dtype) in primitive_types.type_ids else needed.dtype.ndim
            )
            kinds.append((_ARRAY, element_dim))
        elif id(needed) in primitive_types.real_type_ids:
            kinds.append((_FLOAT, 0))
        elif id(needed) in primitive_types.integer_type_ids:
            kinds.append((_INT if is_signed(cook_dtype(needed)) else _UINT, 0))
        else:
            return None
    return kinds


class _Plan:
    """One kind of arguments' launch: the compiled kernel and a setter per non-template argument."""

    __slots__ = ("kernel", "program", "config", "setters")

    def __init__(self, primal, kinds: list[tuple[int, int]], args: tuple):
        from taichi.lang import impl

        key = primal.ensure_compiled(*args)  # compiled by the ordinary call just made: a lookup
        self.kernel = primal.compiled_kernels[key]
        self.program = impl.get_runtime().prog
        self.config = self.program.config()  # a reference to the program's own config (the same object every call)
        self.setters = []
        slot = 0
        for position, (kind, element_dim) in enumerate(kinds):
            if kind != _TEMPLATE:
                self.setters.append(((slot,), position, kind, element_dim))
                slot += 1

    def launch(self, args: tuple) -> None:
        ctx = self.kernel.make_launch_context()
        for slot, position, kind, element_dim in self.setters:
            v = args[position]
            if kind == _ARRAY:
                if not v.is_contiguous():
                    raise ValueError(
                        "Non contiguous tensors are not supported, please call tensor.contiguous() before "
                        "passing it into taichi kernel."
                    )
                shape = v.shape[:-element_dim] if element_dim else v.shape  # a torch.Size is a tuple
                ctx.set_arg_external_array_with_shape(slot, v.data_ptr(), v.nbytes, shape, 0)
            elif kind == _FLOAT:
                ctx.set_arg_float(slot, float(v))
            elif kind == _INT:
                ctx.set_arg_int(slot, int(v))
            else:
                ctx.set_arg_uint(slot, int(v))
        # looked up at every launch, as Taichi does: the compiled kernel it returns is a reference into a cache
        # that later compilations may move (holding it across them crashed)
        program = self.program
        program.launch_kernel(program.compile_kernel(self.config, program.get_device_caps(), self.kernel), ctx)


_impl = None  # taichi.lang.impl, imported on the first launch


def _runtime():
    """Taichi's runtime object (its ``prog`` is replaced when Taichi is initialised again)."""
    global _impl
    if _impl is None:
        from taichi.lang import impl

        _impl = impl
    return _impl.get_runtime()  # looked up every call: ti.reset() replaces the runtime object


class _Planned:
    """A Taichi kernel called through launch plans (see the module's docstring)."""

    def __init__(self, kernel):
        self.kernel = kernel
        self.plans: dict[tuple, _Plan] = {}
        self._kinds: list[tuple[int, int]] | None = None
        self._program = None  # the Taichi program the plans were made in
        self.__name__ = getattr(kernel, "__name__", "kernel")
        self.__doc__ = getattr(kernel, "__doc__", None)

    def _key(self, args: tuple) -> tuple | None:
        """The plan's key for these arguments; None where only Taichi's own path may launch them."""
        kinds = self._kinds
        if len(args) != len(kinds):
            return None
        cuda = self._cuda
        key = []
        for v, (kind, _) in zip(args, kinds):
            if kind == _ARRAY:
                if type(v) is not torch.Tensor or v.requires_grad or v.is_cuda != cuda:
                    return None
                key.append((v.dtype, v.dim()))
            elif kind == _TEMPLATE:
                if not isinstance(v, (bool, int, float, str)):
                    return None  # a field, a list...: Taichi keys those its own way
                key.append(v)
            elif isinstance(v, torch.Tensor):
                return None
            else:
                key.append(type(v))
        return tuple(key)

    def __call__(self, *args) -> None:
        runtime = _runtime()
        if runtime.prog is not self._program:
            # Taichi was (re)initialised since the plans were made (ti.init / ti.reset): they launch
            # kernels of a program that is gone, so they are dropped and made again
            self.plans.clear()
            self._program = runtime.prog
            self._kinds = None if runtime.prog is None else _argument_kinds(self.kernel._primal)
            self._cuda = self._kinds is not None and str(runtime.prog.config().arch).endswith("cuda")
        key = self._key(args) if self._kinds is not None and plans_enabled() else None
        if key is not None:
            plan = self.plans.get(key)
            if plan is not None:
                plan.launch(args)
                return
        self.kernel(*args)
        if key is not None:
            self.plans[key] = _Plan(self.kernel._primal, self._kinds, args)


def planned(*kernels) -> Callable | tuple[Callable, ...]:
    """Wrap Taichi kernels so that they launch from cached plans (see the module's docstring).

    Args:
        *kernels: ``@ti.kernel`` functions (Taichi initialised before their first call).

    Returns:
        One callable for one kernel, else a tuple in the same order; each takes the kernel's
        arguments and returns None.
    """
    wrapped = tuple(_Planned(k) for k in kernels)
    return wrapped[0] if len(wrapped) == 1 else wrapped
