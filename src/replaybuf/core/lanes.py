"""Circular-queue bookkeeping for one or many lanes over one contiguous storage.

A *lane* is one circular sub-buffer: lane ``j`` owns the global slots
``[edges[j], edges[j + 1])``. All lane state lives in plain arrays from the
buffer's backing, indexed by lane id, so that adding to ``k`` lanes is one
compiled step (:func:`replaybuf.core.kernels.commit_rows`) and the state can
live in a file or in shared memory.

Invariants, for every lane ``j`` (``cap = edges[j+1] - edges[j]``):

- ``0 <= lengths[j] <= cap``; ``cursor[j]`` is the next slot to write,
  relative to ``edges[j]``, in ``[0, cap)``.
- while the lane is not full, its stored slots are ``edges[j] + [0, lengths[j])``;
  once full, all ``cap`` slots are stored and the oldest is at ``cursor[j]``.
- ``last[j]`` is the lane-relative slot of the newest transition (0 while empty).
- ``returns[j]``, ``ep_len[j]`` and ``ep_start[j]`` describe the episode being
  written to lane ``j`` (return and length count every step of it, even the
  ones already overwritten); ``ep_start[j]`` is lane-relative. ``returns`` is
  ``(lanes, k)``: ``k`` reward components (1 for scalar rewards).
- ``generation[s]`` counts the writes into global slot ``s`` (and resets):
  a slot whose generation changed holds a different transition. ``clock``
  counts every write into any slot: while it stands still, no slot changed.
  Both live in one array (``lanes/generation``: the slots, then the clock),
  which the commit kernel moves on.
- Positions are lane-relative so that a lane's state is a slice of these
  arrays (see :meth:`LaneState.view`); slots handed out are global.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from replaybuf.core.backing import Backing

# Column order of LaneState.table, shared with the kernels (replaybuf.core.kernels).
STATE_COLUMNS = ("cursor", "lengths", "last", "ep_len", "ep_start")
_INT64 = np.dtype(np.int64)


class LaneState:
    """Pointers, lengths, running episode statistics and slot generations of a set of lanes.

    Parameters
    ----------
    capacities:
        Capacity of each lane.
    backing:
        Where the arrays are allocated (``lanes/...``).
    """

    # Column views of ``table`` (bound by _bind_columns).
    cursor: np.ndarray
    lengths: np.ndarray
    last: np.ndarray
    ep_len: np.ndarray
    ep_start: np.ndarray

    def __init__(self, capacities: np.ndarray, backing: Backing) -> None:
        caps = np.asarray(capacities, dtype=np.int64)
        self.num = int(caps.shape[0])
        self.total = int(caps.sum())
        self._backing = backing
        self.capacity = backing.allocate("lanes/capacity", (self.num,), np.int64)
        self.capacity[:] = caps
        self.edges = backing.allocate("lanes/edges", (self.num + 1,), np.int64)
        np.cumsum(caps, out=self.edges[1:])
        self.offset = self.edges[:-1]
        self.table = backing.allocate("lanes/table", (self.num, len(STATE_COLUMNS)), np.int64)
        # A reopened buffer's returns keep their width (vector rewards).
        kept = backing.shape_of("lanes/returns")
        width = kept[1] if kept is not None and len(kept) == 2 else 1
        self._returns = backing.allocate("lanes/returns", (self.num, width), np.float64)
        self._rew_shape: tuple[int, ...] = tuple(backing.get_meta("rew_shape") or ())
        self.clocked = backing.allocate("lanes/generation", (self.total + 1,), np.int64)
        self.generation = self.clocked[: self.total]
        self.clock = self.clocked[self.total :]
        self._bind_columns()

    def _bind_columns(self) -> None:
        for col, name in enumerate(STATE_COLUMNS):
            setattr(self, name, self.table[:, col])

    # -- state --------------------------------------------------------------------------------

    @property
    def returns(self) -> np.ndarray:
        """Running episode returns, ``(lanes, k)`` for ``k`` reward components."""
        return self._returns

    @property
    def rew_shape(self) -> tuple[int, ...]:
        """Shape of one step's reward (``()`` for scalar rewards)."""
        return self._rew_shape

    @property
    def ep_return(self) -> np.ndarray:
        """Running episode return of each lane, shaped ``(lanes, *reward_shape)``."""
        return self.returns.reshape((self.returns.shape[0], *self.rew_shape))

    def reset(self, keep_statistics: bool) -> None:
        """Forget every stored transition, in place; optionally keep the running episodes.

        Every slot's generation moves on, so a priority update for a transition
        sampled before the reset is recognised as stale.
        """
        kept = self.ep_len.copy() if keep_statistics else None
        self.table[...] = 0
        if kept is not None:
            self.ep_len[:] = kept
        else:
            self.returns[...] = 0.0
        self.clocked += 1

    def set_reward_shape(self, rew_shape: tuple[int, ...]) -> None:
        """Give the running returns the per-step shape of ``rew`` (vector rewards)."""
        if rew_shape == self.rew_shape:
            return
        k = int(np.prod(rew_shape)) if rew_shape else 1
        old = self._returns
        with self._backing.changes():  # the returns and their shape change together
            returns = self._backing.allocate("lanes/returns", (self.num, k), np.float64)
            if old.shape[1] == 1:
                returns[...] = old  # a running scalar return spreads over the components
            self._backing.set_meta("rew_shape", [int(n) for n in rew_shape])
        self._returns = returns
        self._rew_shape = tuple(rew_shape)

    def rebind(self) -> None:
        """Take the returns array and reward shape from the backing again (another
        process of a shared buffer widened them)."""
        self._returns = self._backing["lanes/returns"]
        self._rew_shape = tuple(self._backing.get_meta("rew_shape") or ())

    def state_dict(self) -> dict[str, Any]:
        """Copies of every state array."""
        state: dict[str, Any] = {name: getattr(self, name).copy() for name in STATE_COLUMNS}
        state["ep_return"] = self.ep_return.copy()
        state["capacity"] = self.capacity.copy()
        state["generation"] = self.generation.copy()
        state["writes"] = int(self.clock[0])
        return state

    def check_state(self, state: dict[str, Any]) -> None:
        """Raise ValueError (naming the field) unless ``state`` is consistent for these lanes."""
        missing = [k for k in (*STATE_COLUMNS, "ep_return", "capacity") if k not in state]
        if missing:
            raise ValueError(f"lane state lacks {missing}")
        cap = np.asarray(state["capacity"])
        if cap.shape != (self.num,) or not np.array_equal(cap, self.capacity):
            raise ValueError(f"lane capacities {cap.tolist()} differ from {self.capacity.tolist()}")
        for name in STATE_COLUMNS:
            arr = np.asarray(state[name])
            if arr.shape != (self.num,) or arr.dtype.kind not in "iu":
                raise ValueError(f"lane state '{name}' must be {self.num} integers")
        lengths, cursor = np.asarray(state["lengths"]), np.asarray(state["cursor"])
        if np.any(lengths < 0) or np.any(lengths > self.capacity):
            raise ValueError("lane lengths out of range")
        if self.total == 0:  # ReplayBuffer(0): nothing but zeros to check
            if any(np.asarray(state[name]).any() for name in (*STATE_COLUMNS, "ep_return")):
                raise ValueError("a buffer of size 0 has a lane state of zeros")
            return
        if np.any(cursor < 0) or np.any(cursor >= self.capacity):
            raise ValueError("lane cursors out of range")
        not_full = lengths < self.capacity
        if np.any(cursor[not_full] != lengths[not_full] % self.capacity[not_full]):
            raise ValueError("lane cursor and length disagree")
        for name in ("last", "ep_start"):
            arr = np.asarray(state[name])
            if np.any(arr < 0) or np.any(arr >= self.capacity):
                raise ValueError(f"lane state '{name}' points outside its lane")
        cap = self.capacity
        last, ep_len = np.asarray(state["last"]), np.asarray(state["ep_len"])
        ep_start = np.asarray(state["ep_start"])
        stored = lengths > 0
        if np.any(last[stored] != (cursor[stored] - 1) % cap[stored]) or np.any(last[~stored]):
            raise ValueError("lane state 'last' is not the slot before the cursor")
        if np.any(ep_len < 0):
            raise ValueError("lane state 'ep_len' is negative")
        # The running episode starts at a stored slot, or at the cursor when it has not
        # begun (copies by update() or cache commits move the cursor but book no episode).
        if np.any(ep_start[not_full] > lengths[not_full]):
            raise ValueError("lane state 'ep_start' points at a slot that holds nothing")
        ep_return = np.asarray(state["ep_return"])
        if ep_return.shape[:1] != (self.num,) or ep_return.dtype.kind not in "fiu":
            raise ValueError("lane state 'ep_return' must hold one number per lane")
        if ep_return.ndim > 1 + 8 or ep_return.size > self.num * (1 << 20):
            raise ValueError("lane state 'ep_return' has an impossible reward shape")
        if "generation" in state:
            gen = np.asarray(state["generation"])
            if gen.shape != (self.total,) or gen.dtype.kind not in "iu" or np.any(gen < 0):
                raise ValueError(f"lane state 'generation' must be {self.total} counts >= 0")
        writes = state.get("writes", 0)
        if isinstance(writes, bool) or not isinstance(writes, int | np.integer) or writes < 0:
            raise ValueError(f"lane state 'writes' must be a count >= 0, got {writes!r}")

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Adopt ``state`` (checked first; nothing changes if it is refused)."""
        self.check_state(state)
        ep_return = np.asarray(state["ep_return"], dtype=np.float64)
        self.set_reward_shape(ep_return.shape[1:])
        for col, name in enumerate(STATE_COLUMNS):
            self.table[:, col] = np.asarray(state[name], dtype=np.int64)
        self.returns[...] = ep_return.reshape(self.returns.shape)
        if "generation" in state:
            self.generation[:] = np.asarray(state["generation"], dtype=np.int64)
        else:
            self.generation[:] = 0
        self.clock[0] = int(state.get("writes", 0))

    def bump(self, slots: np.ndarray) -> None:
        """``slots`` hold new data (or none): move their generations and the clock on."""
        self.generation[slots] += 1
        self.clock[0] += 1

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

    def is_stored(self, slots: np.ndarray) -> np.ndarray:
        """Whether each global slot (in range) holds a transition."""
        lane = self.lane_of(slots)
        return (slots - self.offset[lane]) < self.lengths[lane]

    def stored_in_order(self) -> np.ndarray:
        """Global slots of every stored transition, lane by lane, oldest first within a lane."""
        parts = [self.lane_order(int(j)) for j in np.flatnonzero(self.lengths)]
        if not parts:
            return np.zeros(0, dtype=np.int64)
        return np.concatenate(parts)

    def newest(self) -> np.ndarray:
        """Global slot of each lane's newest transition."""
        return self.offset + self.last

    def lane_of(self, index: np.ndarray) -> np.ndarray:
        """Lane id of each global slot."""
        return np.searchsorted(self.edges, index, side="right") - 1

    def view(self, lane: int) -> LaneState:
        """A one-lane state over lane ``lane``'s rows of these arrays (writes go through)."""
        return _LaneStateView(self, lane)


class _LaneStateView(LaneState):
    """One lane of a :class:`LaneState`, with lane-local slots; shares the owner's arrays.

    The running returns are read through the owner each time, so a view stays
    true when the owner's returns are widened for vector rewards.
    """

    def __init__(self, owner: LaneState, lane: int) -> None:
        sl = slice(lane, lane + 1)
        self._owner = owner
        self._lane = lane
        self.num = 1
        self.total = int(owner.capacity[lane])
        self.capacity = owner.capacity[sl]
        self.edges = np.array([0, self.total], dtype=np.int64)
        self.offset = self.edges[:-1]
        self.table = owner.table[sl]
        lo = int(owner.edges[lane])
        self.generation = owner.generation[lo : lo + self.total]
        self.clock = owner.clock
        self.clocked = owner.clocked  # views never write
        self._bind_columns()

    @property
    def returns(self) -> np.ndarray:
        return self._owner.returns[self._lane : self._lane + 1]

    @property
    def rew_shape(self) -> tuple[int, ...]:
        return self._owner.rew_shape
