"""Numba kernels behind :class:`replaybuf.core.segtree.SegmentTree`.

This module imports numba, so only :mod:`replaybuf.core.segtree` should import it,
and only lazily (the first time a tree is used), which keeps ``import
replaybuf`` fast.

Every kernel works on the tree's plain numpy state, described in
:class:`~replaybuf.core.segtree.SegmentTree`:

* ``sums``: float64 array of length ``2 * bound``; node ``j`` has children
  ``2 * j`` and ``2 * j + 1``, the root is node 1, leaf ``i`` is node
  ``bound + i``; every internal node holds ``left + right``.
* ``mins``: same shape; a leaf holds its priority, every internal node the
  smallest *positive* value of its two children, or 0 when both are 0. So 0
  means "no positive priority below": an empty tree is all zeros, which the
  operating system hands out untouched (a large tree costs no memory until
  it is written), and :func:`range_min` maps "none" to ``inf``.

Callers pass C-contiguous float64 / int64 arrays, so each kernel is compiled
for one signature only.  The kernels that take arrays validate them first and
return the position of the first bad entry (or a negative status), so that
Python can raise a precise error without an extra numpy pass on the hot path.
The kernels keep the GIL on purpose: each call is then atomic with respect to
other Python threads, so a sampler never sees a half-updated tree.
"""

from __future__ import annotations

import numpy as np
from numba import njit

__all__ = [
    "climb_both",
    "climb_sum",
    "get_many",
    "range_min",
    "range_sum",
    "sample_weighted",
    "search",
    "search_one",
    "set_many",
    "set_many_sum",
    "set_one",
]

# Status codes returned next to "position of the first bad entry" (numba freezes
# module globals into the compiled code, so these are constants there).
OK = -1
BAD_TOTAL = -2


@njit(cache=True, nogil=True, inline="always")
def climb_sum(sums: np.ndarray, bound: int, index: int, value: float) -> None:
    """Set leaf ``index`` (checked) and carry the new sums to the root."""
    s = value + 0.0  # turns -0.0 into +0.0
    j = index + bound
    sums[j] = s
    while j > 1:
        s = s + sums[j ^ 1]
        j >>= 1
        sums[j] = s


@njit(cache=True, nogil=True, inline="always")
def _min_positive(a: float, b: float) -> float:
    """The smaller of two min-tree values, where 0 stands for "none" (+inf)."""
    if a == 0.0:
        return b
    if b == 0.0:
        return a
    return min(a, b)


@njit(cache=True, nogil=True, inline="always")
def climb_both(sums: np.ndarray, mins: np.ndarray, bound: int, index: int, value: float) -> None:
    """:func:`climb_sum` that also keeps the min-tree (where 0 means "no positive leaf")."""
    s = value + 0.0
    j = index + bound
    sums[j] = s
    mins[j] = s
    # In registers "none" is +inf (so a plain min combines), in memory it is 0.
    m = s if s > 0.0 else np.inf
    # Carry the new subtree values up in registers: the sibling loads of one
    # path do not depend on each other, so the CPU can overlap their misses.
    # IEEE addition is commutative, so ``s + sibling`` gives the same bits as
    # ``left + right`` whichever side ``j`` is on.
    while j > 1:
        sib = j ^ 1
        s = s + sums[sib]
        b = mins[sib]
        m = min(m, b if b > 0.0 else np.inf)
        j >>= 1
        sums[j] = s
        mins[j] = m if m < np.inf else 0.0


@njit(cache=True)
def set_one(sums: np.ndarray, mins: np.ndarray, bound: int, index: int, value: float) -> None:
    """Set leaf ``index`` to ``value`` (already validated) and fix its ancestors."""
    climb_both(sums, mins, bound, index, value)


@njit(cache=True, nogil=True, inline="always")
def _first_bad(indices: np.ndarray, values: np.ndarray, size: int) -> int:
    """Position of the first index outside ``[0, size)`` or value not finite and >= 0; -1 if none.

    ``values`` holds one entry (for every index) or one per index.
    """
    step = 0 if values.shape[0] == 1 else 1
    for k in range(indices.shape[0]):
        i = indices[k]
        v = values[k * step]
        if i < 0 or i >= size or not (v >= 0.0 and v < np.inf):
            return k
    return OK


@njit(cache=True)
def set_many(
    sums: np.ndarray,
    mins: np.ndarray,
    bound: int,
    size: int,
    indices: np.ndarray,
    values: np.ndarray,
) -> int:
    """Set ``leaf[indices[k]] = values[k]`` in order and fix the ancestors.

    ``values`` has either one entry (broadcast to every index) or one per
    index.  Duplicate indices: the last write wins, because the leaves are
    written (and their paths recomputed) in order.

    Returns
    -------
    int
        -1 when everything was applied, otherwise the position ``k`` of the
        first entry whose index is outside ``[0, size)`` or whose value is not
        a finite number >= 0; in that case nothing was changed.
    """
    n = indices.shape[0]
    step = 0 if values.shape[0] == 1 else 1
    # Validate everything first so that a bad entry leaves the tree untouched.
    bad = _first_bad(indices, values, size)
    if bad >= 0:
        return bad
    for k in range(n):
        climb_both(sums, mins, bound, indices[k], values[k * step])
    return OK


