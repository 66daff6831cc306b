"""Sampled indices that remember which transitions they named.

``sample`` on a buffer that takes priority updates returns its indices as a
plain ``int64`` array whose memory belongs to a :class:`StampedSlots`
holder, which also keeps the generation of every sampled slot and the
buffer's write clock at that moment. When that very array comes back to
``update_weight`` (the usual ``update_weight(indices, td)``), the update
knows exactly which transitions were sampled, and one for a slot rewritten
since is ignored; if the clock did not move, nothing was rewritten and no
slot needs checking. Anything else (a slice, a copy, a tensor) is applied as
it is: its generations are unknown.
"""

from __future__ import annotations

import numpy as np

__all__ = ["StampedSlots", "stamp_of", "stamped"]


class StampedSlots(np.ndarray):
    """Owner of the memory of sampled indices: their generations and the write clock."""

    generation: np.ndarray
    clock: int


_new = np.ndarray.__new__  # a holder must own its memory, so it is made directly
_INT64 = np.dtype(np.int64)


def stamped(size: int, clock: int) -> tuple[np.ndarray, np.ndarray]:
    """``(indices, generations)``: two empty int64 arrays of ``size``, linked as above."""
    holder = _new(StampedSlots, (size,), _INT64)
    holder.generation = generations = np.empty(size, dtype=_INT64)
    holder.clock = clock
    return holder.view(np.ndarray), generations


def stamp_of(index: object) -> StampedSlots | None:
    """The holder of ``index`` if it is the very array ``sample`` returned, else None."""
    if type(index) is not np.ndarray:
        return None
    base = index.base
    # A plain array whose base is a holder is a view made from the holder itself
    # (views of that view have the view as base; slices of the holder keep its
    # type): the same elements in the same order, if it has them all.
    if type(base) is not StampedSlots or index.size != base.size:
        return None
    return base
