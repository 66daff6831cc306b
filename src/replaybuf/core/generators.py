"""The sampling generators of a buffer: MT19937 states in plain arrays.

A buffer owns ``count`` generators, each seeded like
``np.random.RandomState(seed)``: generator 0 is the buffer's own (it picks
lanes, priorities, permutations); for a many-lane buffer generator ``j + 1``
belongs to lane ``j``, as each sub-buffer of the reference has its own. The
hot draws run in :mod:`replaybuf.core.mt_kernels`; anything rarer borrows a
real ``RandomState`` loaded with the same state and hands the state back, so
every draw comes from one consistent stream.

The state arrays come from the buffer's backing (``rng/keys``, ``rng/pos``,
``rng/gauss``). Every method names its generator by the keyword ``stream``.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from replaybuf.core.backing import Backing
from replaybuf.core.lazy import mt_kernels


class Streams:
    """``count`` MT19937 generators seeded with ``seed``, state in arrays."""

    def __init__(self, seed: int, count: int, backing: Backing) -> None:
        _, key, pos, has_gauss, gauss = np.random.RandomState(seed).get_state(legacy=True)
        self.keys = backing.allocate("rng/keys", (count, len(key)), np.uint32)
        self.keys[...] = np.asarray(key, dtype=np.uint32)
        self.pos = backing.allocate("rng/pos", (count,), np.int64, fill=int(pos))
        # The cached second normal of the Box-Muller pair, only used by borrowed draws.
        self.gauss = backing.allocate("rng/gauss", (count, 2), np.float64)
        self.gauss[:, 0] = has_gauss
        self.gauss[:, 1] = gauss

    @classmethod
    def _from_arrays(cls, keys: np.ndarray, pos: np.ndarray, gauss: np.ndarray) -> Streams:
        streams = cls.__new__(cls)
        streams.keys, streams.pos, streams.gauss = keys, pos, gauss
        return streams

    def view(self, *, stream: int) -> Streams:
        """One-generator streams over generator ``stream``'s state (draws advance it here too)."""
        sl = slice(stream, stream + 1)
        return Streams._from_arrays(self.keys[sl], self.pos[sl], self.gauss[sl])

    # -- hot draws ------------------------------------------------------------------------------

    def integers(self, n: int, size: int, *, stream: int) -> np.ndarray:
        """``RandomState.randint(0, n, size)`` from generator ``stream``."""
        out = np.empty(size, dtype=np.int64)
        mt_kernels().integers(self.keys, self.pos, stream, n, out)
        return out

    def uniform(self, size: int, *, stream: int) -> np.ndarray:
        """``RandomState.random_sample(size)`` from generator ``stream``."""
        out = np.empty(size, dtype=np.float64)
        mt_kernels().uniform(self.keys, self.pos, stream, out)
        return out

    def lanes_then_slots(self, lengths: np.ndarray, offset: np.ndarray, size: int) -> np.ndarray:
        """Uniform slots over lanes, the reference's way (see ``_mt_kernels``)."""
        out = np.empty(size, dtype=np.int64)
        mt_kernels().lanes_then_slots(self.keys, self.pos, lengths, offset, out)
        return out

    # -- everything else ------------------------------------------------------------------------

    @contextmanager
    def borrowed(self, *, stream: int) -> Iterator[np.random.RandomState]:
        """A ``RandomState`` in generator ``stream``'s state; its draws are kept afterwards."""
        g = stream
        rs = np.random.RandomState()
        rs.set_state(self.state_tuple(stream=g))
        try:
            yield rs
        finally:
            _, key, pos, has_gauss, gauss = rs.get_state(legacy=True)
            self.keys[g] = key
            self.pos[g] = pos
            self.gauss[g] = (has_gauss, gauss)

    def state_tuple(self, *, stream: int) -> tuple[Any, ...]:
        """Generator ``stream``'s state in ``RandomState.get_state()`` form."""
        g = stream
        return (
            "MT19937",
            self.keys[g].copy(),
            int(self.pos[g]),
            int(self.gauss[g, 0]),
            float(self.gauss[g, 1]),
        )

    def state_dict(self) -> dict[str, np.ndarray]:
        """Copies of the state arrays."""
        return {"keys": self.keys.copy(), "pos": self.pos.copy(), "gauss": self.gauss.copy()}

    def check_state(self, state: dict[str, Any]) -> None:
        """Raise ValueError (naming the field) unless ``state`` fits these generators."""
        for name in ("keys", "pos", "gauss"):
            if name not in state:
                raise ValueError(f"generator state lacks '{name}'")
        keys, pos, gauss = (np.asarray(state[k]) for k in ("keys", "pos", "gauss"))
        if keys.shape != self.keys.shape or keys.dtype.kind not in "iu":
            raise ValueError(f"generator 'keys' must be {self.keys.shape} integers")
        if keys.size and (keys.min() < 0 or keys.max() > 0xFFFFFFFF):
            raise ValueError("generator 'keys' must be 32-bit words")
        # MT19937's state is the top bit of word 0 and words 1..623: all zero, it only
        # ever gives zeros (every draw would be slot 0).
        words = keys.astype(np.uint64, copy=False)
        if keys.size and ((words[:, 0] >> 31 == 0) & ~words[:, 1:].any(axis=1)).any():
            raise ValueError("generator 'keys' is the all-zero MT19937 state, which gives only 0")
        if pos.shape != self.pos.shape or pos.dtype.kind not in "iu":
            raise ValueError(f"generator 'pos' must be {self.pos.shape} integers")
        if ((pos < 0) | (pos > 624)).any():
            raise ValueError("generator 'pos' must lie in [0, 624]")
        if gauss.shape != self.gauss.shape or gauss.dtype.kind not in "fiu":
            raise ValueError(f"generator 'gauss' must be {self.gauss.shape} numbers")
        if not np.isfinite(gauss.astype(np.float64)).all():
            raise ValueError("generator 'gauss' must be finite")
        if gauss.size and not np.isin(gauss[:, 0], (0, 1)).all():
            raise ValueError("generator 'gauss' flags (a cached normal or not) must be 0 or 1")

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Adopt ``state`` (checked first; nothing changes if it is refused)."""
        self.check_state(state)
        self.keys[...] = np.asarray(state["keys"]).astype(np.uint32)
        self.pos[...] = np.asarray(state["pos"])
        self.gauss[...] = np.asarray(state["gauss"])
