"""Compiled gathers of frame stacks: each sampled stack read once, obs_next from it.

A frame-stacked sample copies ``batch × stack`` frames out of the buffer and,
when ``obs_next`` is rebuilt, as many again. Done as separate numpy steps
(stack indices, a ``take``, a shifted copy of the whole result, one more
``take``) every frame passes through memory several times; here each row's
stack is copied once and its next stack is built from it while it is still
in cache: the stack of ``next(i)`` is the stack of ``i`` shifted by one frame
plus the frame of ``next(i)`` (or the same stack at an episode end). Frames
are handled as rows of bytes, so one compiled version serves every dtype.
Imported lazily, through :func:`replaybuf.core.lazy.gather_kernels`.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from replaybuf.core.kernels import LAST, LENGTH, _lane_of


@njit(cache=True, nogil=True, inline="always")
def _copy(dst: np.ndarray, src: np.ndarray) -> None:
    for b in range(src.shape[0]):
        dst[b] = src[b]


@njit(cache=True, nogil=True)
def gather_stacks(
    frames: np.ndarray,
    index: np.ndarray,
    stack_num: int,
    edges: np.ndarray,
    table: np.ndarray,
    done: np.ndarray,
    obs: np.ndarray,
    obs_next: np.ndarray,
    with_next: bool,
) -> None:
    """Stacked frames of ``index`` into ``obs`` and, ``with_next``, of ``next(index)``.

    ``frames`` is the column as ``(slots, frame_bytes)`` uint8; ``obs`` and
    ``obs_next`` are ``(len(index), stack_num, frame_bytes)`` uint8. The stack
    of ``i`` is ``[prev^(S-1)(i), .., prev(i), i]``, repeating the episode's
    first frame rather than crossing its start (the rules of
    :mod:`replaybuf.core.kernels`).
    """
    total = edges[-1]
    last = stack_num - 1
    for k in range(index.shape[0]):
        i = index[k] % total
        j = _lane_of(i, edges)
        start = edges[j]
        n = max(1, table[j, LENGTH])
        newest = start + table[j, LAST]
        p = i
        _copy(obs[k, last], frames[p])
        for s in range(last - 1, -1, -1):
            q = (p - start - 1) % n + start
            if not (done[q] or q == newest):
                p = q
            _copy(obs[k, s], frames[p])
        if not with_next:
            continue
        if done[i] or i == newest:  # next(i) is i: the same stack
            for s in range(stack_num):
                _copy(obs_next[k, s], obs[k, s])
        else:
            for s in range(last):
                _copy(obs_next[k, s], obs[k, s + 1])
            _copy(obs_next[k, last], frames[(i - start + 1) % n + start])
