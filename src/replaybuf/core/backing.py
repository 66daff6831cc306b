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
- :attr:`Backing.array_epoch` moves on whenever an array is allocated, released or
  mapped anew (and when the column tree changes): whoever keeps the
  addresses of arrays (the compiled commit's descriptor) rebuilds them then.
"""

from __future__ import annotations

import contextlib
from abc import ABC, abstractmethod
from typing import Any, ClassVar

import numpy as np

__all__ = ["STORAGES", "Backing", "RamBacking", "make_backing"]


class Backing(ABC):
    """Allocates, and keeps track of, the named arrays of one buffer."""

    kind: ClassVar[str]
    # Moves on when an array appears, goes or moves (see the module docstring).
    array_epoch: int = 0
    # The buffer's lock, when other processes write its arrays: compressed columns are read
    # holding it (acquiring it brings the buffer up to date with their changes).
    read_lock: Any = None

    @abstractmethod
    def allocate(self, name: str, shape: tuple[int, ...], dtype: Any, fill: Any = 0) -> np.ndarray:
        """A new array ``name`` of ``shape`` and ``dtype``, every element ``fill``."""

    @abstractmethod
    def names(self) -> list[str]:
        """Names of the arrays allocated so far, in allocation order."""

    @abstractmethod
    def release(self, name: str) -> None:
        """Forget array ``name`` (a column that is being replaced); unknown names are ignored."""

    def shape_of(self, name: str) -> tuple[int, ...] | None:
        """Shape of the array ``name`` that this backing already holds from before (reopened)."""
        return None

    def set_meta(self, key: str, value: Any) -> None:
        """Keep plain data beside the arrays (what a reopened buffer needs; nothing for RAM)."""
        return None

    def __getitem__(self, name: str) -> np.ndarray:
        """The array allocated as ``name`` (KeyError if none)."""
        raise KeyError(name)

    def __contains__(self, name: object) -> bool:
        return name in self.names()

    def get_meta(self, key: str) -> Any:
        """What :meth:`set_meta` kept under ``key`` (None if nothing)."""
        return None

    def flush(self) -> None:
        """Make what was written durable (nothing to do for RAM)."""
        return None

    def changes(self) -> contextlib.AbstractContextManager[None]:
        """A context whose allocations, releases and meta changes a process killed
        inside leaves undone as a whole (files; RAM has nothing to undo)."""
        return contextlib.nullcontext()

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
        self.array_epoch += 1
        return arr

    def names(self) -> list[str]:
        return list(self._arrays)

    def release(self, name: str) -> None:
        self._arrays.pop(name, None)
        self.array_epoch += 1

    def __getitem__(self, name: str) -> np.ndarray:
        return self._arrays[name]


STORAGES = ("ram", "memmap", "shared")


def make_backing(kind: str, path: str | None = None) -> Backing:
    """A new, empty backing of ``kind``: ``"ram"``, ``"memmap"`` (in directory ``path``)
    or ``"shared"`` (a fresh directory under ``/dev/shm``; ``path`` chooses another)."""
    if kind == "ram":
        if path is not None:
            raise ValueError("path is for storage='memmap' or 'shared', not 'ram'")
        return RamBacking()
    if kind not in STORAGES:
        raise ValueError(f"storage must be one of {list(STORAGES)}, got {kind!r}")
    if kind == "memmap" and path is None:
        raise ValueError("storage='memmap' needs path=DIR, the directory the buffer lives in")
    from replaybuf.core.filebacking import FileBacking

    return FileBacking.create(path, kind)
