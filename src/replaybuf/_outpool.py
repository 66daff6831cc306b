"""Reused memory for large sampled batches.

A fresh multi-megabyte array comes from the kernel as untouched pages: with
glibc's default thresholds a stacked-frame batch spends most of its time in
page faults, not in copying. This pool keeps a few large blocks and hands
one out again once no array made from it is alive any more (its reference
count says so), so steady-state sampling writes into warm memory. Nothing
that is still referenced is ever reused.
"""

from __future__ import annotations

import math
import sys
import threading

import numpy as np

# Below this, malloc serves requests from the heap anyway.
_MIN_BYTES = 256 * 1024
_MAX_BLOCKS = 8
_MAX_TOTAL = 512 * 1024 * 1024

_lock = threading.Lock()
_blocks: list[np.ndarray] = []
# References a free block has: the list's and getrefcount's argument (the loop
# variable makes three).
_FREE_REFS = 3


def pooled(shape: tuple[int, ...], dtype: np.dtype) -> bool:
    """Whether :func:`empty` would serve this request from the pool."""
    return not dtype.hasobject and math.prod(shape) * dtype.itemsize >= _MIN_BYTES


def empty(shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
    """An uninitialised array like ``np.empty(shape, dtype)``, from a reused block if large."""
    dtype = np.dtype(dtype)
    nbytes = math.prod(shape) * dtype.itemsize
    if nbytes < _MIN_BYTES or dtype.hasobject:
        return np.empty(shape, dtype)
    with _lock:
        for block in _blocks:
            if block.nbytes >= nbytes and sys.getrefcount(block) == _FREE_REFS:
                return block[:nbytes].view(dtype).reshape(shape)
        block = np.empty(nbytes, dtype=np.uint8)
        _blocks.append(block)
        while len(_blocks) > _MAX_BLOCKS or sum(b.nbytes for b in _blocks) > _MAX_TOTAL:
            _blocks.pop(0)
        return block[:nbytes].view(dtype).reshape(shape)
