"""Checks and conversions of what callers hand to ``add`` and the constructors."""

from __future__ import annotations

from typing import Any

import numpy as np

from replaybuf._storage import as_leaf
from replaybuf.batch import Batch

_FLAG_KINDS = frozenset("biu")
_NESTED_DEFAULTS = ("info", "policy")


def positive_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if value < 1:
        raise ValueError(f"{name} must be at least 1, got {value}")
    return int(value)


_BOOL = np.dtype(bool)


def flag(value: Any, key: str) -> bool:
    kind = type(value)
    if kind is bool:
        return bool(value)
    if kind is np.ndarray and value.dtype is _BOOL and value.shape == ():
        return bool(value)
    arr = as_leaf(value, key)
    if arr.shape != ():
        raise ValueError(f"key '{key}' must be one flag per transition, got shape {arr.shape}")
    if arr.dtype.kind not in _FLAG_KINDS:
        raise TypeError(f"key '{key}' must be a bool, got dtype {arr.dtype}")
    return bool(arr)


def flags(value: Any, key: str, rows: int) -> np.ndarray:
    if type(value) is np.ndarray and value.dtype is _BOOL and value.shape == (rows,):
        return value
    arr = as_leaf(value, key)
    if arr.shape != (rows,):
        raise ValueError(f"key '{key}' must have shape ({rows},), got {arr.shape}")
    if arr.dtype.kind not in _FLAG_KINDS:
        raise TypeError(f"key '{key}' must hold bools, got dtype {arr.dtype}")
    return arr.astype(bool, copy=False)


def leading_dim(value: Any, key: str) -> int:
    shape = np.shape(value) if not isinstance(value, Batch) else (len(value),)
    if len(shape) == 0:
        raise ValueError(f"key '{key}' needs a leading batch dimension when buffer_ids is given")
    return int(shape[0])


def last_frame(value: Any, key: str, stacked: bool) -> Any:
    if isinstance(value, Batch | dict):
        items = value.__dict__ if isinstance(value, Batch) else value
        return {k: last_frame(v, f"{key}/{k}", stacked) for k, v in items.items()}
    arr = as_leaf(value, key)
    need = 2 if stacked else 1
    if arr.ndim < need:
        raise ValueError(
            f"key '{key}': save_only_last_obs needs stacked frames, got shape {arr.shape}"
        )
    return arr[:, -1] if stacked else arr[-1]
