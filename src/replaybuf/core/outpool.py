"""Reused memory for large sampled batches.

A fresh multi-megabyte array comes from the kernel as untouched pages: with
glibc's default thresholds a stacked-frame batch spends most of its time in
page faults, not in copying. This pool keeps a few large blocks and hands
them out again, so steady-state sampling writes into warm memory.

Ownership is explicit: every handout is a view of a block through a fresh
*handout owner* (an array of its own type, :class:`_Handout`). NumPy keeps
a view's ``base`` chain at the first array of another type, so every array
derived from a handout (slices, reshapes, dtype views) holds the owner
alive; the pool keeps only a weak reference to it. A block is handed out
again only once its owner has been collected, that is, once no array that
sees its memory is alive. Nothing that is still referenced is ever reused.
"""

from __future__ import annotations

import math
import threading
import weakref
from typing import Any

import numpy as np

# Below this, malloc serves requests from the heap anyway.
MIN_BYTES = 256 * 1024
_MAX_BLOCKS = 8
_MAX_TOTAL = 512 * 1024 * 1024


class _Block(np.ndarray):
    """Memory of one pool block (its own type, so the views' base chains stop at owners)."""


class _Handout(np.ndarray):
    """Owner of one handout of a block; the block is free once this is collected."""


class _Entry:
    __slots__ = ("block", "owner")

    def __init__(self, block: _Block) -> None:
        self.block = block
        self.owner: weakref.ref[_Handout] | None = None

    def free(self) -> bool:
        return self.owner is None or self.owner() is None


_lock = threading.Lock()
_entries: list[_Entry] = []


def pooled(shape: tuple[int, ...], dtype: np.dtype) -> bool:
    """Whether :func:`empty` would serve this request from the pool."""
    return not dtype.hasobject and math.prod(shape) * dtype.itemsize >= MIN_BYTES


def empty(shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
    """An uninitialised array like ``np.empty(shape, dtype)``, from a reused block if large."""
    if type(dtype) is not np.dtype:
        dtype = np.dtype(dtype)
    nbytes = math.prod(shape) * dtype.itemsize
    if nbytes < MIN_BYTES or dtype.hasobject:
        return np.empty(shape, dtype)
    with _lock:
        entry = None
        for e in _entries:  # a plain loop: this runs on every large sample
            if e.block.nbytes >= nbytes and (e.owner is None or e.owner() is None):
                entry = e
                break
        if entry is None:
            entry = _Entry(_Block((nbytes,), dtype=np.uint8))
            _entries.append(entry)
            while len(_entries) > _MAX_BLOCKS or sum(e.block.nbytes for e in _entries) > _MAX_TOTAL:
                _entries.pop(0)
        owner = entry.block[:nbytes].view(_Handout)
        entry.owner = weakref.ref(owner)
        return owner.view(np.ndarray).view(dtype).reshape(shape)


def block_of(array: np.ndarray) -> np.ndarray | None:
    """The pool block whose memory ``array`` (a handout or a view of one) uses, or None."""
    base: Any = array
    while isinstance(base, np.ndarray) and not (type(base) is _Block and base.flags.owndata):
        base = base.base
    return base if isinstance(base, _Block) else None
