"""Where a buffer's arrays live: one backing hands out every array a buffer owns.

A buffer never calls ``np.zeros`` for its state. Columns, the lane table,
running episode returns, slot generations, sampler trees, availability
flags and generator states are all allocated through one :class:`Backing`,
under a ``/``-separated name (``columns/obs``, ``lanes/table``,
``sampler/priority/sum``). Today the backing is RAM; memory-mapped files and
shared memory are further backings behind the same three calls, which is why
the names are stable: they are what such a backing puts on disk or in
``/dev/shm``.

Contract:

- :meth:`Backing.allocate` returns a fresh, writable, C-contiguous array,
  filled with ``fill`` (``None`` for object arrays). Allocating a name again
  replaces the old array (a column re-made by ``set_batch``, say).
- Arrays are never re-allocated behind a caller's back: clearing a buffer
  writes into them, so views of them stay true.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar

import numpy as np

__all__ = ["Backing", "RamBacking", "make_backing"]


class Backing(ABC):
    """Allocates, and keeps track of, the named arrays of one buffer."""

    kind: ClassVar[str]

    @abstractmethod
    def allocate(self, name: str, shape: tuple[int, ...], dtype: Any, fill: Any = 0) -> np.ndarray:
        """A new array ``name`` of ``shape`` and ``dtype``, every element ``fill``."""

    @abstractmethod
    def names(self) -> list[str]:
        """Names of the arrays allocated so far, in allocation order."""

    @abstractmethod
    def release(self, name: str) -> None:
        """Forget array ``name`` (a column that is being replaced); unknown names are ignored."""

    def flush(self) -> None:
        """Make what was written durable (nothing to do for RAM)."""
        return None

    def close(self) -> None:
        """Release every array (nothing to do for RAM: garbage collection frees it)."""
        return None


class RamBacking(Backing):
    """Arrays in this process's memory (numpy)."""

    kind = "ram"

    def __init__(self) -> None:
        self._arrays: dict[str, np.ndarray] = {}

    def allocate(self, name: str, shape: tuple[int, ...], dtype: Any, fill: Any = 0) -> np.ndarray:
        dtype = np.dtype(dtype)
        if dtype.hasobject:
            arr = np.full(shape, None, dtype=dtype)
        elif fill == 0:
            arr = np.zeros(shape, dtype=dtype)
        else:
            arr = np.full(shape, fill, dtype=dtype)
        self._arrays[name] = arr
        return arr

    def names(self) -> list[str]:
        return list(self._arrays)

    def release(self, name: str) -> None:
        self._arrays.pop(name, None)

    def __getitem__(self, name: str) -> np.ndarray:
        return self._arrays[name]


_BACKINGS: dict[str, type[Backing]] = {"ram": RamBacking}


def make_backing(kind: str) -> Backing:
    """A new, empty backing of ``kind`` (``"ram"``)."""
    cls = _BACKINGS.get(kind)
    if cls is None:
        raise ValueError(f"storage must be one of {sorted(_BACKINGS)}, got {kind!r}")
    return cls()
