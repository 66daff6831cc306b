"""Checks behind the whole-buffer operations: ``set_batch``, ``from_data`` and loaded state.

Pure functions over plain arrays and lane state, so the buffer, the file
reader and the pickle path share them.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from replaybuf.batch import Batch
from replaybuf.core.lanes import LaneState
from replaybuf.core.storage import as_leaf

_COLUMNS_OF_A_TRANSITION = ("obs", "act", "rew", "terminated", "truncated", "done")
# The episode bookkeeping reads these as one array each; obs and act may be nested trees.
_FLAT_COLUMNS = ("rew", "terminated", "truncated", "done")


def batch_columns(batch: Any, rows: int, reserved: Iterable[str]) -> dict[str, Any]:
    """``set_batch``'s input as a checked column tree of ``rows`` rows, ``done`` recomputed."""
    if isinstance(batch, dict):
        batch = Batch(batch)
    if not isinstance(batch, Batch):
        raise TypeError(f"set_batch() takes a Batch or a dict, got {type(batch).__name__}")
    extra = set(batch.keys()) - set(reserved)
    if extra:
        raise ValueError(f"set_batch(): keys {sorted(extra)} are not reserved buffer keys")
    tree = _tree_of(batch, rows, "")
    term, trunc = tree.get("terminated"), tree.get("truncated")
    if isinstance(term, np.ndarray) and isinstance(trunc, np.ndarray):
        if term.dtype == np.bool_ and trunc.dtype == np.bool_:
            tree["done"] = term | trunc  # the buffer's invariant, whatever was passed
    return tree


def _tree_of(batch: Batch, rows: int, prefix: str) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for key, value in batch.items():
        path = prefix + key
        if "/" in key or key in ("", "."):
            raise ValueError(f"set_batch(): key '{path}' cannot be a column name in a buffer file")
        if isinstance(value, Batch):
            tree[key] = _tree_of(value, rows, path + "/")
            continue
        arr = as_leaf(value, path)  # refuses bytes, NUL strings, dates, structured dtypes
        if arr.ndim == 0 or arr.shape[0] != rows:
            raise ValueError(f"key '{path}' has shape {arr.shape}; every column needs {rows} rows")
        if arr.dtype.kind == "U":
            # As add() stores text: in an object column, so a longer string later is kept whole.
            arr = arr.astype(object)
        elif arr.dtype.kind == "O":
            for item in arr.flat:
                if item is not None and not isinstance(item, str):
                    raise TypeError(
                        f"set_batch(): key '{path}' holds a {type(item).__name__} object; "
                        "a buffer's columns hold numbers, bools or strings (files hold nothing "
                        "else)"
                    )
        tree[key] = arr
    return tree


def check_batch_columns(tree: Mapping[str, Any], lanes: LaneState) -> None:
    """``set_batch``'s checks: every column as loading a file or a state would check it.

    Whatever passes, saved and loaded again (file or state dict), gives the
    same state. The flags must be bools of one per slot, ``rew`` floats
    (shaped like the stored rewards when transitions are stored), both plain
    arrays (``obs`` and ``act`` may be nested, as ``add`` stores dict actions);
    when the buffer stores transitions, every column a transition needs must be
    there. ``done`` is recomputed by :func:`batch_columns`; leaves were checked
    there (:func:`_tree_of`).
    """
    rows = lanes.total
    for key in _FLAT_COLUMNS:
        if key in tree and not isinstance(tree[key], np.ndarray):
            raise TypeError(f"set_batch(): '{key}' must be an array, got nested data")
    for key in ("terminated", "truncated", "done"):
        column = tree.get(key)
        if column is None:
            continue
        if column.dtype != np.bool_:
            raise TypeError(f"set_batch(): '{key}' must hold bools, got dtype {column.dtype}")
        if column.shape != (rows,):
            raise ValueError(
                f"set_batch(): '{key}' must be one flag per slot, shape ({rows},); "
                f"got {column.shape}"
            )
    stored = bool(lanes.stored_ranges())
    rew = tree.get("rew")
    if rew is not None:
        if rew.dtype.kind != "f":
            raise TypeError(f"set_batch(): 'rew' must hold floats, got dtype {rew.dtype}")
        if stored and rew.shape[1:] != lanes.rew_shape:
            raise ValueError(
                f"set_batch(): 'rew' must have shape {(rows, *lanes.rew_shape)} like the stored "
                f"rewards, got {rew.shape}"
            )
    if stored:
        missing = [k for k in _COLUMNS_OF_A_TRANSITION if not _has_leaf(tree.get(k))]
        if missing:
            raise ValueError(
                f"set_batch(): the buffer stores transitions, so the batch needs {missing} "
                "('done' is computed from 'terminated' and 'truncated')"
            )


