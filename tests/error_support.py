"""What fastev's tests of refusals share: the error's kind and the field (and input) it names, never its
wording, so that messages can be improved without breaking tests."""

from __future__ import annotations

import contextlib

import pytest

from fastev.errors import InputError


@contextlib.contextmanager
def input_error(field: str, *, where: str | None = None, where_ends: str | None = None, where_has: str | None = None):
    """``pytest.raises(InputError)`` whose error must name ``field`` exactly (its ``.field``) and, when given,
    the input: ``.where`` equal to ``where``, ending with ``where_ends`` or containing ``where_has``. An
    error naming another field or input fails, showing its message. Yields the ``ExceptionInfo``."""
    with pytest.raises(InputError) as e:
        yield e
    err = e.value
    assert err.field == field, f"refused field {err.field!r}, expected {field!r}: {err}"
    if where is not None:
        assert err.where == where, f"refused input {err.where!r}, expected {where!r}: {err}"
    if where_ends is not None:
        assert (err.where or "").endswith(where_ends), f"refused input {err.where!r}, expected …{where_ends}: {err}"
    if where_has is not None:
        assert where_has in (err.where or ""), f"refused input {err.where!r}, expected one with {where_has!r}: {err}"
