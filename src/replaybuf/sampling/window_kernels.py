"""Compiled walks over episode windows: n-step returns, sequences, episode positions.

Imported lazily (through :func:`replaybuf.sampling.windows.window_kernels`), like
the other kernel modules. Every walk follows the navigation rule of
:mod:`replaybuf.core.kernels`: from slot ``i`` the next step is ``i + 1``
inside the lane, unless ``i`` ends an episode (``done``) or is the lane's
newest transition, where the window stops.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from replaybuf.core.kernels import LAST, LENGTH, _lane_of


@njit(cache=True, nogil=True, inline="always")
def _lane_window(slot: int, edges: np.ndarray, table: np.ndarray) -> tuple[int, int, int, int]:
    """``(slot, lane start, lane length, newest slot)``: what a walk forward from ``slot`` needs;
    the next step from ``i`` is ``(i - start + 1) % length + start``."""
    i = slot % edges[-1]
    j = _lane_of(i, edges)
    start = edges[j]
    return i, start, max(1, table[j, LENGTH]), start + table[j, LAST]


@njit(cache=True, nogil=True)
def nstep_scalar(
    index: np.ndarray,
    n_step: int,
    gamma: float,
    rew: np.ndarray,
    terminated: np.ndarray,
    truncated: np.ndarray,
    edges: np.ndarray,
    table: np.ndarray,
    returns: np.ndarray,
    last: np.ndarray,
    discount: np.ndarray,
) -> None:
    """n-step windows of scalar rewards: return, last slot and bootstrap discount per index.

    ``returns[k] = sum_{i<m} gamma**i * rew[t+i]`` over the ``m <= n_step``
    steps from ``t = index[k]`` that stay in the episode; ``last[k]`` is the
    slot of step ``t + m - 1``; ``discount[k]`` is ``gamma**m``, or 0 when
    that step is a termination. Episode ends are read from ``terminated`` and
    ``truncated`` (whose OR is ``done``), the rows the sampled batch reads next.
    """
    for k in range(index.shape[0]):
        i, start, n, newest = _lane_window(index[k], edges, table)
        acc = 0.0
        g = 1.0
        for s in range(n_step):
            acc += g * rew[i]
            g *= gamma
            if s == n_step - 1 or terminated[i] or truncated[i] or i == newest:
                break
            i = (i - start + 1) % n + start
        returns[k] = acc
        last[k] = i
        discount[k] = 0.0 if terminated[i] else g


@njit(cache=True, nogil=True)
def nstep_windows(
    index: np.ndarray,
    n_step: int,
    gamma: float,
    terminated: np.ndarray,
    edges: np.ndarray,
    table: np.ndarray,
    done: np.ndarray,
    slots: np.ndarray,
    coef: np.ndarray,
    last: np.ndarray,
    discount: np.ndarray,
) -> None:
    """As :func:`nstep_scalar` for rewards of any shape: the window's slots and coefficients.

    ``slots[k, i]`` is step ``t + i`` of the window (the last step repeated
    past its end) and ``coef[k, i]`` its discount ``gamma**i`` (0 past the end),
    so the return is ``sum_i coef[k, i] * rew[slots[k, i]]``.
    """
    for k in range(index.shape[0]):
        i, start, n, newest = _lane_window(index[k], edges, table)
        g = 1.0
        ended = False
        for s in range(n_step):
            slots[k, s] = i
            if ended:
                coef[k, s] = 0.0
                continue
            coef[k, s] = g
            g *= gamma
            if s == n_step - 1 or done[i] or i == newest:
                ended = True
                last[k] = i
            else:
                i = (i - start + 1) % n + start
        discount[k] = 0.0 if terminated[last[k]] else g


@njit(cache=True, nogil=True)
def sequence_slots(
    starts: np.ndarray,
    length: int,
    edges: np.ndarray,
    table: np.ndarray,
    done: np.ndarray,
    slots: np.ndarray,
    mask: np.ndarray,
) -> None:
    """Slots of the ``length`` steps from each start, within its episode.

    ``mask[k, s]`` says whether step ``s`` is real; past the episode's end (or
    the lane's newest transition) the last real slot is repeated, unmasked.
    """
    for k in range(starts.shape[0]):
        i, start, n, newest = _lane_window(starts[k], edges, table)
        real = True
        for s in range(length):
            slots[k, s] = i
            mask[k, s] = real
            if real and (done[i] or i == newest):
                real = False
            elif real:
                i = (i - start + 1) % n + start


@njit(cache=True, nogil=True)
def steps_left(
    index: np.ndarray,
    cap: int,
    edges: np.ndarray,
    table: np.ndarray,
    done: np.ndarray,
) -> np.ndarray:
    """Stored steps of its episode from each index on (itself included), counted up to ``cap``."""
    out = np.empty(index.shape[0], dtype=np.int64)
    for k in range(index.shape[0]):
        i, start, n, newest = _lane_window(index[k], edges, table)
        count = 1
        while count < cap and not (done[i] or i == newest):
            i = (i - start + 1) % n + start
            count += 1
        out[k] = count
    return out


@njit(cache=True, nogil=True)
def episode_positions(order: np.ndarray, done: np.ndarray, newest: np.ndarray) -> np.ndarray:
    """Position of each slot of ``order`` (lanes' stored slots, oldest first) in its episode.

    A lane's oldest stored transition counts as position 0 (earlier steps of
    its episode were overwritten). ``newest`` marks each lane's newest slot,
    after which the next lane begins.
    """
    out = np.empty(order.shape[0], dtype=np.int64)
    pos = 0
    for k in range(order.shape[0]):
        s = order[k]
        out[k] = pos
        pos += 1
        if done[s] or newest[s]:
            pos = 0
    return out


@njit(cache=True, nogil=True)
def steps_left_in_order(
    order: np.ndarray, done: np.ndarray, newest: np.ndarray, cap: int
) -> np.ndarray:
    """:func:`steps_left` of every slot of ``order`` (lanes' stored slots, oldest first)
    in one backward pass: a slot's count is one more than its successor's."""
    out = np.empty(order.shape[0], dtype=np.int64)
    count = 0
    for k in range(order.shape[0] - 1, -1, -1):
        s = order[k]
        count = 1 if done[s] or newest[s] else min(count + 1, cap)
        out[k] = count
    return out