def columns_from_data(**columns: Any) -> tuple[int, dict[str, np.ndarray]]:
    """Read and check the arrays (or h5py datasets) given to ``from_data``."""
    out: dict[str, np.ndarray] = {}
    for key, value in columns.items():
        if value is None:
            continue
        arr = np.asarray(value[()] if hasattr(value, "id") and hasattr(value, "dtype") else value)
        if arr.ndim == 0:
            raise ValueError(f"from_data(): '{key}' must have one row per transition")
        out[key] = arr
    sizes = {key: arr.shape[0] for key, arr in out.items()}
    if len(set(sizes.values())) != 1:
        raise ValueError(f"from_data(): columns have different lengths {sizes}")
    n = next(iter(sizes.values()))
    if n == 0:
        raise ValueError("from_data(): the arrays hold no transition")
    for key in ("terminated", "truncated"):
        if out[key].dtype.kind not in "biu" or out[key].shape != (n,):
            raise TypeError(f"from_data(): '{key}' must be {n} bools")
        out[key] = out[key].astype(bool)
    if out["rew"].dtype.kind not in "fc":
        out["rew"] = out["rew"].astype(np.float64)
    out["done"] = out["terminated"] | out["truncated"]
    order = ("obs", "act", "rew", "terminated", "truncated", "done", "obs_next")
    return n, {k: out[k] for k in order if k in out}


def lane_state_of_data(capacity: int, done: np.ndarray, rew: np.ndarray) -> dict[str, Any]:
    """Lane state of one full lane holding ``len(done)`` transitions in order.

    The unfinished tail is the running episode; when the data ends on a
    finished episode, the next one starts at the (wrapped) cursor.
    """
    n = done.shape[0]
    ends = np.flatnonzero(done)
    start = int(ends[-1]) + 1 if ends.size else 0
    tail = np.asarray(rew[start:], dtype=np.float64)
    ep_return = tail.sum(axis=0) if tail.size else np.zeros(rew.shape[1:])
    return {
        "cursor": np.array([0]),
        "lengths": np.array([n]),
        "last": np.array([n - 1]),
        "ep_len": np.array([n - start]),
        "ep_start": np.array([start % capacity]),
        "ep_return": np.asarray(ep_return, dtype=np.float64)[None],
        "capacity": np.array([capacity]),
    }


def _array_like(value: Any) -> bool:
    """An array, or a column source (a file's column) with a shape, a dtype and ``read_into``."""
    return isinstance(value, np.ndarray) or (
        hasattr(value, "read_into") and hasattr(value, "shape") and hasattr(value, "dtype")
    )


def check_columns(tree: Mapping[str, Any], lanes: LaneState) -> None:
    """A non-empty buffer must hold its transitions' columns, consistent with each other."""
    stored = lanes.stored_ranges()
    if not stored:
        return
    for key in _COLUMNS_OF_A_TRANSITION:
        if key not in tree:
            raise KeyError(f"column '{key}' is missing")
        if key in _FLAT_COLUMNS and not isinstance(tree[key], np.ndarray):
            raise TypeError(f"column '{key}' must be an array, got nested data")
        if not _has_leaf(tree[key]):
            raise ValueError(f"column '{key}' is an empty group: the transitions' {key} is missing")
    flags = {k: tree[k] for k in ("terminated", "truncated", "done")}
    for key, column in flags.items():
        if column.dtype != np.bool_:
            raise TypeError(f"column '{key}' must hold bools, got {column.dtype}")
    rew = tree["rew"]
    if rew.dtype.kind not in "fc" or rew.shape[1:] != lanes.rew_shape:
        raise TypeError(
            f"column 'rew' must hold floats of shape {lanes.rew_shape}, "
            f"got {rew.dtype} {rew.shape[1:]}"
        )
    done, term, trunc = flags["done"], flags["terminated"], flags["truncated"]
    for lo, hi in stored:
        if not np.array_equal(done[lo:hi], term[lo:hi] | trunc[lo:hi]):
            raise ValueError("column 'done' contradicts terminated | truncated")


def _has_leaf(node: Any) -> bool:
    """Whether ``node`` is a column, or a tree holding at least one."""
    if isinstance(node, Mapping):
        return any(_has_leaf(v) for v in node.values())
    return node is not None


def check_tree_rows(tree: Mapping[str, Any], rows: int, prefix: str = "") -> None:
    """Every leaf of ``tree`` is an array with ``rows`` rows (ValueError naming it)."""
    for key, value in tree.items():
        path = prefix + key
        if isinstance(value, Mapping):
            check_tree_rows(value, rows, path + "/")
        elif not _array_like(value) or len(value.shape) == 0 or value.shape[0] != rows:
            shape = getattr(value, "shape", None)
            raise ValueError(f"column '{path}' has shape {shape}; every column needs {rows} rows")
