"""Plain data in object columns: the values a buffer file stores as JSON text.

An object column (``info`` values that are not arrays, ragged lists) may hold
any Python object while in memory, as the reference's do. A file holds it only
when every value is *plain data*: ``None``, bools, numbers (Python or NumPy
scalars), strings, and lists, tuples and dicts (with string keys) of these.
Each row is written as one JSON text, so nothing is pickled and loading runs
no code; tuples come back as lists and NumPy scalars as Python numbers.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np

__all__ = ["PLAIN", "decode", "encode", "first_unplain"]

# Nesting a file may declare; deeper JSON is refused rather than recursed into.
MAX_DEPTH = 64


def first_unplain(value: Any, depth: int = 0) -> Any:
    """The first part of ``value`` that is not plain data, or :data:`PLAIN` when it all is."""
    if value is None or isinstance(value, bool | int | float | str | np.bool_ | np.number):
        if isinstance(value, np.complexfloating | complex):
            return value
        return PLAIN
    if depth >= MAX_DEPTH:
        return value
    if isinstance(value, list | tuple):
        for item in value:
            bad = first_unplain(item, depth + 1)
            if bad is not PLAIN:
                return bad
        return PLAIN
    if isinstance(value, dict):
        for key, item in value.items():
            if not isinstance(key, str):
                return key
            bad = first_unplain(item, depth + 1)
            if bad is not PLAIN:
                return bad
        return PLAIN
    return value


class _Plain:
    """Marker returned by :func:`first_unplain` when everything is plain."""

    def __repr__(self) -> str:
        return "<plain>"


PLAIN: Any = _Plain()


def _default(value: Any) -> Any:
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.floating):
        return float(value)
    raise TypeError(f"value of type {type(value).__name__} is not plain data")


def encode(value: Any) -> str:
    """One plain value as JSON text (NaN and infinities included, as Python's json writes them)."""
    return json.dumps(value, default=_default, allow_nan=True, separators=(",", ":"))


def _constant(name: str) -> float:
    return {"NaN": math.nan, "Infinity": math.inf, "-Infinity": -math.inf}[name]


def decode(text: str) -> Any:
    """The value :func:`encode` wrote; ValueError for text that is not such JSON."""
    try:
        value = json.loads(text, parse_constant=_constant)
    except RecursionError:
        raise ValueError("JSON value nested too deeply") from None
    if first_unplain(value) is not PLAIN:
        raise ValueError("JSON value nested too deeply")
    return value
