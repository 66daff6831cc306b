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


# Statuses of update_priorities (besides OK-like 0).
NO_TRANSITION, NOT_FINITE, UNDERFLOW, TOO_LARGE, TOTAL_OVERFLOW = 1, 2, 3, 4, 5
_HALF_MAX = np.finfo(np.float64).max / 2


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
    limit: float,
    edges: np.ndarray,
    table: np.ndarray,
    generation: np.ndarray,
) -> tuple[int, int, float, float, int]:
    """Set the priorities of ``index`` to ``(|error| + eps) ** alpha``, skipping stale slots.

    ``known`` (empty: not known) holds the generation each ``index[k]`` had
    when it was sampled. An entry whose slot was rewritten since (its
    generation moved on) is stale: it is skipped and counted, never applied
    to the newer transition. Every entry, and the tree total the update
    leads to, is checked before the tree changes. ``mins`` is the min-tree,
    or empty.

    Each new priority must be > 0 (a zero-priority transition could never be
    sampled again) and at most ``limit``: the caller picks it so that every
    slot at ``limit`` still sums to a finite total, which keeps the priority
    of new transitions (the largest one applied, raised to ``alpha``) and the
    total finite for ever.

    ``generation`` holds the slots' generations (the write clock may follow).

    Returns ``(status, position, largest, smallest, stale)``: status 0 is
    success, ``NO_TRANSITION`` an index that holds no transition (and is not
    stale), ``NOT_FINITE`` an error that is not finite, ``UNDERFLOW`` /
    ``TOO_LARGE`` a priority that is 0 / above ``limit`` (or infinite), and
    ``TOTAL_OVERFLOW`` a tree total that would overflow (only reachable from a
    loaded state with priorities above ``limit``); ``position`` is the first
    bad entry (the largest new priority's for ``TOTAL_OVERFLOW``). On success
    largest and smallest are of the applied ``|error| + eps``; on a priority
    refusal ``largest`` is the refused priority.
    """
    total = edges[-1]
    n = index.shape[0]
    prio = np.empty(n, dtype=np.float64)
    apply = np.zeros(n, dtype=np.bool_)
    largest = 0.0
    smallest = np.inf
    stale = 0
    added = 0.0
    top = -1
    for k in range(n):
        i = index[k]
        if i < 0 or i >= total:
            return NO_TRANSITION, k, largest, smallest, stale
        w = abs(error[k])
        if not w < np.inf:
            return NOT_FINITE, k, largest, smallest, stale
        if known.shape[0] > 0 and known[k] != generation[i]:
            stale += 1
            continue
        j = _lane_of(i, edges)
        if i - edges[j] >= table[j, LENGTH]:
            return NO_TRANSITION, k, largest, smallest, stale
        w += eps
        p = w**alpha
        if not p > 0.0:
            return UNDERFLOW, k, p, smallest, stale
        if not p <= limit:
            return TOO_LARGE, k, p, smallest, stale
        if top < 0 or p > prio[top]:
            top = k
        largest = max(largest, w)
        smallest = min(smallest, w)
        prio[k] = p
        apply[k] = True
        added += p
    # Only a state loaded with priorities above ``limit`` can get near overflow:
    # below half the largest float, an upper bound of the new total, the exact
    # check (the total these writes would give, computed as the climbs will) is skipped.
    if top >= 0 and not sums[1] + added < _HALF_MAX:
        if not _total_after(sums, bound, index, prio, apply) < np.inf:
            return TOTAL_OVERFLOW, top, prio[top], smallest, stale
    with_min = mins.shape[0] > 0
    for k in range(n):
        if not apply[k]:
            continue
        if with_min:
            climb_both(sums, mins, bound, index[k], prio[k])
        else:
            climb_sum(sums, bound, index[k], prio[k])
    return 0, -1, largest, smallest, stale


@njit(cache=True, nogil=True)
def _total_after(
    sums: np.ndarray, bound: int, index: np.ndarray, prio: np.ndarray, apply: np.ndarray
) -> float:
    """The root :func:`climb_sum` would leave after the applied writes, without writing.

    The climbs are replayed on copies of the nodes they touch, in order, so the
    result has the bits the real climbs give.
    """
    depth = 1
    while (1 << (depth - 1)) < bound:
        depth += 1
    path = np.empty(index.shape[0] * depth, dtype=np.int64)
    c = 0
    for k in range(index.shape[0]):
        if apply[k]:
            j = index[k] + bound
            path[c] = j
            c += 1
            while j > 1:
                j >>= 1
                path[c] = j
                c += 1
    nodes = np.unique(path[:c])
    vals = sums[nodes]
    for k in range(index.shape[0]):
        if not apply[k]:
            continue
        j = index[k] + bound
        s = prio[k] + 0.0
        vals[np.searchsorted(nodes, j)] = s
        while j > 1:
            sib = j ^ 1
            at = np.searchsorted(nodes, sib)
            s = s + (vals[at] if at < nodes.shape[0] and nodes[at] == sib else sums[sib])
            j >>= 1
            vals[np.searchsorted(nodes, j)] = s
    return vals[0]


@njit(cache=True, nogil=True)
def weights_at(
    sums: np.ndarray, bound: int, slots: np.ndarray, beta: float, p_min: float, out: np.ndarray
) -> int:
    """Importance weights ``(p / m) ** -beta`` of ``slots`` (in range), as a draw gives them.

    ``m`` is ``p_min`` when positive, else the smallest priority among ``slots``
    (weights normalised to a maximum of 1). Returns the position of a slot
    out of range, or -1.
    """
    n = slots.shape[0]
    m = p_min
    for k in range(n):
        s = slots[k]
        if s < 0 or s >= sums.shape[0] - bound:
            return k
        out[k] = sums[s + bound]
    if not m > 0.0:
        m = np.inf
        for k in range(n):
            m = min(m, out[k])
    if m > 0.0 and m < np.inf:
        for k in range(n):
            out[k] = (out[k] / m) ** -beta
    return -1
