"""Compiled loops over lanes that numpy cannot express without temporaries.

Everything here is imported lazily (through :func:`kernels`), so that
``import replaybuf`` does not pay numba's import time. The kernels use the
lane layout of :mod:`replaybuf._lanes`: lane ``j`` owns the global slots
``[edges[j], edges[j + 1])``, holds ``lengths[j]`` transitions and its newest
transition sits at ``edges[j] + last[j]`` (lane state is lane-relative).

Navigation rules (the reference's, stated once here):

- ``prev(i)`` is ``i - 1`` inside the lane (wrapping inside the lane's stored
  range), unless ``i - 1`` ends an episode or is the lane's newest transition,
  in which case ``i`` is its own predecessor: ``i`` starts an episode or is
  the oldest stored transition.
- ``next(i)`` is ``i + 1`` inside the lane, unless ``i`` ends an episode or is
  the newest transition, in which case ``i`` is its own successor.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from replaybuf._tree_kernels import climb_both, climb_sum

# Columns of the lane table (see replaybuf._lanes); numba freezes these as constants.
CURSOR, LENGTH, LAST, EP_LEN, EP_START = 0, 1, 2, 3, 4


@njit(cache=True, nogil=True)
def _lane_of(index: int, edges: np.ndarray) -> int:
    # Binary search: the lane whose [edges[j], edges[j+1]) holds index.
    lo = 0
    hi = edges.shape[0] - 2
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if edges[mid] <= index:
            lo = mid
        else:
            hi = mid - 1
    return lo


@njit(cache=True, nogil=True)
def prev_index(
    index: np.ndarray, edges: np.ndarray, table: np.ndarray, done: np.ndarray
) -> np.ndarray:
    """Predecessor of each index, never crossing an episode start or a lane edge."""
    total = edges[-1]
    out = np.empty(index.shape[0], dtype=np.int64)
    for k in range(index.shape[0]):
        i = index[k] % total
        j = _lane_of(i, edges)
        start = edges[j]
        n = max(1, table[j, LENGTH])
        p = (i - start - 1) % n + start
        stop = done[p] or p == start + table[j, LAST]
        out[k] = (p - start + (1 if stop else 0)) % n + start
    return out


@njit(cache=True, nogil=True)
def next_index(
    index: np.ndarray, edges: np.ndarray, table: np.ndarray, done: np.ndarray
) -> np.ndarray:
    """Successor of each index, never crossing an episode end or a lane's newest transition."""
    total = edges[-1]
    out = np.empty(index.shape[0], dtype=np.int64)
    for k in range(index.shape[0]):
        i = index[k] % total
        j = _lane_of(i, edges)
        start = edges[j]
        n = max(1, table[j, LENGTH])
        stop = done[i] or i == start + table[j, LAST]
        out[k] = (i - start + (0 if stop else 1)) % n + start
    return out


@njit(cache=True, nogil=True)
def stack_index(
    index: np.ndarray,
    stack_num: int,
    edges: np.ndarray,
    table: np.ndarray,
    done: np.ndarray,
) -> np.ndarray:
    """``(len(index), stack_num)`` slots: the last column is ``index``, each one left the prev."""
    total = edges[-1]
    count = index.shape[0]
    out = np.empty((count, stack_num), dtype=np.int64)
    for k in range(count):
        i = index[k] % total
        j = _lane_of(i, edges)
        start = edges[j]
        n = max(1, table[j, LENGTH])
        out[k, stack_num - 1] = i
        for s in range(stack_num - 2, -1, -1):
            p = (i - start - 1) % n + start
            if not (done[p] or p == start + table[j, LAST]):
                i = p
            out[k, s] = i
    return out


@njit(cache=True, nogil=True)
def next_stack_index(
    index: np.ndarray,
    stack_num: int,
    edges: np.ndarray,
    table: np.ndarray,
    done: np.ndarray,
) -> np.ndarray:
    """Stack slots of ``next(index)``: what obs_next is when it is rebuilt from obs."""
    nxt = next_index(index, edges, table, done)
    return stack_index(nxt, stack_num, edges, table, done)


@njit(cache=True, nogil=True)
def stack_available(
    order: np.ndarray,
    stack_num: int,
    edges: np.ndarray,
    table: np.ndarray,
    done: np.ndarray,
) -> np.ndarray:
    """The entries of ``order`` whose ``stack_num - 1`` predecessors are all distinct slots."""
    total = edges[-1]
    keep = np.zeros(order.shape[0], dtype=np.bool_)
    for k in range(order.shape[0]):
        i = order[k] % total
        j = _lane_of(i, edges)
        start = edges[j]
        n = max(1, table[j, LENGTH])
        ok = True
        for _ in range(stack_num - 1):
            p = (i - start - 1) % n + start
            if done[p] or p == start + table[j, LAST]:
                ok = False
                break
            i = p
        keep[k] = ok
    return order[keep]


