"""Whole-buffer operations of ReplayBuffer: update, set_batch, from_data and persistence state.

Kept apart from ``base.py`` so that the per-step code stays short to read.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from replaybuf._storage import as_leaf
from replaybuf.batch import Batch

if TYPE_CHECKING:
    from replaybuf.buffer.base import ReplayBuffer


def update_from(target: ReplayBuffer, source: ReplayBuffer) -> np.ndarray:
    """Append ``source``'s transitions (insertion order) to one-lane ``target``."""
    from replaybuf.buffer.base import ReplayBuffer

    if not isinstance(source, ReplayBuffer):
        raise TypeError(f"update() takes a replay buffer, got {type(source).__name__}")
    order = source._lanes.stored_in_order()
    if order.size == 0:
        return np.zeros(0, dtype=np.int64)
    order = order[-int(target._lanes.capacity[0]) :]  # older ones would be overwritten anyway
    rows = {k: source._storage.gather(k, order) for k in source._storage.keys()}
    if not target._save_obs_next:
        rows.pop("obs_next", None)
    plan = target._storage.plan(rows, order.size)
    slots = target._lanes.append_run(0, order.size)
    target._storage.write(plan, slots)
    target._after_write(slots)
    return slots


def adopt_columns(target: ReplayBuffer, batch: Any) -> None:
    """``set_batch``: make ``batch`` (``maxsize`` rows, reserved keys) the buffer's columns."""
    if isinstance(batch, dict):
        batch = Batch(batch)
    if not isinstance(batch, Batch):
        raise TypeError(f"set_batch() takes a Batch or a dict, got {type(batch).__name__}")
    extra = set(batch.keys()) - set(target._reserved_keys)
    if extra:
        raise ValueError(f"set_batch(): keys {sorted(extra)} are not reserved buffer keys")
    tree = _tree_of(batch, target.maxsize, "")
    term, trunc = tree.get("terminated"), tree.get("truncated")
    if isinstance(term, np.ndarray) and isinstance(trunc, np.ndarray):
        if term.dtype == np.bool_ and trunc.dtype == np.bool_:
            tree["done"] = term | trunc  # the buffer's invariant, whatever was passed
    target._storage.replace_tree(tree)
    if target._avail is not None:
        target._mark_available(target._lanes.stored_in_order())


def _tree_of(batch: Batch, rows: int, prefix: str) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for key, value in batch.items():
        path = prefix + key
        if isinstance(value, Batch):
            tree[key] = _tree_of(value, rows, path + "/")
            continue
        arr = as_leaf(value, path)
        if arr.ndim == 0 or arr.shape[0] != rows:
            raise ValueError(f"key '{path}' has shape {arr.shape}; every column needs {rows} rows")
        tree[key] = arr
    return tree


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
    return n, out


def fill_lane_state(buffer: ReplayBuffer, n: int) -> None:
    """Lane state of a one-lane buffer of capacity ``n`` holding ``n`` transitions in order."""
    lanes = buffer._lanes
    done = buffer._storage.tree["done"]
    rew = buffer._storage.tree["rew"]
    assert isinstance(done, np.ndarray) and isinstance(rew, np.ndarray)
    ends = np.flatnonzero(done)
    start = int(ends[-1]) + 1 if ends.size else 0
    lanes.cursor[0] = 0
    lanes.lengths[0] = n
    lanes.last[0] = n - 1
    # The unfinished tail is the running episode; when the data ends on a
    # finished episode, the next one starts at the (wrapped) cursor.
    lanes.ep_start[0] = start % n
    tail = rew[start:]
    if tail.ndim > 1:
        lanes.widen_return(tail.shape[1:])
    lanes.ep_return[0] = tail.sum(axis=0) if tail.size else 0.0
    lanes.ep_len[0] = n - start


def restore_into(
    buf: ReplayBuffer,
    capacities: np.ndarray,
    config: dict[str, Any],
    lanes: dict[str, np.ndarray],
    tree: dict[str, Any],
    rngs: dict[str, np.ndarray],
    extra: dict[str, np.ndarray],
) -> None:
    """Set up a bare buffer from checked file contents (ValueError/KeyError/TypeError if bad)."""
    flags = {k: _setting(config, k, bool) for k in _FLAG_SETTINGS}
    buf._configure(
        capacities.astype(np.int64),
        _setting(config, "stack_num", int),
        flags["ignore_obs_next"],
        flags["save_only_last_obs"],
        flags["sample_avail"],
        _setting(config, "random_seed", int),
    )
    buf._lanes.validate_state(lanes)
    buf._lanes.load_state(lanes)
    _check_columns(tree, buf._lanes.stored_ranges())
    buf._storage.replace_tree(tree)
    buf._restore_extra(config, extra)
    if buf._avail is not None:
        buf._mark_available(buf._lanes.stored_in_order())
    buf._streams.load_arrays(rngs)


_FLAG_SETTINGS = ("ignore_obs_next", "save_only_last_obs", "sample_avail")
_COLUMNS_OF_A_TRANSITION = ("obs", "act", "rew", "terminated", "truncated", "done")


def _setting(config: dict[str, Any], key: str, kind: type) -> Any:
    """A setting read from a file, of exactly the expected type (bool is no int here)."""
    value = config[key]
    if kind is int and isinstance(value, bool):
        raise TypeError(f"setting '{key}' must be an int, got {value!r}")
    if not isinstance(value, kind):
        raise TypeError(f"setting '{key}' must be a {kind.__name__}, got {value!r}")
    return value


def _check_columns(tree: dict[str, Any], stored: list[tuple[int, int]]) -> None:
    """A non-empty buffer's file must hold its transitions' columns, consistent with each other."""
    if not stored:
        return
    for key in _COLUMNS_OF_A_TRANSITION:
        if key not in tree:
            raise KeyError(f"column '{key}' is missing")
        if key != "obs" and not isinstance(tree[key], np.ndarray):
            raise TypeError(f"column '{key}' must be an array")
    flags = {k: tree[k] for k in ("terminated", "truncated", "done")}
    for key, column in flags.items():
        if column.dtype != np.bool_:
            raise TypeError(f"column '{key}' must hold bools, got {column.dtype}")
    done, term, trunc = flags["done"], flags["terminated"], flags["truncated"]
    for lo, hi in stored:
        if not np.array_equal(done[lo:hi], term[lo:hi] | trunc[lo:hi]):
            raise ValueError("column 'done' contradicts terminated | truncated")
