"""Comparing whole buffer states (``buf.state_dict()``) in tests."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np


def assert_states_equal(a: Mapping[str, Any], b: Mapping[str, Any], path: str = "") -> None:
    """Same keys everywhere, and equal arrays (dtype included) and values at every leaf."""
    assert sorted(a) == sorted(b), f"{path or 'state'}: keys {sorted(a)} != {sorted(b)}"
    for key, value in a.items():
        where = f"{path}/{key}"
        other = b[key]
        if isinstance(value, Mapping):
            assert isinstance(other, Mapping), where
            assert_states_equal(value, other, where)
        elif isinstance(value, np.ndarray):
            assert isinstance(other, np.ndarray) and value.dtype == other.dtype, where
            np.testing.assert_array_equal(value, other, err_msg=where)
        else:
            assert value == other, f"{where}: {value!r} != {other!r}"
