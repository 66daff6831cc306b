"""Hindsight Experience Replay (Andrychowicz et al., 2017), "future" strategy, at sample time.

A transform: the sampled batch is relabelled, the stored data never is. So
adding, saving or indexing after a sample sees the original goals (the
reference rewrites its storage and restores it later).

Relabelling rule: the sampled transitions are grouped by episode (the
episode end is found by following ``next`` at most ``horizon - 1`` steps). A
fraction ``1 - 1 / future_k`` of those episodes is relabelled: each gets one
new goal, the ``achieved_goal`` after a step drawn uniformly between its
latest sampled transition and its end, so the goal was achieved at or after
every relabelled transition of that episode. Their ``desired_goal`` (in
``obs`` and ``obs_next``) becomes that goal and ``rew`` is recomputed with
``compute_reward_fn(obs_next.achieved_goal, new_goal)``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from replaybuf.batch import Batch
from replaybuf.core.lazy import kernels
from replaybuf.sampling.base import SamplerContext, Transform, TransformSpec

__all__ = ["Hindsight", "HindsightRelabel"]

RewardFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
GOAL_KEYS = ("observation", "achieved_goal", "desired_goal")


def check_reward_fn(fn: Any) -> None:
    """TypeError unless ``fn`` is None or callable."""
    if fn is not None and not callable(fn):
        raise TypeError("compute_reward_fn must be callable (achieved_goal, desired_goal) -> rew")


@dataclass(frozen=True)
class Hindsight(TransformSpec):
    """Relabel sampled goals with goals achieved later in the same episode.

    Parameters
    ----------
    compute_reward_fn:
        ``(achieved_goal, desired_goal) -> rew``, arrays with a leading batch
        dimension in, shape ``(batch,)`` out. Code, so files do not store it.
    horizon:
        Maximum episode length (how far ahead a future goal may be looked for).
    future_k:
        Relabel ``1 - 1 / future_k`` of the sampled episodes.

    Examples
    --------
    >>> spec = Hindsight(lambda ag, g: -(ag != g).any(-1).astype(float), horizon=50)
    >>> spec.future_k, spec.settings()
    (8.0, {'horizon': 50, 'future_k': 8.0})
    """

    kind = "hindsight"
    compute_reward_fn: RewardFn | None = dataclasses.field(
        default=None, compare=False, metadata={"persist": False}
    )
    horizon: int = 1
    future_k: float = 8.0

    def __post_init__(self) -> None:
        check_reward_fn(self.compute_reward_fn)
        horizon = self.horizon
        if isinstance(horizon, bool) or not isinstance(horizon, int | np.integer):
            raise TypeError(f"horizon must be an int, got {type(horizon).__name__}")
        if horizon < 1:
            raise ValueError(f"horizon must be at least 1, got {horizon}")
        future_k = self.future_k
        if isinstance(future_k, bool) or not isinstance(future_k, int | float | np.number):
            raise TypeError(f"future_k must be a number, got {type(future_k).__name__}")
        if not future_k >= 1:
            raise ValueError(f"future_k must be >= 1, got {future_k}")
        object.__setattr__(self, "horizon", int(horizon))
        object.__setattr__(self, "future_k", float(future_k))

    def check_stack_num(self, stack_num: int) -> None:
        if stack_num != 1:
            raise ValueError("HER buffers do not support stack_num > 1")

    def build(self, ctx: SamplerContext) -> HindsightRelabel:
        """The transform for the buffer of ``ctx``."""
        return HindsightRelabel(self, ctx)


class HindsightRelabel(Transform):
    """Relabels the goals of sampled batches (see the module docstring).

    Examples
    --------
    >>> buf = HERReplayBuffer(8, compute_reward_fn=lambda a, d: 0.0, horizon=4)
    >>> [type(t).__name__ for t in buf._transforms]
    ['HindsightRelabel']
    """

    api = ("compute_reward_fn", "horizon", "future_k", "future_p")
    settable = ("compute_reward_fn",)

    def __init__(self, spec: Hindsight, ctx: SamplerContext) -> None:
        super().__init__(ctx)
        self._fn = spec.compute_reward_fn
        self.horizon = spec.horizon
        self.future_k = spec.future_k
        self.future_p = 1.0 - 1.0 / spec.future_k

    @property
    def compute_reward_fn(self) -> RewardFn | None:
        """The reward function (None after loading a file until one is given)."""
        return self._fn

    @compute_reward_fn.setter
    def compute_reward_fn(self, fn: RewardFn | None) -> None:
        check_reward_fn(fn)
        self._fn = fn

    def options(self) -> dict[str, Any]:
        return {"horizon": self.horizon, "future_k": self.future_k}

    def check_add(self, data: Mapping[str, Any]) -> None:
        obs = data.get("obs")
        keys = obs.keys() if isinstance(obs, Batch | dict) else ()
        missing = [k for k in GOAL_KEYS if k not in keys]
        if missing:
            raise ValueError(f"HER needs dict observations; 'obs' lacks {missing}")

    def apply(self, batch: Batch, indices: np.ndarray) -> None:
        if indices.size == 0:
            return
        fn = self._fn
        if fn is None:
            raise RuntimeError(
                "compute_reward_fn is not set: pass it to load_hdf5(path, compute_reward_fn)"
            )
        nav = self.ctx.nav()
        k = kernels()
        horizon = np.full(indices.size, self.horizon - 1, dtype=np.int64)
        terminal, to_end = k.walk_forward(indices, horizon, *nav)
        episodes, inverse = np.unique(terminal, return_inverse=True)
        # Per episode, its latest sampled transition: the one with the fewest steps to the end.
        order = np.lexsort((to_end, inverse))
        first = np.ones(order.size, dtype=bool)
        first[1:] = inverse[order][1:] != inverse[order][:-1]
        latest, best = indices[order][first], to_end[order][first]
        with self.ctx.streams.borrowed(stream=0) as rng:
            chosen = rng.choice(episodes.size, int(episodes.size * self.future_p), replace=False)
            draws = rng.uniform(size=chosen.size)
        if chosen.size == 0:
            return
        offset = np.round(draws * best[chosen]).astype(np.int64)
        future, _ = k.walk_forward(latest[chosen], offset, *nav)
        goal = self._achieved_after(future, nav)
        rows = np.flatnonzero(np.isin(inverse, chosen))
        slot_of_episode = np.full(episodes.size, -1, dtype=np.int64)
        slot_of_episode[chosen] = np.arange(chosen.size)
        new_goal = goal[slot_of_episode[inverse[rows]]]
        obs, obs_next = batch.obs, batch.obs_next
        obs.desired_goal[rows] = new_goal
        if isinstance(obs_next, Batch) and "desired_goal" in obs_next:
            obs_next.desired_goal[rows] = new_goal
            achieved = obs_next.achieved_goal[rows]
        else:
            achieved = self._achieved_after(indices[rows], nav)
        rew = np.asarray(fn(achieved, new_goal))
        if rew.shape[:1] != (rows.size,):
            raise ValueError(
                f"compute_reward_fn returned shape {rew.shape}, expected ({rows.size},)"
            )
        batch.rew[rows] = rew

    def _achieved_after(self, slots: np.ndarray, nav: Any) -> np.ndarray:
        """The goal achieved by the step at each slot (``obs_next.achieved_goal``)."""
        storage = self.ctx.storage
        if self.ctx.save_obs_next and "obs_next" in storage:
            source = storage.gather("obs_next", slots)
        else:
            source = storage.gather("obs", kernels().next_index(slots, *nav))
        assert isinstance(source, Batch)
        return np.asarray(source.achieved_goal)
