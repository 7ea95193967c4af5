"""error_support.input_error: passes only for an InputError naming the field (and input) asked for."""

from __future__ import annotations

import pytest

from error_support import input_error
from fastev.errors import InputError


def test_input_error_checks_the_field_and_the_input_not_the_wording():
    with input_error("t", where="rec/events.npz") as e:
        raise InputError("rec/events.npz", "t", "sorted timestamps", "t[1] < t[0]")
    assert e.value.got == "t[1] < t[0]"
    with input_error("t", where_ends="events.npz", where_has="rec/"):
        raise InputError("rec/events.npz", "t", "any wording")
    for asked in (dict(field="x"), dict(field="t", where="other.npz"), dict(field="t", where_ends=".h5")):
        with pytest.raises(AssertionError), input_error(**asked):
            raise InputError("rec/events.npz", "t", "sorted timestamps")
    with pytest.raises(pytest.fail.Exception), input_error("t"):
        pass
    with pytest.raises(ValueError, match="plain"), input_error("t"):
        raise ValueError("plain")  # another kind is not an InputError
