"""Compiled loops of prioritized sampling: draw with stamps, update with staleness checks.

Imported lazily, through :func:`kernels` below, like the other kernel modules.
Slot generations (``generation``, see :mod:`replaybuf.core.lanes`) say which
transition a slot holds: draws record them, updates compare them.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from replaybuf.core.kernels import LENGTH, _lane_of
from replaybuf.core.tree_kernels import climb_both, climb_sum, sample_weighted

OK = -1


@njit(cache=True, nogil=True)
def draw_stamped(
    sums: np.ndarray,
    bound: int,
    us: np.ndarray,
    beta: float,
    p_min: float,
    generation: np.ndarray,
    out_slots: np.ndarray,
    out_gen: np.ndarray,
    weights: np.ndarray,
) -> int:
    """Proportional draws from uniforms ``us`` with importance weights and generations.

    ``out_slots`` receives the slots and ``out_gen`` their generations;
    weights as :func:`sample_weighted`. Returns -1 on success, else the
    search's status.
    """
    status = sample_weighted(sums, bound, us, beta, p_min, out_slots, weights)
    if status != OK:
        return status
    for k in range(us.shape[0]):
        out_gen[k] = generation[out_slots[k]]
    return OK


@njit(cache=True, nogil=True)
def stamp(
    slots: np.ndarray, generation: np.ndarray, out_slots: np.ndarray, out_gen: np.ndarray
) -> None:
    """Copy ``slots`` to ``out_slots`` with their generations in ``out_gen``."""
    for k in range(slots.shape[0]):
        slot = slots[k]
        out_slots[k] = slot
        out_gen[k] = generation[slot]


@njit(cache=True, nogil=True)
def update_priorities(
    sums: np.ndarray,
    mins: np.ndarray,
    bound: int,
    index: np.ndarray,
    error: np.ndarray,
    known: np.ndarray,
    alpha: float,
    eps: float,
    edges: np.ndarray,
    table: np.ndarray,
    generation: np.ndarray,
) -> tuple[int, int, float, float, int]:
    """Set the priorities of ``index`` to ``(|error| + eps) ** alpha``, skipping stale slots.

    ``known`` (empty: not known) holds the generation each ``index[k]`` had
    when it was sampled. An entry whose slot was rewritten since (its
    generation moved on) is stale: it is skipped and counted, never applied
    to the newer transition. Every entry is checked before the tree changes.
    ``mins`` is the min-tree, or empty.

    ``generation`` holds the slots' generations (the write clock may follow).

    Returns ``(status, position, largest, smallest, stale)``: status 0 is
    success, 1 an index that holds no transition (and is not stale), 2 a
    value that is not finite; ``position`` is the first bad entry; largest
    and smallest are of the applied ``|error| + eps``.
    """
    total = edges[-1]
    n = index.shape[0]
    prio = np.empty(n, dtype=np.float64)
    apply = np.zeros(n, dtype=np.bool_)
    largest = 0.0
    smallest = np.inf
    stale = 0
    for k in range(n):
        i = index[k]
        if i < 0 or i >= total:
            return 1, k, largest, smallest, stale
        w = abs(error[k])
        if not w < np.inf:
            return 2, k, largest, smallest, stale
        if known.shape[0] > 0 and known[k] != generation[i]:
            stale += 1
            continue
        j = _lane_of(i, edges)
        if i - edges[j] >= table[j, LENGTH]:
            return 1, k, largest, smallest, stale
        w += eps
        largest = max(largest, w)
        smallest = min(smallest, w)
        prio[k] = w**alpha
        apply[k] = True
    with_min = mins.shape[0] > 0
    for k in range(n):
        if not apply[k]:
            continue
        if with_min:
            climb_both(sums, mins, bound, index[k], prio[k])
        else:
            climb_sum(sums, bound, index[k], prio[k])
    return 0, -1, largest, smallest, stale
