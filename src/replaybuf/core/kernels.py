"""Compiled loops over lanes that numpy cannot express without temporaries.

Everything here is imported lazily (through :func:`replaybuf.core.lazy.kernels`), so that
``import replaybuf`` does not pay numba's import time. The kernels use the
lane layout of :mod:`replaybuf.core.lanes`: lane ``j`` owns the global slots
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

# Columns of the lane table (see replaybuf.core.lanes); numba freezes these as constants.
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


@njit(cache=True, nogil=True, inline="always")
def _claim(j: int, edges: np.ndarray, table: np.ndarray, generation: np.ndarray) -> int:
    """Take the next slot of lane ``j`` (the ring step); return it (global).

    ``generation`` holds one count per slot, then the write clock; both move on.
    """
    offset = edges[j]
    cap = edges[j + 1] - offset
    cur = table[j, CURSOR]
    slot = offset + cur
    table[j, LAST] = cur
    cur += 1
    if cur == cap:
        cur = 0
    table[j, CURSOR] = cur
    if table[j, LENGTH] < cap:
        table[j, LENGTH] += 1
    generation[slot] += 1
    generation[generation.shape[0] - 1] += 1
    return slot


@njit(cache=True, nogil=True, inline="always")
def _book(
    j: int,
    r: int,
    done: bool,
    rew: np.ndarray,
    edges: np.ndarray,
    table: np.ndarray,
    returns: np.ndarray,
    out: np.ndarray,
    out_ret: np.ndarray,
) -> None:
    """Add row ``r``'s step (``k`` reward components at ``rew[r*k:]``) to lane ``j``'s episode.

    Called right after :func:`_claim`, so a finished episode's successor
    starts at the (advanced) cursor. Writes the episode length and start to
    ``out[1:3, r]`` and its return to ``out_ret[r*k:]`` when ``done`` (zeros
    while the episode goes on).
    """
    k = returns.shape[1]
    out[2, r] = edges[j] + table[j, EP_START]
    if done:
        for c in range(k):
            out_ret[r * k + c] = returns[j, c] + rew[r * k + c]
            returns[j, c] = 0.0
        out[1, r] = table[j, EP_LEN] + 1
        table[j, EP_LEN] = 0
        table[j, EP_START] = table[j, CURSOR]
    else:
        for c in range(k):
            returns[j, c] += rew[r * k + c]
            out_ret[r * k + c] = 0.0
        out[1, r] = 0
        table[j, EP_LEN] += 1


@njit(cache=True, nogil=True)
def commit_rows(
    lanes: np.ndarray,
    term: np.ndarray,
    trunc: np.ndarray,
    rew: np.ndarray,
    check: bool,
    book: bool,
    edges: np.ndarray,
    table: np.ndarray,
    returns: np.ndarray,
    generation: np.ndarray,
    term_col: np.ndarray,
    trunc_col: np.ndarray,
    done_col: np.ndarray,
    rew_col: np.ndarray,
    out: np.ndarray,
    out_ret: np.ndarray,
) -> int:
    """The one commit step of every write: claim a slot for each row, in order.

    Row ``r`` goes to lane ``lanes[r]``. With ``check`` the ids are checked
    first (status 1: out of range, 2: repeated) and nothing changes then.
    With ``book`` each row is a step of its lane's running episode
    (``terminated | truncated`` ends it; ``rew`` is flat, ``k`` components a
    row); without, the slots are only claimed (copies between lanes).
    ``out[0]`` receives the slots, ``out[1:3]`` and ``out_ret`` the episode
    lengths, starts and returns as ``add`` reports them. When ``term_col``
    is not empty the flag and reward columns are written at the slots too
    (scalar rewards). Returns 0 on success.
    """
    rows = lanes.shape[0]
    if check:
        status = check_lane_ids(lanes, edges.shape[0] - 1)
        if status != 0:
            return status
    write_flags = term_col.shape[0] > 0
    for r in range(rows):
        j = lanes[r]
        slot = _claim(j, edges, table, generation)
        out[0, r] = slot
        if book:
            _book(j, r, term[r] or trunc[r], rew, edges, table, returns, out, out_ret)
            if write_flags:
                term_col[slot] = term[r]
                trunc_col[slot] = trunc[r]
                done_col[slot] = term[r] or trunc[r]
                rew_col[slot] = rew[r]
    return 0


@njit(cache=True, nogil=True)
def commit_one(
    lane: int,
    term: bool,
    trunc: bool,
    rew: float,
    edges: np.ndarray,
    table: np.ndarray,
    returns: np.ndarray,
    generation: np.ndarray,
    term_col: np.ndarray,
    trunc_col: np.ndarray,
    done_col: np.ndarray,
    rew_col: np.ndarray,
    out: np.ndarray,
) -> float:
    """:func:`commit_rows` for one booked row with a scalar reward, taking scalars.

    The single-transition add calls this, saving the boxing of one-element
    arrays; it writes the flag and reward columns. ``out`` (shape ``(3, 1)``)
    receives the slot, episode length and start; the episode return is
    returned (0 while the episode goes on).
    """
    done = term or trunc
    step = np.empty(1, dtype=np.float64)
    step[0] = rew
    ret = np.empty(1, dtype=np.float64)
    slot = _claim(lane, edges, table, generation)
    out[0, 0] = slot
    _book(lane, 0, done, step, edges, table, returns, out, ret)
    term_col[slot] = term
    trunc_col[slot] = trunc
    done_col[slot] = done
    rew_col[slot] = rew
    return ret[0]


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
def scatter_rows(column: np.ndarray, slots: np.ndarray, values: np.ndarray) -> None:
    """``column[slots] = values`` for rows of two or more dimensions (same dtype).

    NumPy's fancy assignment costs several times this for a few rows.
    """
    for r in range(slots.shape[0]):
        column[slots[r]] = values[r]


@njit(cache=True, nogil=True)
def resolve_slots(
    index: np.ndarray, bound: int, by_rank: bool, edges: np.ndarray, table: np.ndarray
) -> tuple[np.ndarray, int]:
    """Indices as slots, and the position of the first one that names no transition (-1).

    Negative indices count from ``bound``. With ``by_rank`` (one lane) every index
    below ``bound`` (the length) is stored; otherwise a slot is stored when it
    lies within its lane's first ``length`` slots (lanes fill from their start).
    """
    out = np.empty(index.shape[0], dtype=np.int64)
    for k in range(index.shape[0]):
        i = index[k]
        if i < 0:
            i += bound
        if i < 0 or i >= bound:
            return out, k
        if not by_rank:
            j = _lane_of(i, edges)
            if i - edges[j] >= table[j, LENGTH]:
                return out, k
        out[k] = i
    return out, -1
