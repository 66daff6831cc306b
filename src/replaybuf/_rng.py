"""The sampling generators of a buffer: MT19937 states in plain arrays.

A buffer owns ``count`` generators, each seeded like
``np.random.RandomState(seed)``: generator 0 is the buffer's own (it picks
lanes, priorities, permutations); for a many-lane buffer generator ``j + 1``
belongs to lane ``j``, as each sub-buffer of the reference has its own. The
hot draws run in :mod:`replaybuf._mt_kernels`; anything rarer borrows a real
``RandomState`` loaded with the same state and hands the state back, so
every draw comes from one consistent stream.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from types import ModuleType
from typing import Any

import numpy as np

_mt: ModuleType | None = None


def _kernels() -> ModuleType:
    global _mt
    if _mt is None:
        from replaybuf import _mt_kernels

        _mt = _mt_kernels
    return _mt


class Streams:
    """``count`` MT19937 generators seeded with ``seed``, state in arrays."""

    def __init__(self, seed: int, count: int) -> None:
        _, key, pos, has_gauss, gauss = np.random.RandomState(seed).get_state(legacy=True)
        self.keys = np.tile(np.asarray(key, dtype=np.uint32), (count, 1))
        self.pos = np.full(count, int(pos), dtype=np.int64)
        # The cached second normal of the Box-Muller pair, only used by borrowed draws.
        self.gauss = np.zeros((count, 2), dtype=np.float64)
        self.gauss[:, 0] = has_gauss
        self.gauss[:, 1] = gauss

    @classmethod
    def _from_arrays(cls, keys: np.ndarray, pos: np.ndarray, gauss: np.ndarray) -> Streams:
        streams = cls.__new__(cls)
        streams.keys, streams.pos, streams.gauss = keys, pos, gauss
        return streams

    def view(self, g: int) -> Streams:
        """One-generator streams over generator ``g``'s state (draws advance it here too)."""
        sl = slice(g, g + 1)
        return Streams._from_arrays(self.keys[sl], self.pos[sl], self.gauss[sl])

    # -- hot draws ------------------------------------------------------------------------------

    def integers(self, g: int, n: int, size: int) -> np.ndarray:
        """``RandomState.randint(0, n, size)`` from generator ``g``."""
        out = np.empty(size, dtype=np.int64)
        _kernels().integers(self.keys, self.pos, g, n, out)
        return out

    def uniform(self, g: int, size: int) -> np.ndarray:
        """``RandomState.random_sample(size)`` from generator ``g``."""
        out = np.empty(size, dtype=np.float64)
        _kernels().uniform(self.keys, self.pos, g, out)
        return out

    def lanes_then_slots(self, lengths: np.ndarray, offset: np.ndarray, size: int) -> np.ndarray:
        """Uniform slots over lanes, the reference's way (see ``_mt_kernels``)."""
        out = np.empty(size, dtype=np.int64)
        _kernels().lanes_then_slots(self.keys, self.pos, lengths, offset, out)
        return out

    # -- everything else ------------------------------------------------------------------------

    @contextmanager
    def borrowed(self, g: int) -> Iterator[np.random.RandomState]:
        """A ``RandomState`` in generator ``g``'s state; its draws are kept afterwards."""
        rs = np.random.RandomState()
        rs.set_state(self.state_tuple(g))
        try:
            yield rs
        finally:
            _, key, pos, has_gauss, gauss = rs.get_state(legacy=True)
            self.keys[g] = key
            self.pos[g] = pos
            self.gauss[g] = (has_gauss, gauss)

    def state_tuple(self, g: int) -> tuple[Any, ...]:
        """Generator ``g``'s state in ``RandomState.get_state()`` form."""
        return (
            "MT19937",
            self.keys[g].copy(),
            int(self.pos[g]),
            int(self.gauss[g, 0]),
            float(self.gauss[g, 1]),
        )

    def state_arrays(self) -> dict[str, np.ndarray]:
        """Copies of the state arrays (for files and snapshots)."""
        return {"keys": self.keys.copy(), "pos": self.pos.copy(), "gauss": self.gauss.copy()}

    def load_arrays(self, state: dict[str, np.ndarray]) -> None:
        """Adopt state arrays read from a file; raise ValueError if they do not fit."""
        keys = np.asarray(state["keys"])
        pos = np.asarray(state["pos"])
        gauss = np.asarray(state["gauss"])
        if keys.shape != self.keys.shape or pos.shape != self.pos.shape:
            raise ValueError(f"generator state has shape {keys.shape}, expected {self.keys.shape}")
        if gauss.shape != self.gauss.shape or ((pos < 0) | (pos > 624)).any():
            raise ValueError("generator state is malformed")
        self.keys[...] = keys.astype(np.uint32)
        self.pos[...] = pos
        self.gauss[...] = gauss
