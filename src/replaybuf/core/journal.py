"""The undo journal of a buffer whose arrays outlive its process (memory-mapped, shared).

A process can die (``kill -9``) at any instruction of an add. So that the
buffer it leaves is still consistent, every write first keeps what it will
overwrite, in arrays of the same backing (``journal/...``):

- before the first slot of an operation is touched: the lane table and the
  running returns;
- before slots are written: their rows of every column and of the per-slot
  arrays registered with it (:class:`SlotHooks`: a sampler's priorities),
  then their count; only then is the state set to "add in flight". The
  compiled commit makes these copies in the same call as the write. A slot
  that held nothing when the operation began (a fill) is kept as
  ``-1 - slot`` without its column rows, and rolling back clears it: a
  fill copies each row once.

When the operation has finished, the state goes back to idle (one store).
Whoever next takes the buffer's lock (another process of a shared buffer,
or :meth:`~replaybuf.ReplayBuffer.open` of a memory-mapped one) and finds
the state not idle knows that the holder died half-way, and rolls the
operation back: the kept rows, lane table, returns and priorities are
written back, so each transition is wholly there or absent, and pointers
and episode statistics agree with the data. The transitions the dead
operation was adding are the ones dropped.

Other operations: ``update_weight`` in flight leaves only the priority tree
to rebuild from its leaves; a reset in flight is finished; the rare whole-
buffer operations (``set_batch``, ``update``, loading a state) are marked,
and an interruption of one is reported as a damaged buffer.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from replaybuf.core.backing import Backing
from replaybuf.core.commit import JournalArrays
from replaybuf.core.lanes import STATE_COLUMNS, LaneState
from replaybuf.core.storage import ColumnStorage

__all__ = ["IDLE", "Journal", "Recovery", "SlotHooks"]

IDLE, ADD, TREE, RESET, OTHER = 0, 1, 2, 3, 4
_STATE, _COUNT, _ADDED, _DETAIL = 0, 1, 2, 3
_LENGTH = STATE_COLUMNS.index("lengths")  # the lane table's column of lengths
_OPS = {ADD: "add", TREE: "update_weight", RESET: "reset", OTHER: "a whole-buffer operation"}
# Names of the whole-buffer operations (stored as their index in the journal head).
OTHER_OPS = ("set_batch", "update", "load_state_dict", "set_array_at_key", "dropnull", "other")


@dataclass(frozen=True)
class Recovery:
    """What a rollback found: the operation a dead process left half-way, and its cost.

    Attributes
    ----------
    operation:
        ``"add"``, ``"update_weight"`` or ``"reset"``.
    dropped:
        Transitions that operation was adding, now absent.
    slots:
        Slots written back to what they held before it.
    """

    operation: str
    dropped: int
    slots: int


@dataclass(frozen=True)
class SlotHooks:
    """Per-slot state beyond the columns that the journal keeps (a sampler's priorities).

    ``array()`` gives the per-slot float64 array (a view; None: there is none),
    which the journal keeps like a column; after writing kept values back,
    the journal calls ``restore(slots, values)`` so its owner fixes what it
    derives from them; ``rebuild()`` recomputes all of that after an
    interrupted update of the array.
    """

    array: Callable[[], np.ndarray | None]
    restore: Callable[[np.ndarray, np.ndarray], None]
    rebuild: Callable[[], None]


class Journal:
    """Keeps what an operation overwrites until it has finished (see the module docstring).

    The copies themselves are made by the compiled commit
    (:func:`replaybuf.core.commit_kernels.journal_keep`), from the arrays
    :meth:`arrays` describes; this class owns those arrays, makes room in
    them, marks the other operations and rolls back.
    """

    def __init__(
        self, backing: Backing, lanes: LaneState, storage: ColumnStorage, hooks: SlotHooks
    ) -> None:
        self.backing = backing
        self.lanes = lanes
        self.storage = storage
        self.hooks = hooks
        self._head = backing.allocate("journal/head", (4,), np.int64)
        # Read and written through memoryviews: Python ints, no NumPy scalar per access.
        self.head = self._head.data
        # A snapshot in progress (snapshot.py): [process id or 0, invalidated], and one
        # flag per slot written since it began.
        self._snap = backing.allocate("snapshot/state", (2,), np.int64)
        self.snap = self._snap.data
        self.dirty: np.ndarray | None = None
        self._columns: list[tuple[str, np.ndarray, np.ndarray]] = []
        self._version = -1
        self._rebind()

    def _rebind(self) -> None:
        """Take the journal's arrays from the backing again (another process grew them)."""
        self.dirty = self.backing["snapshot/dirty"] if "snapshot/dirty" in self.backing else None
        shape = self.backing.shape_of("journal/slots")
        cap = shape[0] if shape else 64
        self.slots = self._array("journal/slots", (cap,), np.int64)
        self.prio = self._array("journal/sampler", (cap,), np.float64)
        self.table = self._array("journal/table", self.lanes.table.shape, np.int64)
        # Kept at its width: a process killed between widening the lanes' returns and its
        # next touch() leaves it narrower, which touch() and recover() expect.
        kept = self.backing.shape_of("journal/returns")
        num = self.lanes.returns.shape[0]
        width = kept if kept is not None and len(kept) == 2 and kept[0] == num else None
        self.returns = self._array("journal/returns", width or self.lanes.returns.shape, np.float64)
        self._version = -1

    def _array(self, name: str, shape: tuple[int, ...], dtype: Any) -> np.ndarray:
        try:
            arr = self.backing[name]
        except KeyError:
            return self.backing.allocate(name, shape, dtype)
        if arr.shape == tuple(shape) and arr.dtype == np.dtype(dtype):
            return arr
        return self.backing.allocate(name, shape, dtype)

    @property
    def capacity(self) -> int:
        return int(self.slots.shape[0])

    def _column_pairs(self) -> list[tuple[str, np.ndarray, np.ndarray]]:
        """(path, column, its journal rows) for every leaf column, made as needed."""
        storage = self.storage
        if self._version == storage.version:
            return self._columns
        cap = self.capacity
        with self.backing.changes():  # new columns' kept rows in one manifest change
            self._columns = []
            for path, leaf in storage.leaves():
                column = _kept(leaf)
                name = f"journal/columns/{path}" + ("" if column is leaf else "@index")
                rows = self._array(name, (cap, *column.shape[1:]), column.dtype)
                self._columns.append((path, column, rows))
        self._version = storage.version
        return self._columns

    def arrays(self) -> JournalArrays:
        """The arrays a commit journals into (made or resized first, as needed)."""
        if self.returns.shape != self.lanes.returns.shape and self.head[_STATE] == IDLE:
            self.returns = self.backing.allocate(
                "journal/returns", self.lanes.returns.shape, np.float64
            )
        if self.dirty is None and "snapshot/dirty" in self.backing:
            self.dirty = self.backing["snapshot/dirty"]
        kept = [(column, rows) for _, column, rows in self._column_pairs()]
        columns = len(kept)
        state = self.hooks.array()
        if state is not None:
            kept.append((state, self.prio))
        return JournalArrays(
            self._head, self.slots, self.table, self.returns, kept, self._snap, self.dirty, columns
        )

    def grow(self, need: int) -> None:
        """Room for ``need`` kept rows (what is kept so far stays)."""
        cap = self.capacity
        if need <= cap:
            return
        new = max(need, 2 * cap)
        n = int(self.head[_COUNT]) if self.head[_STATE] == ADD else 0
        old = [(path, column, rows[:n].copy()) for path, column, rows in self._column_pairs()]
        kept_slots, kept_prio = self.slots[:n].copy(), self.prio[:n].copy()
        # One manifest change: a process killed half-way leaves the old arrays, whose
        # kept rows a pending operation's rollback needs, named and whole.
        with self.backing.changes():
            slots = self.backing.allocate("journal/slots", (new,), np.int64)
            prio = self.backing.allocate("journal/sampler", (new,), np.float64)
            slots[:n], prio[:n] = kept_slots, kept_prio
            pairs = []
            for path, column, rows in old:
                arr = self.backing.allocate(
                    f"journal/columns/{path}", (new, *column.shape[1:]), column.dtype
                )
                arr[:n] = rows
                pairs.append((path, column, arr))
        self.slots, self.prio, self._columns = slots, prio, pairs

    @property
    def count(self) -> int:
        """Rows kept by the operation in flight (0 when idle)."""
        return int(self.head[_COUNT]) if self.head[_STATE] == ADD else 0

    def mark(self, op: int, detail: int = 0) -> None:
        """An operation other than an add begins (``TREE``, ``RESET``, ``OTHER``)."""
        if self.snap[0]:
            self.snap[1] = 1  # a snapshot under way cannot follow a whole-buffer change
        head = self.head
        if head[_STATE] == IDLE:
            head[_DETAIL] = detail
            head[_STATE] = op

    # -- snapshots ----------------------------------------------------------------------------

    def mark_dirty(self, slots: np.ndarray) -> None:
        """``slots`` change while a snapshot is under way: it copies them again at its end."""
        if self.snap[0]:
            if self.dirty is None or self.dirty.shape[0] != self.lanes.total:
                self.dirty = self.backing["snapshot/dirty"]
            total = self.lanes.total
            self.dirty[slots[(slots >= 0) & (slots < total)]] = 1

    def begin_snapshot(self) -> None:
        """Start recording the slots written from now on (held lock; one snapshot at a time)."""
        owner = int(self.snap[0])
        if owner and owner != os.getpid() and _alive(owner):
            raise RuntimeError(f"process {owner} is taking a snapshot of this buffer")
        if self.dirty is None or self.dirty.shape[0] != self.lanes.total:
            self.dirty = self.backing.allocate("snapshot/dirty", (self.lanes.total,), np.uint8)
        else:
            self.dirty[...] = 0
        self.snap[1] = 0
        self.snap[0] = os.getpid()

    def end_snapshot(self) -> tuple[np.ndarray, bool]:
        """Stop recording: the slots written since :meth:`begin_snapshot`, and whether a
        whole-buffer operation (reset, ``set_batch``...) made the snapshot void."""
        assert self.dirty is not None
        written = np.flatnonzero(self.dirty)
        void = bool(self.snap[1])
        self.snap[0] = 0
        return written, void

    def mark_tree(self) -> None:
        """Priorities are about to change outside an add (``update_weight``)."""
        if self.head[_STATE] == IDLE:
            self.head[_STATE] = TREE

    def done_tree(self) -> None:
        if self.head[_STATE] == TREE:
            self.head[_STATE] = IDLE

    def done(self) -> None:
        """The operation has finished: nothing to roll back."""
        self.head[_STATE] = IDLE

    def abort(self) -> None:
        """An operation raised half-way: roll back what it wrote, in this process."""
        if self.head[_STATE] != IDLE:
            self.recover()

    @contextmanager
    def operation(self) -> Iterator[None]:
        """Mark the end of the operation inside; roll it back if it raises half-way."""
        try:
            yield
        except BaseException:
            if self.head[_STATE] != IDLE:
                self.recover()
            raise
        self.head[_STATE] = IDLE

    # -- rolling back -------------------------------------------------------------------------

    @property
    def pending(self) -> bool:
        return int(self.head[_STATE]) != IDLE

    def recover(self) -> Recovery | None:
        """Roll back (or finish) the operation left half-way; None if there is none.

        A reset is *not* finished here: the caller does it (it knows the sampler).
        Raises ValueError for an interrupted whole-buffer operation.
        """
        head = self.head
        state = int(head[_STATE])
        if state == IDLE:
            return None
        if state == OTHER:
            detail = int(head[_DETAIL])
            name = OTHER_OPS[detail] if 0 <= detail < len(OTHER_OPS) else "an operation"
            raise ValueError(
                f"a process died during {name} of this buffer, which cannot be rolled back: "
                "the buffer is damaged"
            )
        if state == TREE:
            self.hooks.rebuild()
            head[_STATE] = IDLE
            return Recovery("update_weight", 0, 0)
        if state == RESET:
            return Recovery("reset", 0, 0)  # the caller resets again, then calls done()
        if state != ADD:
            raise ValueError(f"the buffer's journal holds an unknown state {state}")
        n = int(head[_COUNT])
        if not 0 <= n <= self.capacity:
            raise ValueError(f"the buffer's journal holds {n} rows, more than it keeps")
        marked = self.slots[:n].copy()
        # ``-1 - slot``: the slot held nothing when the operation began (no rows kept).
        slots = np.where(marked < 0, -1 - marked, marked)
        if n and (slots.min() < 0 or slots.max() >= self.lanes.total):
            raise ValueError("the buffer's journal names slots outside the buffer")
        if n and self.table.shape == self.lanes.table.shape:
            # A slot is marked as holding nothing exactly when it lay past its lane's length
            # when the operation began (what the commit decided from the same table).
            edges = self.lanes.edges
            lane = np.searchsorted(edges, slots, side="right") - 1
            held = slots - edges[lane] < self.table[lane, _LENGTH]
            if not np.array_equal(held, marked >= 0):
                raise ValueError("the buffer's journal marks slots against its own lane table")
        # The first kept copy of a slot is what it held before the operation.
        uniq, first = np.unique(slots, return_index=True)
        empty = uniq[marked[first] < 0]
        kept = {id(column): rows for _, column, rows in self._column_pairs()}
        for _, leaf in self.storage.leaves():
            column = _kept(leaf)  # a compressed column: its index rows
            rows = kept.get(id(column))
            if rows is not None and rows.shape[1:] == column.shape[1:]:
                column[uniq] = rows[first]
                column[empty] = 0
            else:  # a column the operation itself added: those rows held nothing
                column[uniq] = 0
            if column is not leaf:
                leaf.restored()  # type: ignore[attr-defined]
        self.lanes.table[...] = self.table
        if self.returns.shape == self.lanes.returns.shape:
            self.lanes.returns[...] = self.returns
        kept_state = self.hooks.array()
        if kept_state is not None:
            kept_state[uniq] = self.prio[first]
        self.hooks.restore(uniq, self.prio[first])
        self.lanes.bump(uniq)
        dropped = int(head[_ADDED])
        head[_STATE] = IDLE
        return Recovery("add", dropped, int(uniq.size))


def _kept(leaf: Any) -> np.ndarray:
    """The per-slot array the journal keeps for a leaf: the column itself, or the one a
    column kind names (``journaled``: a compressed column's index rows, whose arenas are
    only ever written where no kept row points), told when its rows were written back
    (``restored()``)."""
    return getattr(leaf, "journaled", leaf)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