@njit(cache=True)
def get_many(sums: np.ndarray, bound: int, size: int, indices: np.ndarray, out: np.ndarray) -> int:
    """Gather ``out[k] = leaf[indices[k]]``.

    Returns -1, or the position of the first index outside ``[0, size)``.
    """
    for k in range(indices.shape[0]):
        i = indices[k]
        if i < 0 or i >= size:
            return k
        out[k] = sums[i + bound]
    return OK


@njit(cache=True, nogil=True)
def set_many_sum(
    sums: np.ndarray,
    bound: int,
    size: int,
    indices: np.ndarray,
    values: np.ndarray,
) -> int:
    """:func:`set_many` for a tree without a min-tree (half the memory traffic)."""
    n = indices.shape[0]
    step = 0 if values.shape[0] == 1 else 1
    bad = _first_bad(indices, values, size)
    if bad >= 0:
        return bad
    for k in range(n):
        climb_sum(sums, bound, indices[k], values[k * step])
    return OK


@njit(cache=True)
def search_one(sums: np.ndarray, bound: int, value: float) -> int:
    """Prefix-sum search for one (already validated) value; see :func:`search`."""
    v = value
    j = 1
    while j < bound:
        a = 2 * j
        left = sums[a]
        if sums[a + 1] > 0.0 and (left < v or left == 0.0):
            v -= left
            j = a + 1
        else:
            j = a
    return j - bound


@njit(cache=True)
def search(
    sums: np.ndarray,
    bound: int,
    xs: np.ndarray,
    limit: float,
    scale: float,
    out: np.ndarray,
) -> int:
    """Batch prefix-sum search: ``out[k]`` = leaf found for ``xs[k] * scale``.

    With ``scale == 1`` and ``limit == total`` this is the public
    ``get_prefix_sum_idx``; with ``scale == total`` and ``limit == 1`` it
    samples proportionally from uniforms in ``[0, 1)``.

    Descent rule at a node with child sums ``left`` and ``right`` and the
    remaining value ``v``: go right (and subtract ``left``) iff ``right > 0``
    and (``left < v`` or ``left == 0``).  So ties ``v == left`` go left, as in
    the reference; a zero-sum subtree is never entered, hence the result
    always has a positive priority (no padding, no zero leaf) when the total
    is positive, and a ``v`` pushed past a subtree's sum by rounding ends on
    the last positive leaf of that subtree.

    Returns
    -------
    int
        -1 on success; -2 when the total is not a positive finite number;
        otherwise the position of the first ``xs[k]`` that is not in
        ``[0, limit)`` (NaN included).  ``out`` is only meaningful on success.
    """
    n = xs.shape[0]
    if n == 0:
        return OK
    total = sums[1]
    if not (total > 0.0 and total < np.inf):
        return BAD_TOTAL
    rem = np.empty(n, np.float64)
    for k in range(n):
        x = xs[k]
        if not (x >= 0.0 and x < limit):
            return k
        rem[k] = x * scale
        out[k] = 1
    # Level by level over the whole batch rather than one value at a time:
    # the loads of one level are independent, so their cache misses overlap
    # (one descent alone is a chain of dependent loads).  The step is written
    # without branches because its direction is unpredictable.
    width = 1
    while width < bound:
        for k in range(n):
            a = 2 * out[k]
            left = sums[a]
            v = rem[k]
            go = (sums[a + 1] > 0.0) & ((left < v) | (left == 0.0))
            rem[k] = v - left * go
            out[k] = a + go
        width <<= 1
    for k in range(n):
        out[k] -= bound
    return OK


@njit(cache=True, nogil=True)
def sample_weighted(
    sums: np.ndarray,
    bound: int,
    us: np.ndarray,
    beta: float,
    p_min: float,
    out: np.ndarray,
    weights: np.ndarray,
) -> int:
    """Proportional sampling from uniforms ``us`` plus importance weights, in one pass.

    ``weights[k] = (p_k / m) ** -beta`` with ``p_k`` the drawn leaf's priority
    and ``m = p_min`` when positive, else the smallest ``p_k`` of the batch
    (weights normalised to a maximum of 1). Returns as :func:`search`.
    """
    status = search(sums, bound, us, 1.0, sums[1], out)
    if status != OK:
        return status
    n = us.shape[0]
    m = p_min
    for k in range(n):
        weights[k] = sums[out[k] + bound]
    if not m > 0.0:
        m = np.inf
        for k in range(n):
            m = min(m, weights[k])
    for k in range(n):
        weights[k] = (weights[k] / m) ** -beta
    return OK


@njit(cache=True)
def range_sum(sums: np.ndarray, bound: int, start: int, end: int) -> float:
    """Sum of the leaves in ``[start, end)`` (a valid, possibly empty range)."""
    lo = start + bound
    hi = end + bound
    acc = 0.0
    while lo < hi:
        if lo & 1:
            acc += sums[lo]
            lo += 1
        if hi & 1:
            hi -= 1
            acc += sums[hi]
        lo >>= 1
        hi >>= 1
    return acc


@njit(cache=True)
def range_min(mins: np.ndarray, bound: int, start: int, end: int) -> float:
    """Smallest positive leaf in ``[start, end)``; ``inf`` when there is none."""
    lo = start + bound
    hi = end + bound
    acc = 0.0
    while lo < hi:
        if lo & 1:
            acc = _min_positive(acc, mins[lo])
            lo += 1
        if hi & 1:
            hi -= 1
            acc = _min_positive(acc, mins[hi])
        lo >>= 1
        hi >>= 1
    return acc if acc > 0.0 else np.inf
