"""Circular-queue bookkeeping for one or many lanes over one contiguous storage.

A *lane* is one circular sub-buffer: lane ``j`` owns the global slots
``[edges[j], edges[j + 1])``. All lane state lives in plain numpy arrays
indexed by lane id, so that adding to ``k`` lanes is a handful of array
operations and the state could later move to shared memory.

Invariants, for every lane ``j`` (``cap = edges[j+1] - edges[j]``):

- ``0 <= lengths[j] <= cap``; ``cursor[j]`` is the next slot to write,
  relative to ``edges[j]``, in ``[0, cap)``.
- while the lane is not full, its stored slots are ``edges[j] + [0, lengths[j])``;
  once full, all ``cap`` slots are stored and the oldest is at ``cursor[j]``.
- ``last[j]`` is the lane-relative slot of the newest transition (0 while empty).
- ``ep_return[j]``, ``ep_len[j]`` and ``ep_start[j]`` describe the episode being
  written to lane ``j`` (return and length count every step of it, even the
  ones already overwritten); ``ep_start[j]`` is lane-relative.
- Positions are lane-relative so that a lane's state is a slice of these
  arrays (see :meth:`LaneState.view`); slots handed out are global.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from replaybuf._lazy import kernels

# Column order of LaneState.table, shared with the kernels (replaybuf._kernels).
_STATE_ARRAYS = ("cursor", "lengths", "last", "ep_len", "ep_start")
_EP_LEN = 3


class LaneState:
    """Pointers, lengths and running episode statistics of ``len(capacities)`` lanes."""

    # Column views of ``table`` (bound by _bind_columns).
    cursor: np.ndarray
    lengths: np.ndarray
    last: np.ndarray
    ep_len: np.ndarray
    ep_start: np.ndarray

    def __init__(self, capacities: np.ndarray) -> None:
        caps = np.asarray(capacities, dtype=np.int64)
        self.num = int(caps.shape[0])
        self.capacity = caps
        self.edges = np.zeros(self.num + 1, dtype=np.int64)
        np.cumsum(caps, out=self.edges[1:])
        self.offset = self.edges[:-1]
        self.total = int(self.edges[-1])
        self.reset(keep_statistics=False)

    # -- state --------------------------------------------------------------------------------

    def reset(self, keep_statistics: bool) -> None:
        """Forget every stored transition; optionally keep the running episode statistics."""
        old = getattr(self, "table", None)
        self.table = np.zeros((self.num, len(_STATE_ARRAYS)), dtype=np.int64)
        self._bind_columns()
        if keep_statistics and old is not None:
            self.ep_len[:] = old[:, _EP_LEN]
        else:
            self.ep_return: np.ndarray = np.zeros(self.num, dtype=np.float64)

    def __getstate__(self) -> dict[str, object]:
        # The column attributes are views of table: pickle the table only.
        return {k: v for k, v in self.__dict__.items() if k not in _STATE_ARRAYS}

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        self._bind_columns()

    def _bind_columns(self) -> None:
        for col, name in enumerate(_STATE_ARRAYS):
            setattr(self, name, self.table[:, col])

    def state_dict(self) -> dict[str, np.ndarray]:
        """Copies of every state array (for persistence)."""
        state = {name: getattr(self, name).copy() for name in _STATE_ARRAYS}
        state["ep_return"] = self.ep_return.copy()
        state["capacity"] = self.capacity.copy()
        return state

    def validate_state(self, state: dict[str, Any]) -> None:
        """Raise ValueError unless ``state`` is a consistent lane state for these capacities."""
        missing = [k for k in (*_STATE_ARRAYS, "ep_return", "capacity") if k not in state]
        if missing:
            raise ValueError(f"lane state lacks {missing}")
        cap = np.asarray(state["capacity"])
        if cap.shape != (self.num,) or not np.array_equal(cap, self.capacity):
            raise ValueError(f"lane capacities {cap.tolist()} differ from {self.capacity.tolist()}")
        for name in _STATE_ARRAYS:
            arr = np.asarray(state[name])
            if arr.shape != (self.num,) or arr.dtype.kind not in "iu":
                raise ValueError(f"lane state '{name}' must be {self.num} integers")
        lengths, cursor = np.asarray(state["lengths"]), np.asarray(state["cursor"])
        if np.any(lengths < 0) or np.any(lengths > self.capacity):
            raise ValueError("lane lengths out of range")
        if np.any(cursor < 0) or np.any(cursor >= self.capacity):
            raise ValueError("lane cursors out of range")
        not_full = lengths < self.capacity
        if np.any(cursor[not_full] != lengths[not_full] % self.capacity[not_full]):
            raise ValueError("lane cursor and length disagree")
        for name in ("last", "ep_start"):
            arr = np.asarray(state[name])
            if np.any(arr < 0) or np.any(arr >= self.capacity):
                raise ValueError(f"lane state '{name}' points outside its lane")
        ep_return = np.asarray(state["ep_return"])
        if ep_return.shape[:1] != (self.num,) or ep_return.dtype.kind not in "fiub":
            raise ValueError("lane state 'ep_return' must hold one number per lane")

    def load_state(self, state: dict[str, Any]) -> None:
        """Adopt a state that :meth:`validate_state` accepted."""
        for col, name in enumerate(_STATE_ARRAYS):
            self.table[:, col] = np.asarray(state[name], dtype=np.int64)
        self.ep_return = np.asarray(state["ep_return"], dtype=np.float64).copy()

    # -- queries ------------------------------------------------------------------------------

    def __len__(self) -> int:
        return int(self.lengths.sum())

    def lane_order(self, lane: int) -> np.ndarray:
        """Global slots of lane ``lane``'s stored transitions, oldest first."""
        start, n, cap = int(self.offset[lane]), int(self.lengths[lane]), int(self.capacity[lane])
        if n < cap:
            return np.arange(start, start + n, dtype=np.int64)
        return start + (int(self.cursor[lane]) + np.arange(cap, dtype=np.int64)) % cap

    def stored_ranges(self) -> list[tuple[int, int]]:
        """``[start, stop)`` of each non-empty lane's stored slots (a lane fills from its start)."""
        return [
            (int(self.offset[j]), int(self.offset[j] + self.lengths[j]))
            for j in np.flatnonzero(self.lengths)
        ]

    def stored_mask(self) -> np.ndarray:
        """One bool per global slot: does it hold a transition?"""
        mask = np.zeros(self.total, dtype=bool)
        for start, stop in self.stored_ranges():
            mask[start:stop] = True
        return mask

    def stored_in_order(self) -> np.ndarray:
        """Global slots of every stored transition, lane by lane, oldest first within a lane."""
        parts = [self.lane_order(int(j)) for j in np.flatnonzero(self.lengths)]
        if not parts:
            return np.zeros(0, dtype=np.int64)
        return np.concatenate(parts)

    def newest(self) -> np.ndarray:
        """Global slot of each lane's newest transition."""
        return self.offset + self.last

    def view(self, lane: int) -> LaneState:
        """A one-lane state whose arrays are slices of this one's (writes go through)."""
        sub = LaneState.__new__(LaneState)
        sl = slice(lane, lane + 1)
        sub.num = 1
        sub.capacity = self.capacity[sl]
        sub.edges = np.array([0, self.capacity[lane]], dtype=np.int64)
        sub.offset = sub.edges[:-1]
        sub.total = int(self.capacity[lane])
        sub.table = self.table[sl]
        sub._bind_columns()
        sub.ep_return = self.ep_return[sl]
        return sub

    def lane_of(self, index: np.ndarray) -> np.ndarray:
        """Lane id of each global slot."""
        return np.searchsorted(self.edges, index, side="right") - 1

    # -- writing ------------------------------------------------------------------------------

    def advance(
        self, lanes: np.ndarray, rew: np.ndarray, done: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Claim one slot in each of ``lanes`` (distinct ids) and book one step.

        Returns ``(slots, ep_return, ep_len, ep_start)`` as the buffers' ``add``
        does: return and length are zero for episodes that go on.
        """
        if self.ep_return.ndim == 1 and rew.ndim == 1:
            out = np.empty((3, lanes.shape[0]), dtype=np.int64)
            ret = np.empty(lanes.shape[0], dtype=np.float64)
            kernels().advance_lanes(
                lanes,
                rew.astype(np.float64, copy=False),
                done,
                self.edges,
                self.table,
                self.ep_return,
                out,
                ret,
            )
            return out[0], ret, out[1], out[2]
        slots = self.offset[lanes] + self.cursor[lanes]
        self.last[lanes] = self.cursor[lanes]
        cursor = self.cursor[lanes] + 1
        cap = self.capacity[lanes]
        cursor[cursor == cap] = 0
        self.cursor[lanes] = cursor
        self.lengths[lanes] = np.minimum(self.lengths[lanes] + 1, cap)
        ep_return = self.ep_return[lanes] + rew
        ep_len = self.ep_len[lanes] + 1
        ep_start = self.ep_start[lanes]
        ended = _rows(done, ep_return)
        self.ep_return[lanes] = np.where(ended, 0.0, ep_return)
        self.ep_len[lanes] = np.where(done, 0, ep_len)
        self.ep_start[lanes] = np.where(done, cursor, ep_start)
        ep_start = ep_start + self.offset[lanes]
        return slots, np.where(ended, ep_return, 0.0), np.where(done, ep_len, 0), ep_start

    def append_run(self, lane: int, count: int) -> np.ndarray:
        """Claim ``count`` consecutive slots of ``lane`` (``count <= capacity``) without
        booking episode statistics; return them (global) in order."""
        cap = int(self.capacity[lane])
        start = int(self.cursor[lane])
        rel = (start + np.arange(count, dtype=np.int64)) % cap
        self.cursor[lane] = (start + count) % cap
        self.lengths[lane] = min(int(self.lengths[lane]) + count, cap)
        self.last[lane] = rel[-1]
        return self.offset[lane] + rel

    def clear_lane(self, lane: int) -> None:
        """Empty one lane and forget its running episode."""
        for name in _STATE_ARRAYS:
            getattr(self, name)[lane] = 0
        self.ep_return[lane] = 0.0

    def widen_return(self, rew_shape: tuple[int, ...]) -> None:
        """Give the running returns the per-step shape of ``rew`` (vector rewards)."""
        if self.ep_return.shape[1:] != rew_shape:
            widened = np.zeros((self.num, *rew_shape), dtype=np.float64)
            widened[...] = self.ep_return.reshape((self.num,) + (1,) * len(rew_shape))
            self.ep_return = widened


def _rows(flags: np.ndarray, like: np.ndarray) -> np.ndarray:
    """Broadcast per-row flags against per-row values of any trailing shape."""
    return flags.reshape(flags.shape + (1,) * (like.ndim - flags.ndim))
