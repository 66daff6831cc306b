"""Turning user indices into validated slots, and slot ranges of one episode."""

from __future__ import annotations

from typing import Any

import numpy as np

from replaybuf.core.lanes import LaneState
from replaybuf.core.lazy import kernels


def resolve(lanes: LaneState, index: Any) -> Any:
    """Validated slots for ``buf[index]``/``get``: an int, or an int64 array.

    A one-lane buffer reads like a Batch of its stored rows (negative indices
    count from its length); a many-lane buffer is indexed by slot and refuses
    empty slots.
    """
    single = lanes.num == 1
    maxsize = lanes.total
    bound = len(lanes) if single else maxsize
    if isinstance(index, slice):
        if index == slice(None):
            return lanes.stored_in_order()
        return stored_sorted(lanes)[index]
    if isinstance(index, bool | np.bool_):
        raise TypeError("a buffer cannot be indexed by a single bool")
    if isinstance(index, int | np.integer):
        i = int(index)
        if i < 0:
            i += bound
        if not 0 <= i < bound or (not single and not lanes.is_stored(np.array([i]))[0]):
            raise IndexError(f"index {index} holds no transition (buffer has {len(lanes)})")
        return i
    arr = np.asarray(index)
    if arr.dtype.kind == "b":
        if arr.shape != (bound,):
            raise IndexError(f"boolean index must have shape ({bound},), got {arr.shape}")
        return np.flatnonzero(arr)
    if arr.size == 0:
        return np.zeros(arr.shape, dtype=np.int64)
    if arr.dtype.kind not in "iu":
        raise IndexError(f"cannot index a buffer with dtype {arr.dtype}")
    if arr.dtype.kind == "u" and arr.max() > np.iinfo(np.int64).max:
        raise IndexError(f"index {arr.max()} holds no transition (buffer has {len(lanes)})")
    flat = np.ascontiguousarray(arr, dtype=np.int64).reshape(-1)
    slots, bad = kernels().resolve_slots(flat, bound, single, lanes.edges, lanes.table)
    if bad >= 0:
        first = arr.reshape(-1)[bad]
        raise IndexError(f"index {first} holds no transition (buffer has {len(lanes)})")
    return slots.reshape(arr.shape)


def stored_sorted(lanes: LaneState) -> np.ndarray:
    """Stored slots in storage order (lane by lane, each from its start)."""
    ranges = lanes.stored_ranges()
    if not ranges:
        return np.zeros(0, dtype=np.int64)
    return np.concatenate([np.arange(lo, hi, dtype=np.int64) for lo, hi in ranges])


def episode_range(lanes: LaneState, done: Any, start: int, stop: int) -> np.ndarray:
    """The slots of ``get_buffer_indices(start, stop)``, checked (``done``: the column or None)."""
    maxsize = lanes.total
    for name, value in (("start", start), ("stop", stop)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    start, stop = int(start), int(stop)
    if not 0 <= start < maxsize or not 0 < stop <= maxsize:
        raise ValueError(f"start={start}, stop={stop} out of range for {maxsize} slots")
    lane = int(lanes.lane_of(np.array([start]))[0])
    lo, hi = int(lanes.edges[lane]), int(lanes.edges[lane + 1])
    if not lo < stop <= hi:
        raise ValueError(f"start={start} and stop={stop} must lie in the same lane [{lo}, {hi})")
    if stop > start:
        indices = np.arange(start, stop, dtype=np.int64)
    else:
        indices = np.concatenate([np.arange(start, hi), np.arange(lo, stop)]).astype(np.int64)
    stored = lo + int(lanes.lengths[lane])
    if indices.max() >= stored:
        raise ValueError(f"slots {start}..{stop} include slots that hold no transition")
    if isinstance(done, np.ndarray) and done[indices[:-1]].any():
        raise ValueError(
            f"slots {start}..{stop} span more than one episode (an episode ends inside)"
        )
    return indices
