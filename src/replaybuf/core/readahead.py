"""Read-ahead for memory-mapped columns: the pages of a sample's rows requested together.

A gather from files larger than the page cache faults on each row it reads,
one after the other: a sample of 32 rows from a cold file is some 32 disk
round trips per column. ``madvise(MADV_WILLNEED)`` on the pages of all the
rows first hands every read to the kernel at once (its readahead queues them
and returns without waiting), so the disk works on them in parallel and the
gather that follows finds them in the page cache, or arriving.

The hints are advice: they change no data, cannot fault, and a failed one
(an address no longer mapped, a system without ``madvise``) is ignored. Only
Linux and the BSDs/macOS get them; elsewhere :func:`advisor` gives None.
"""

from __future__ import annotations

import ctypes
import mmap
import sys
from collections.abc import Callable, Iterable

import numpy as np

__all__ = ["PAGE", "advisor", "page_runs", "row_runs", "will_need"]

PAGE = mmap.PAGESIZE
_WILLNEED = getattr(mmap, "MADV_WILLNEED", None)

_madvise: Callable[..., int] | None = None
_looked_up = False


def advisor() -> Callable[..., int] | None:
    """libc's ``madvise`` (address, length, advice) through ctypes, or None where there is none.

    ctypes releases the GIL for the call, so hints never hold up other threads.
    """
    global _madvise, _looked_up
    if not _looked_up:
        _looked_up = True
        if _WILLNEED is not None and sys.platform != "win32":
            try:
                fn = ctypes.CDLL(None, use_errno=True).madvise
            except (OSError, AttributeError):
                fn = None
            if fn is not None:
                fn.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
                fn.restype = ctypes.c_int
            _madvise = fn
    return _madvise


def row_runs(
    slots: np.ndarray, before: int, after: int, total: int
) -> tuple[np.ndarray, np.ndarray]:
    """``(lo, hi)``: sorted, disjoint row ranges ``[lo, hi)`` covering ``[s - before, s + after]``
    for every slot ``s`` (clipped to ``[0, total)``): the rows a gather of ``slots`` reads,
    frame stacks (``before``) and windows ahead (``after``) included."""
    flat = np.unique(np.asarray(slots, dtype=np.int64).reshape(-1))
    if flat.size == 0 or total <= 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    lo = np.clip(flat - before, 0, total)
    hi = np.clip(flat + after + 1, 0, total)
    # A new run starts where a range begins past the end of every range before it.
    reach = np.maximum.accumulate(hi)
    start = np.ones(lo.size, dtype=bool)
    start[1:] = lo[1:] > reach[:-1]
    first = np.flatnonzero(start)
    last = np.append(first[1:], lo.size) - 1
    return lo[first], reach[last]


def page_runs(
    address: int, row_bytes: int, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """``(start, length)`` in bytes of the page-aligned, merged runs holding rows ``[lo, hi)``
    of a column at ``address`` with rows of ``row_bytes``."""
    first = (address + lo * row_bytes) // PAGE
    stop = (address + hi * row_bytes - 1) // PAGE + 1
    keep = hi > lo
    first, stop = first[keep], stop[keep]
    if first.size == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty
    start = np.ones(first.size, dtype=bool)
    start[1:] = first[1:] > stop[:-1]  # runs that share or touch a page merge into one
    heads = np.flatnonzero(start)
    tails = np.append(heads[1:], first.size) - 1
    return first[heads] * PAGE, (stop[tails] - first[heads]) * PAGE


def will_need(columns: Iterable[np.ndarray], lo: np.ndarray, hi: np.ndarray) -> int:
    """Ask the kernel for rows ``[lo, hi)`` of every column; returns the hints issued.

    ``columns`` are arrays whose first axis is the row (any that is not a
    plain C-ordered array of numbers is skipped).
    """
    madvise = advisor()
    if madvise is None or lo.size == 0:
        return 0
    issued = 0
    for column in columns:
        if (
            type(column) is not np.ndarray
            or column.dtype.hasobject
            or not column.flags.c_contiguous
            or column.ndim == 0
            or column.nbytes == 0
        ):
            continue
        starts, lengths = page_runs(column.ctypes.data, column.strides[0], lo, hi)
        for start, length in zip(starts.tolist(), lengths.tolist(), strict=True):
            madvise(start, length, _WILLNEED)
            issued += 1
    return issued
