"""What the compiled commit works on: its descriptor, and the layouts compiled for it.

:mod:`replaybuf.core.commit_kernels` describes the commit itself. This module
builds the int64 *descriptor* that tells the kernels where every array lives
(:func:`describe`) and compiles the kernels for one input layout
(:func:`compile_layout`), by calling them once on a descriptor that makes
them return at once: numba specialises a function when it is first called
with new argument types, and that is the only way to specialise one that
takes ``*values``. Between such compilations the kernels' dispatchers do not
compile, so a call whose argument types were not compiled
raises ``TypeError`` instead of compiling behind the caller's back; the
writer then takes the planning path.

The descriptor holds raw addresses. It is valid while the arrays it names
are: the writer keeps them alive (:attr:`Descriptor.arrays`) and rebuilds the
descriptor whenever its backing's :attr:`~replaybuf.core.backing.Backing.array_epoch`
moves (an array allocated, released or mapped anew, the column tree changed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np

from replaybuf.core.lazy import imported

__all__ = [
    "Descriptor",
    "JournalArrays",
    "LockFields",
    "TreeHook",
    "compile_layout",
    "describe",
    "kernels",
]

_loaded: list[ModuleType] = []


def kernels() -> ModuleType:
    """:mod:`replaybuf.core.commit_kernels` (its per-add entries compile only through
    :func:`compile_layout`)."""
    if _loaded:
        return _loaded[0]
    module = imported("replaybuf.core.commit_kernels")
    _loaded.append(module)
    return module


@dataclass(frozen=True)
class TreeHook:
    """A sum tree that newly written slots enter (a prioritized sampler's).

    Their leaves get ``scalars[1] ** alpha[0]`` (the largest priority so far,
    read at each commit: another process may have raised it); ``mins`` is
    the min-tree or None.
    """

    sums: np.ndarray
    mins: np.ndarray | None
    bound: int
    scalars: np.ndarray
    alpha: np.ndarray


@dataclass(frozen=True)
class LockFields:
    """What a commit needs to take a file-backed buffer's cross-process lock itself.

    ``fd`` is the lock file's descriptor (``kind`` 0: the commit ``flock``s it)
    or the address of a robust mutex (``kind`` 1: a shared-memory buffer's);
    the caller holds the buffer's thread lock, so no other thread of the
    process uses it meanwhile. ``sync`` is the directory's epoch array and
    ``epoch`` the epoch the caller's arrays are of.
    """

    fd: int
    sync: np.ndarray
    epoch: int
    kind: int = 0


def flock_address() -> int:
    """The address of libc's ``flock`` (what a commit calls to take the lock)."""
    global _flock
    if _flock is None:
        import ctypes

        _flock = int(ctypes.cast(ctypes.CDLL(None).flock, ctypes.c_void_p).value or 0)
    return _flock


_flock: int | None = None


def mutex_functions() -> tuple[int, int, int, int]:
    """The addresses of ``pthread_mutex_lock``, ``_unlock``, ``_consistent``; EOWNERDEAD."""
    from replaybuf.core import robustmutex

    return robustmutex.functions()


@dataclass(frozen=True)
class JournalArrays:
    """The undo journal's arrays a commit writes (see :mod:`replaybuf.core.journal`).

    ``kept`` pairs each per-slot array (the columns, then the tree's leaves)
    with the journal's rows for it; the first ``columns`` of them are columns.
    """

    head: np.ndarray
    slots: np.ndarray
    table: np.ndarray
    returns: np.ndarray
    kept: list[tuple[np.ndarray, np.ndarray]]
    snapshot: np.ndarray
    dirty: np.ndarray | None
    columns: int


class Descriptor:
    """An int64 descriptor (:attr:`array`) and the arrays it points into (kept alive)."""

    __slots__ = ("array", "arrays", "epoch", "lock_epoch", "lock_fd")

    def __init__(self, array: np.ndarray, arrays: list[np.ndarray], epoch: int) -> None:
        self.array = array
        self.arrays = arrays
        self.epoch = epoch
        # A locking descriptor's lock (descriptor or mutex address) and the directory epoch
        # its commit expects to find (another, and the commit refuses: it is made again).
        self.lock_fd = -1
        self.lock_epoch = -1


def _addr(arr: np.ndarray) -> int:
    if not arr.flags.c_contiguous:
        raise ValueError("the compiled commit writes C-contiguous arrays only")
    return int(arr.ctypes.data)


def describe(
    lanes: Any,
    steps: list[np.ndarray] | None,
    values: list[Any],
    journal: JournalArrays | None,
    tree: TreeHook | None,
    epoch: int,
    lock: LockFields | None = None,
) -> Descriptor:
    """The descriptor of one writer's arrays (see :mod:`replaybuf.core.commit_kernels`).

    ``lanes`` is a :class:`~replaybuf.core.lanes.LaneState`; ``steps`` the
    ``terminated``, ``truncated``, ``done`` and ``rew`` columns (None: the
    kernels do not write them); ``values`` the column of each input value,
    in the order the values are passed (an array, or a
    :class:`~replaybuf.core.compressed.CompressedColumn`); ``lock`` what the commit needs to
    take the cross-process lock itself (None: its caller holds it).
    """
    k = kernels()
    keep: list[np.ndarray] = []
    nkeep = len(journal.kept) if journal is not None else 0
    size = k.HEADER + nkeep * k.KEEP_WIDTH + len(values) * k.VALUE_WIDTH
    d = np.zeros(size, dtype=np.int64)

    def at(arr: np.ndarray) -> int:
        keep.append(arr)
        return _addr(arr)

    d[k.D_SIZE] = size
    for field, address in k.shared_parts().items():
        d[field] = address
    d[k.D_TABLE] = at(lanes.table)
    d[k.D_LANES] = lanes.num
    d[k.D_EDGES] = at(lanes.edges)
    d[k.D_GEN] = at(lanes.clocked)
    d[k.D_TOTAL] = lanes.total
    d[k.D_RETURNS] = at(lanes.returns)
    d[k.D_K] = lanes.returns.shape[1]
    if steps is not None:
        term, trunc, done, rew = steps
        d[k.D_TERM], d[k.D_TRUNC], d[k.D_DONE] = at(term), at(trunc), at(done)
        d[k.D_REW] = at(rew)
        d[k.D_REW_KIND] = k.REW_F32 if rew.dtype == np.float32 else k.REW_F64
    if journal is not None:
        d[k.D_JHEAD] = at(journal.head)
        d[k.D_JSLOTS] = at(journal.slots)
        d[k.D_JCAP] = journal.slots.shape[0]
        d[k.D_JTABLE] = at(journal.table)
        d[k.D_JRETURNS] = at(journal.returns)
        d[k.D_SNAP] = at(journal.snapshot)
        if journal.dirty is not None:
            d[k.D_DIRTY] = at(journal.dirty)
    d[k.D_NKEEP] = nkeep
    d[k.D_KEEP_COLUMNS] = journal.columns if journal is not None else 0
    d[k.D_KEEP] = base = k.HEADER
    if journal is not None:
        for i, (source, rows) in enumerate(journal.kept):
            at_ = base + i * k.KEEP_WIDTH
            d[at_] = at(source)
            d[at_ + 1] = source.strides[0] if source.ndim else source.itemsize
            d[at_ + 2] = at(rows)
    if _crash is not None:
        d[k.D_CRASH] = at(_crash)
    if lock is not None and lock.kind == k.LOCK_MUTEX:
        d[k.D_LOCK] = lock.fd
        d[k.D_LOCK_KIND] = k.LOCK_MUTEX
        d[k.D_FLOCK], d[k.D_UNLOCK], d[k.D_CONSISTENT], d[k.D_OWNERDEAD] = mutex_functions()
    elif lock is not None:
        d[k.D_LOCK] = lock.fd + 1
        d[k.D_FLOCK] = flock_address()
    if lock is not None:
        d[k.D_SYNC] = at(lock.sync)
        d[k.D_SYNC_EPOCH] = lock.epoch
    if tree is not None:
        d[k.D_TREE_SUM] = at(tree.sums)
        d[k.D_TREE_MIN] = 0 if tree.mins is None else at(tree.mins)
        d[k.D_TREE_BOUND] = tree.bound
        d[k.D_TREE_SCALARS] = at(tree.scalars)
        d[k.D_TREE_ALPHA] = at(tree.alpha)
    d[k.D_NVAL] = len(values)
    d[k.D_VAL] = base = k.HEADER + nkeep * k.KEEP_WIDTH
    for i, column in enumerate(values):
        at_ = base + i * k.VALUE_WIDTH
        row = column.shape[1:]
        if len(row) > k.MAX_DIMS:
            raise ValueError("a column of more than MAX_DIMS dimensions per row")
        if type(column) is np.ndarray:
            d[at_ + k.V_ADDR] = at(column)
            d[at_ + k.V_CODE] = k.DTYPE_CODES.get(column.dtype.name, -1)
        else:  # a compressed column: its own descriptor
            fields, arrays = column.commit_fields()
            keep.extend(arrays)
            d[at_ + k.V_ADDR] = at(fields)
            d[at_ + k.V_CODE] = k.C_COMPRESSED
        d[at_ + k.V_ROW] = math.prod(row) * column.dtype.itemsize
        d[at_ + k.V_NDIM] = len(row)
        d[at_ + k.V_DIMS : at_ + k.V_DIMS + len(row)] = row
    return Descriptor(d, keep, epoch)


# The kill tests' countdown (see crash_countdown); None in use.
_crash: np.ndarray | None = None


def crash_countdown(cell: np.ndarray | None) -> None:
    """A test hook: descriptors made from now on count down ``cell[0]`` at every point of
    a commit where a process may die, and exit the process (status
    :data:`~replaybuf.core.commit_kernels.CRASH_EXIT`, no clean-up, as ``kill -9``
    would) when it reaches 0. ``cell`` is an int64 array ``[countdown, 0]``; None
    turns the hook off. A test shares the cell with its own countdown of Python steps.
    """
    global _crash
    if cell is not None:
        import ctypes

        libc = ctypes.CDLL(None)
        cell[1] = ctypes.cast(libc._exit, ctypes.c_void_p).value
    _crash = cell


# A descriptor whose value offset is 0 makes the per-add entries return at once.
_DRY = np.zeros(64, dtype=np.int64)
# Entries by (one transition?, kinds of the arguments): see :func:`entry`.
_entries: dict[tuple[bool, tuple[str, ...]], Any] = {}


def entry(one: bool, kinds: tuple[str, ...]) -> Any:
    """The per-add entry (:func:`add_one` if ``one``, else :func:`add_rows`) for arguments
    of ``kinds``: ``"array"``, or the one scalar type class a position takes (``"i8"``...).

    Each kind tuple has a dispatcher of its own. numba's dispatcher picks, for
    argument types it has not compiled, a compiled signature it can convert
    them to, and converts scalars unsafely (an int64 into an int8, a float
    into an int); within one kind tuple every scalar position has one type,
    so the only conversions left are between array layouts, which keep the
    values.
    """
    key = (one, kinds)
    found = _entries.get(key)
    if found is None:
        from numba import njit

        k = kernels()
        source = (k.add_one if one else k.add_rows).py_func
        found = _entries[key] = njit(cache=True, nogil=True)(source)
    return found


def compile_layout(one: bool, kinds: tuple[str, ...], args: tuple[Any, ...]) -> Any:
    """Specialise the entry for ``kinds`` to ``args`` (the arguments after the descriptor
    and output arrays) and return it; nothing is written."""
    dispatcher = entry(one, kinds)
    dispatcher.disable_compile(False)
    try:
        if one:
            dispatcher(_DRY, np.zeros((3, 1), dtype=np.int64), *args)
        else:
            dispatcher(_DRY, np.zeros((3, 1), dtype=np.int64), np.zeros(1), *args)
    finally:
        if dispatcher.signatures:  # numba refuses to disable a dispatcher with none
            dispatcher.disable_compile(True)
    return dispatcher
