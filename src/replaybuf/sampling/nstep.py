"""n-step returns computed at sample time, for any lanes and any sampler.

For a sampled transition ``t`` of one lane, the window is the ``m <= n_step``
steps ``t, t+1, ..., t+m-1`` that stay in ``t``'s episode: it ends early at a
termination, a truncation, or the lane's newest transition (an unfinished
episode has nothing stored after it). Then

- ``returns = sum_{i<m} gamma**i * rew[t+i]``;
- the bootstrap observation is ``obs_next`` of step ``t+m-1`` (where no
  ``obs_next`` is stored, the ``obs`` of step ``t+m``, which is the same
  observation; at the episode's end, where nothing follows, step ``t+m-1``'s
  own ``obs``, as the reference's ``ignore_obs_next`` gives);
- ``bootstrap_discount = gamma**m``, or 0 when step ``t+m-1`` is a
  termination (a truncation bootstraps: the episode did not end, it was cut).

A DQN target is then ``returns + bootstrap_discount * max_a Q(obs_next, a)``.
Nothing is computed at add time, so ``n_step`` and ``gamma`` can change from
one call to the next.
"""

from __future__ import annotations

import math
from types import ModuleType
from typing import Any

import numpy as np

from replaybuf.core.lazy import imported
from replaybuf.sampling.base import SamplerContext

__all__ = ["NStepWindows", "check_nstep", "nstep_windows"]


def window_kernels() -> ModuleType:
    """:mod:`replaybuf.sampling.window_kernels`, imported on first use."""
    return imported("replaybuf.sampling.window_kernels")


def check_nstep(n_step: Any, gamma: Any) -> tuple[int, float]:
    """``(n_step, gamma)`` validated: an int >= 1 and a finite number in [0, 1]."""
    if isinstance(n_step, bool) or not isinstance(n_step, int | np.integer):
        raise TypeError(f"n_step must be an int, got {type(n_step).__name__}")
    if n_step < 1:
        raise ValueError(f"n_step must be >= 1, got {n_step}")
    if isinstance(gamma, bool) or not isinstance(gamma, int | float | np.number):
        raise TypeError(f"gamma must be a number, got {type(gamma).__name__}")
    if not (math.isfinite(gamma) and 0 <= gamma <= 1):
        raise ValueError(f"gamma must lie in [0, 1], got {gamma}")
    return int(n_step), float(gamma)


class NStepWindows:
    """The n-step windows of a set of sampled slots.

    Attributes
    ----------
    returns:
        Discounted reward sums, shaped like one reward per slot (float64).
    last:
        Slot of the window's last step (whose ``obs_next`` to bootstrap from).
    discount:
        ``gamma ** m``, or 0 where the window ends in a termination.
    """

    __slots__ = ("discount", "last", "returns")

    def __init__(self, returns: np.ndarray, last: np.ndarray, discount: np.ndarray) -> None:
        self.returns = returns
        self.last = last
        self.discount = discount


def nstep_windows(
    ctx: SamplerContext, slots: np.ndarray, n_step: int, gamma: float
) -> NStepWindows:
    """The windows of ``slots`` (validated, stored slots) in the buffer of ``ctx``."""
    flat = np.ascontiguousarray(slots, dtype=np.int64).reshape(-1)
    count = flat.shape[0]
    tree = ctx.storage.tree
    rew = tree.get("rew")
    terminated = tree.get("terminated")
    truncated = tree.get("truncated")
    if (
        count == 0
        or not isinstance(rew, np.ndarray)
        or not isinstance(terminated, np.ndarray)
        or not isinstance(truncated, np.ndarray)
    ):
        empty = np.zeros(count, dtype=np.float64)
        return NStepWindows(empty, flat.copy(), empty.copy())
    edges, table, done = ctx.nav()
    kernels = window_kernels()
    last = np.empty(count, dtype=np.int64)
    discount = np.empty(count, dtype=np.float64)
    if rew.ndim == 1 and rew.dtype.kind in "fiub":
        returns = np.empty(count, dtype=np.float64)
        # numba compiles one version per reward dtype: no conversion of the column.
        kernels.nstep_scalar(
            flat, n_step, gamma, rew, terminated, truncated, edges, table, returns, last, discount
        )
    else:
        window = np.empty((count, n_step), dtype=np.int64)
        coef = np.empty((count, n_step), dtype=np.float64)
        kernels.nstep_windows(
            flat, n_step, gamma, terminated, edges, table, done, window, coef, last, discount
        )
        rewards = np.asarray(rew[window], dtype=np.float64)  # (count, n_step, ...)
        weights = coef.reshape(coef.shape + (1,) * (rewards.ndim - 2))
        returns = (weights * rewards).sum(axis=1)
    return NStepWindows(returns, last, discount)
