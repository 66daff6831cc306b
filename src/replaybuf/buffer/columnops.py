"""Whole-column operations of a buffer: nulls, and setting one key at chosen slots.

The logic behind :meth:`ComposedReplayBuffer.isnull`, ``hasnull``,
``dropnull`` and ``set_array_at_key`` (the reference's names), kept here so
the composed buffer only delegates. Each runs under the buffer's lock.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from replaybuf.batch import Batch
from replaybuf.core.compressed import CompressedColumn
from replaybuf.core.storage import _castable, as_leaf

if TYPE_CHECKING:
    from replaybuf.buffer.composed import ComposedReplayBuffer

__all__ = ["dropnull", "hasnull", "isnull", "set_array_at_key"]

# Columns the add path derives or books episodes from: never set from outside.
_STEP_KEYS = frozenset({"terminated", "truncated", "done", "rew"})


def isnull(buf: ComposedReplayBuffer) -> Batch:
    """Masks of the nulls (NaN, None) of every stored transition, in insertion order."""
    with buf._lock:
        return buf[:].isnull()


def hasnull(buf: ComposedReplayBuffer) -> bool:
    """Whether any stored transition holds a null.

    Read from the stored columns' rows in place: ``buf[:]`` (what the reference
    tests) only repeats stored values (stacks, rebuilt ``obs_next``), so its
    nulls are the stored rows' nulls, and nothing is copied. Tianshou's
    Collector calls this after every ``collect``.
    """
    with buf._lock:
        ranges = buf._lanes.stored_ranges()
        for _, column in buf._storage.leaves():
            kind = column.dtype.kind
            if kind not in "fcmMO":
                continue  # integers, bools, strings: never null
            for lo, hi in ranges:
                rows = column[lo:hi]
                if kind == "f":
                    if rows.size and np.isnan(rows.min()):  # min propagates NaN, never makes one
                        return True
                elif Batch(x=rows).hasnull():
                    return True
        return False


def _raw_rows(tree: dict[str, Any], slots: np.ndarray) -> dict[str, Any]:
    """The stored values of ``slots`` (no frame stacking), as nested dicts."""
    return {k: _raw_rows(v, slots) if isinstance(v, dict) else v[slots] for k, v in tree.items()}


def dropnull(buf: ComposedReplayBuffer) -> None:
    """Keep only the stored transitions without nulls, each in its lane, in order.

    The kept transitions are added again to an empty buffer of the same
    configuration, which then replaces this one's state: episode bookkeeping
    is recomputed and priorities start again at the maximum. If anything is
    refused, this buffer is unchanged.
    """
    config = buf.config
    if config.cached or config.save_only_last_obs:
        raise ValueError(
            "dropnull() is not available for cached buffers or with save_only_last_obs "
            "(their stored rows cannot be added again as they are)"
        )
    with buf._lock:
        if not len(buf):
            return
        slots = buf.stored_indices()
        rows = Batch(_raw_rows(buf._storage.tree, slots))
        keep = ~_row_nulls(rows, len(slots))
        if keep.all():
            return
        lanes = np.searchsorted(buf.subbuffer_edges, slots, side="right") - 1
        fresh = type(buf).from_config(config)
        for k in np.flatnonzero(keep).tolist():
            row = rows[k]
            if config.rows_per_lane:
                fresh.add(Batch.stack([row]), buffer_ids=[int(lanes[k])])
            else:
                fresh.add(row)
        buf.load_state_dict(fresh.state_dict())


def _row_nulls(rows: Batch, n: int) -> np.ndarray:
    mask = np.zeros(n, dtype=bool)
    for _, leaf in _leaves(rows.isnull()):
        arr = np.asarray(leaf)
        if arr.ndim:
            mask |= arr.reshape(n, -1).any(axis=1)
    return mask


def _leaves(b: Batch) -> list[tuple[str, Any]]:
    out: list[tuple[str, Any]] = []
    for k, v in b.items():
        if isinstance(v, Batch):
            out += [(f"{k}/{p}", x) for p, x in _leaves(v)]
        elif v is not None:
            out.append((k, v))
    return out


def set_array_at_key(
    buf: ComposedReplayBuffer,
    seq: Any,
    key: str,
    index: Any = None,
    default_value: float | None = None,
) -> None:
    """Write ``seq`` into column ``key`` at the slots ``index`` (all slots if None).

    A new column is allocated for every slot, filled with ``default_value``
    cast to ``seq``'s dtype (``None`` gives NaN in a float column, as in the
    reference), then ``seq`` is written at ``index``.
    """
    if not isinstance(key, str) or not key or key.startswith("_") or "/" in key:
        raise ValueError(f"set_array_at_key: {key!r} is not a top-level key name")
    if key in _STEP_KEYS:
        raise ValueError(
            f"set_array_at_key: '{key}' is written by add() (episode bookkeeping depends on it)"
        )
    arr = as_leaf(seq, key)
    with buf._lock:
        storage = buf._storage
        size = storage.capacity
        if index is None:
            slots: Any = slice(None)
            rows = size
        else:
            idx = np.asarray(index)
            if idx.ndim != 1 or (idx.size and idx.dtype.kind not in "iu"):
                raise ValueError(
                    f"set_array_at_key: index must be a 1-d array of slots, got {index!r}"
                )
            if idx.size and (idx.min() < 0 or idx.max() >= size):
                raise IndexError(f"set_array_at_key: index outside the buffer's {size} slots")
            slots, rows = idx.astype(np.int64), int(idx.size)
        if arr.ndim == 0 or arr.shape[0] != rows:
            raise ValueError(
                f"set_array_at_key: '{key}' needs {rows} rows"
                + (" (one per slot; pass index= to set some)" if index is None else "")
                + f", got shape {arr.shape}"
            )
        column = storage.tree.get(key)
        if column is None:
            if index is None:
                fill = None
            else:
                try:
                    fill = np.array([default_value], dtype=arr.dtype)
                except (TypeError, ValueError) as exc:
                    raise TypeError(
                        f"set_array_at_key: cannot fill a column of dtype {arr.dtype} with "
                        f"default_value={default_value!r}; pass another default or dtype"
                    ) from exc
            column = storage.add_column(key, arr.shape[1:], arr.dtype)
            if fill is not None:
                column[:] = fill[0]
        elif isinstance(column, CompressedColumn):
            raise TypeError(
                f"set_array_at_key: '{key}' is a compressed column (compress=): its rows are "
                "written by adds only"
            )
        elif not isinstance(column, np.ndarray):
            raise ValueError(f"set_array_at_key: '{key}' holds nested data, not an array")
        elif column.shape[1:] != arr.shape[1:] or not _castable(arr.dtype, column.dtype):
            raise TypeError(
                f"set_array_at_key: '{key}' holds rows of shape {column.shape[1:]} and dtype "
                f"{column.dtype}; got {arr.shape[1:]} and {arr.dtype}"
            )
        column[slots] = arr
