"""Sampled indices that remember which transitions they named.

``sample`` on a buffer that takes priority updates returns its indices as a
plain ``int64`` array whose memory belongs to a :class:`StampedSlots`
holder, which also keeps the generation of every sampled slot. When that very
array comes back to ``update_weight`` (the usual ``update_weight(indices,
td)``), the update knows exactly which transitions were sampled, and one
for a slot rewritten since is ignored. Anything else (a slice, a copy, a
tensor) is applied as it is: its generations are unknown.
"""

from __future__ import annotations

import numpy as np

__all__ = ["StampedSlots", "generations_of", "stamped"]


class StampedSlots(np.ndarray):
    """Owner of the memory of sampled indices; ``generation`` holds their generations."""

    generation: np.ndarray


def stamped(size: int) -> tuple[np.ndarray, np.ndarray]:
    """``(indices, generations)``: two empty int64 arrays of ``size``, linked as above."""
    holder = StampedSlots((size,), dtype=np.int64)
    holder.generation = np.empty(size, dtype=np.int64)
    return holder.view(np.ndarray), holder.generation


def generations_of(index: object) -> np.ndarray | None:
    """The generations recorded for ``index`` when it was sampled, or None if unknown."""
    base = getattr(index, "base", None)
    if type(base) is not StampedSlots:
        return None
    assert isinstance(index, np.ndarray)
    # Same shape and stride inside one buffer of that size: the same elements in order.
    if index.shape != base.shape or index.strides != base.strides:
        return None
    return base.generation
