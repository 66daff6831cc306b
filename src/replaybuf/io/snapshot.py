"""Saving a live memory-mapped or shared buffer: a consistent snapshot, writers barely paused.

Writers of such a buffer may be other processes, so holding the lock for the
whole save (what a RAM buffer's save does) would stop them for as long as
the file takes to write. Instead:

1. Holding the lock, briefly: the journal starts recording every slot
   written from now on (:meth:`~replaybuf.core.journal.Journal.begin_snapshot`);
   the lane pointers and running episode statistics are copied.
2. Without the lock: the file is written from the live arrays (rows, slot
   generations, priorities), as they are while writers go on.
3. Holding the lock again: every slot written since step 1 is written to
   the file once more, as it is now, with the lane pointers, statistics,
   generator state and sampler numbers of now.

The file then holds the buffer exactly as it was at step 3 (a state that
existed): a row not written since step 1 did not change, and every other
one was copied under the lock. Step 3 stops writers only for the slots they
wrote meanwhile. A whole-buffer operation in between (a reset, ``set_batch``)
voids the snapshot, which is then taken again (after three tries: holding the
lock throughout).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from replaybuf.core.lanes import STATE_COLUMNS
from replaybuf.io.safety import SEAL_BYTES

if TYPE_CHECKING:
    from replaybuf.buffer.composed import ComposedReplayBuffer

__all__ = ["write_live"]

_TRIES = 3


class _Void(Exception):
    """The buffer changed as a whole while the snapshot was taken."""


def write_live(
    buffer: ComposedReplayBuffer,
    tmp: str,
    write: Callable[[h5py.File, dict[str, Any], list[tuple[int, int]]], None],
    write_locked: Callable[[str], None],
) -> None:
    """Write a snapshot of ``buffer`` into the new file ``tmp``.

    ``write(f, state, ranges)`` writes a whole buffer file from a state;
    ``write_locked(tmp)`` is the plain save, holding the lock throughout.
    """
    for _ in range(_TRIES):
        try:
            _attempt(buffer, tmp, write)
            return
        except _Void:
            continue
    with buffer._lock:
        write_locked(tmp)


def _attempt(
    buffer: ComposedReplayBuffer,
    tmp: str,
    write: Callable[[h5py.File, dict[str, Any], list[tuple[int, int]]], None],
) -> None:
    journal = buffer._journal
    lanes, storage, sampler = buffer._lanes, buffer._storage, buffer.sampler
    with buffer._lock:
        journal.begin_snapshot()
        version = storage.version
        returns_shape = lanes.returns.shape
        lane_state: dict[str, Any] = {n: getattr(lanes, n).copy() for n in STATE_COLUMNS}
        lane_state.update(
            ep_return=lanes.ep_return.copy(),
            capacity=lanes.capacity.copy(),
            generation=lanes.generation,  # live: the slots written meanwhile are redone
            writes=int(lanes.clock[0]),
        )
        data = storage.state_dict(copy=False)
    try:
        state = {
            "lanes": lane_state,
            "data": data,
            "rng": buffer._streams.state_dict(),
            "sampler": sampler.state_dict(),  # priorities of written slots are redone
        }
        ranges = _ranges(lane_state)
        with h5py.File(tmp, "w", userblock_size=SEAL_BYTES) as f:
            write(f, state, ranges)
            with buffer._lock:
                written, void = journal.end_snapshot()
                if void or storage.version != version or lanes.returns.shape != returns_shape:
                    raise _Void
                _redo(buffer, f, written)
    finally:
        journal.snap[0] = 0  # ended, whatever happened


def _ranges(lane_state: dict[str, Any]) -> list[tuple[int, int]]:
    caps = np.asarray(lane_state["capacity"], dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(caps)[:-1]])
    lengths = np.asarray(lane_state["lengths"], dtype=np.int64)
    return [(int(s), int(s + n)) for s, n in zip(starts, lengths, strict=True) if n]


def _runs(slots: np.ndarray) -> list[tuple[int, int]]:
    """Sorted slots as ``[lo, hi)`` runs of consecutive slots."""
    if not slots.size:
        return []
    breaks = np.flatnonzero(np.diff(slots) != 1) + 1
    starts = np.concatenate([[0], breaks])
    stops = np.concatenate([breaks, [slots.size]])
    return [(int(slots[a]), int(slots[b - 1]) + 1) for a, b in zip(starts, stops, strict=True)]


def _redo(buffer: ComposedReplayBuffer, f: h5py.File, written: np.ndarray) -> None:
    """Holding the lock: the slots written since the snapshot began, and the small state, as now."""
    lanes = buffer._lanes
    runs = _runs(written)
    group = f["lanes"]
    for name in STATE_COLUMNS:
        group[name][...] = getattr(lanes, name)
    group["ep_return"][...] = lanes.ep_return
    group.attrs["writes"] = int(lanes.clock[0])
    for lo, hi in runs:
        group["generation"][lo:hi] = lanes.generation[lo:hi]
    stored = lanes.stored_mask()
    for path, column in buffer._storage.leaves():
        ds = f["data"][path]
        for lo, hi in runs:
            keep = np.flatnonzero(stored[lo:hi])
            if keep.size == hi - lo:
                ds[lo:hi] = column[lo:hi]
            elif keep.size:
                for a, b in _runs(keep + lo):
                    ds[a:b] = column[a:b]
    rng = buffer._streams
    for name in ("keys", "pos", "gauss"):
        f["rng"][name][...] = getattr(rng, name)
    sampler = f["sampler"]
    inner = getattr(buffer.sampler, "inner", buffer.sampler)
    priorities = inner.slot_array()
    if "priorities" in sampler and priorities is not None:
        for lo, hi in runs:
            sampler["priorities"][lo:hi] = priorities[lo:hi]
    for key in list(sampler.attrs):
        value = getattr(inner, key, None)
        if value is not None:
            sampler.attrs[key] = value