@njit(cache=True, nogil=True)
def advance_lanes(
    lanes: np.ndarray,
    rew: np.ndarray,
    done: np.ndarray,
    edges: np.ndarray,
    table: np.ndarray,
    ep_return: np.ndarray,
    out: np.ndarray,
    out_ret: np.ndarray,
) -> None:
    """Claim one slot in each of ``lanes`` (distinct) and book one step of scalar reward.

    Writes slots, episode lengths and episode starts to ``out[0:3]`` and
    episode returns to ``out_ret`` (zeros while an episode goes on); outputs
    are passed in because boxing returned arrays costs more than the loop.
    """
    for r in range(lanes.shape[0]):
        j = lanes[r]
        offset = edges[j]
        cap = edges[j + 1] - offset
        cur = table[j, CURSOR]
        out[0, r] = offset + cur
        table[j, LAST] = cur
        cur += 1
        if cur == cap:
            cur = 0
        table[j, CURSOR] = cur
        if table[j, LENGTH] < cap:
            table[j, LENGTH] += 1
        total = ep_return[j] + rew[r]
        count = table[j, EP_LEN] + 1
        out[2, r] = offset + table[j, EP_START]
        if done[r]:
            out_ret[r] = total
            out[1, r] = count
            ep_return[j] = 0.0
            table[j, EP_LEN] = 0
            table[j, EP_START] = cur
        else:
            out_ret[r] = 0.0
            out[1, r] = 0
            ep_return[j] = total
            table[j, EP_LEN] = count


@njit(cache=True, nogil=True)
def walk_forward(
    index: np.ndarray,
    steps: np.ndarray,
    edges: np.ndarray,
    table: np.ndarray,
    done: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Follow ``next`` up to ``steps[k]`` times from ``index[k]``: slot reached, steps taken.

    The walk stops early at an episode end or at the lane's newest transition.
    """
    total = edges[-1]
    count = index.shape[0]
    reached = np.empty(count, dtype=np.int64)
    taken = np.zeros(count, dtype=np.int64)
    for k in range(count):
        i = index[k] % total
        j = _lane_of(i, edges)
        start = edges[j]
        n = max(1, table[j, LENGTH])
        for _ in range(steps[k]):
            if done[i] or i == start + table[j, LAST]:
                break
            i = (i - start + 1) % n + start
            taken[k] += 1
        reached[k] = i
    return reached, taken


@njit(cache=True, nogil=True)
def vector_step(
    lanes: np.ndarray,
    term: np.ndarray,
    trunc: np.ndarray,
    rew: np.ndarray,
    edges: np.ndarray,
    table: np.ndarray,
    ep_return: np.ndarray,
    term_col: np.ndarray,
    trunc_col: np.ndarray,
    done_col: np.ndarray,
    rew_col: np.ndarray,
    out: np.ndarray,
    out_ret: np.ndarray,
) -> int:
    """One row per lane: check the ids, book the steps, write the flag and reward columns.

    The ids are checked first (status 1: out of range, 2: repeated) and
    nothing changes then. Otherwise as :func:`advance_lanes`, and
    ``terminated``/``truncated``/``done``/``rew`` are written at the slots.
    """
    num = edges.shape[0] - 1
    status = check_lane_ids(lanes, num)
    if status != 0:
        return status
    done = np.empty(lanes.shape[0], dtype=np.bool_)
    for r in range(lanes.shape[0]):
        done[r] = term[r] or trunc[r]
    advance_lanes(lanes, rew, done, edges, table, ep_return, out, out_ret)
    for r in range(lanes.shape[0]):
        slot = out[0, r]
        term_col[slot] = term[r]
        trunc_col[slot] = trunc[r]
        done_col[slot] = done[r]
        rew_col[slot] = rew[r]
    return 0


@njit(cache=True, nogil=True)
def check_lane_ids(lanes: np.ndarray, num: int) -> int:
    """0 if ``lanes`` are distinct ids in ``[0, num)``; 1 if one is out of range; 2 if repeated."""
    seen = np.zeros(num, dtype=np.bool_)
    for r in range(lanes.shape[0]):
        j = lanes[r]
        if j < 0 or j >= num:
            return 1
        if seen[j]:
            return 2
        seen[j] = True
    return 0


@njit(cache=True, nogil=True)
def update_priorities(
    sums: np.ndarray,
    mins: np.ndarray,
    bound: int,
    index: np.ndarray,
    error: np.ndarray,
    alpha: float,
    eps: float,
    edges: np.ndarray,
    table: np.ndarray,
) -> tuple[int, int, float, float]:
    """Set the priorities of ``index`` to ``(|error| + eps) ** alpha`` in the sum tree.

    Every entry is checked before the tree changes. ``mins`` is the min-tree,
    or an empty array when the tree keeps none. Returns ``(status, position,
    largest, smallest)`` of ``|error| + eps``: status 0 is success, 1 an index
    that holds no transition, 2 a value that is not finite; ``position`` is the
    first bad entry.
    """
    total = edges[-1]
    n = index.shape[0]
    prio = np.empty(n, dtype=np.float64)
    largest = 0.0
    smallest = np.inf
    for k in range(n):
        i = index[k]
        if i < 0 or i >= total:
            return 1, k, largest, smallest
        j = _lane_of(i, edges)
        if i - edges[j] >= table[j, LENGTH]:
            return 1, k, largest, smallest
        w = abs(error[k])
        if not w < np.inf:
            return 2, k, largest, smallest
        w += eps
        largest = max(largest, w)
        smallest = min(smallest, w)
        prio[k] = w**alpha
    with_min = mins.shape[0] > 0
    for k in range(n):
        if with_min:
            climb_both(sums, mins, bound, index[k], prio[k])
        else:
            climb_sum(sums, bound, index[k], prio[k])
    return 0, -1, largest, smallest
