"""Hindsight Experience Replay (Andrychowicz et al., 2017), "future" strategy, at sample time.

The stored data is never rewritten: :meth:`HERReplayBuffer.sample` builds
the batch, then relabels it. So adding, saving or indexing after a sample
sees the original goals (the reference rewrites its storage and restores it
later).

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

from collections.abc import Callable
from typing import Any

import numpy as np

from replaybuf._lazy import kernels
from replaybuf.batch import Batch
from replaybuf.buffer._inputs import positive_int
from replaybuf.buffer.base import ReplayBuffer
from replaybuf.buffer.manager import ReplayBufferManager, _LaneViews, _vector_capacities

RewardFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
_GOAL_KEYS = ("observation", "achieved_goal", "desired_goal")


def _check_her_args(compute_reward_fn: Any, horizon: Any, future_k: Any) -> tuple[int, float]:
    if compute_reward_fn is not None and not callable(compute_reward_fn):
        raise TypeError("compute_reward_fn must be callable (achieved_goal, desired_goal) -> rew")
    horizon = positive_int(horizon, "horizon")
    if isinstance(future_k, bool) or not isinstance(future_k, int | float | np.number):
        raise TypeError(f"future_k must be a number, got {type(future_k).__name__}")
    if not future_k >= 1:
        raise ValueError(f"future_k must be >= 1, got {future_k}")
    return horizon, float(future_k)


class HERReplayBuffer(ReplayBuffer):
    """A replay buffer for goal-conditioned tasks that relabels sampled goals in hindsight.

    Observations must be dicts with ``observation``, ``achieved_goal`` and
    ``desired_goal``.

    Parameters
    ----------
    size:
        Capacity in transitions.
    compute_reward_fn:
        ``(achieved_goal, desired_goal) -> rew``, arrays with a leading batch
        dimension in, shape ``(batch,)`` out.
    horizon:
        Maximum episode length (how far ahead a future goal may be looked for).
    future_k:
        Relabel ``1 - 1 / future_k`` of the sampled episodes.
    **kwargs:
        As for :class:`ReplayBuffer` (``stack_num`` must stay 1).

    Examples
    --------
    >>> fn = lambda ag, g: -(np.abs(ag - g).sum(-1) > 0).astype(float)
    >>> buf = HERReplayBuffer(10, fn, horizon=5)
    >>> def ob(t):
    ...     return {"observation": [t], "achieved_goal": [t], "desired_goal": [9]}
    >>> for t in range(3):
    ...     _ = buf.add(Batch(obs=ob(t), act=0, rew=-1.0, terminated=t == 2,
    ...                       truncated=False, obs_next=ob(t + 1)))
    >>> batch, idx = buf.sample(4)
    >>> buf.obs.desired_goal[:3].ravel().tolist()  # storage keeps the original goals
    [9, 9, 9]
    """

    def __init__(
        self,
        size: int,
        compute_reward_fn: RewardFn,
        horizon: int,
        future_k: float = 8.0,
        **kwargs: Any,
    ) -> None:
        horizon, future_k = _check_her_args(compute_reward_fn, horizon, future_k)
        super().__init__(size, **kwargs)
        self._init_her(compute_reward_fn, horizon, future_k)

    def _init_her(self, compute_reward_fn: RewardFn | None, horizon: int, future_k: float) -> None:
        if self.stack_num != 1:
            raise ValueError("HER buffers do not support stack_num > 1")
        self.compute_reward_fn = compute_reward_fn
        self.horizon = horizon
        self.future_k = future_k
        self.future_p = 1.0 - 1.0 / future_k
        self.options.update(horizon=horizon, future_k=future_k)

    def add(self, batch: Batch | Any, buffer_ids: Any = None) -> Any:
        """As :meth:`ReplayBuffer.add`; ``obs`` must carry the three goal keys."""
        obs = batch["obs"] if isinstance(batch, Batch | dict) and "obs" in batch else None
        keys = obs.keys() if isinstance(obs, Batch | dict) else ()
        missing = [k for k in _GOAL_KEYS if k not in keys]
        if missing:
            raise ValueError(f"HER needs dict observations; 'obs' lacks {missing}")
        return super().add(batch, buffer_ids)

    def sample(self, batch_size: int | None) -> tuple[Batch, np.ndarray]:
        """A sample whose goals and rewards are relabelled; the storage is left untouched."""
        indices = self.sample_indices(batch_size)
        batch = self._batch_at(indices)
        if indices.size:
            self._relabel(batch, indices)
        return batch, indices

    def _relabel(self, batch: Batch, indices: np.ndarray) -> None:
        fn = self.compute_reward_fn
        if fn is None:
            raise RuntimeError(
                "compute_reward_fn is not set: pass it to load_hdf5(path, compute_reward_fn)"
            )
        nav = self._nav_args()
        k = kernels()
        horizon = np.full(indices.size, self.horizon - 1, dtype=np.int64)
        terminal, to_end = k.walk_forward(indices, horizon, *nav)
        episodes, inverse = np.unique(terminal, return_inverse=True)
        # Per episode, its latest sampled transition: the one with the fewest steps to the end.
        order = np.lexsort((to_end, inverse))
        first = np.ones(order.size, dtype=bool)
        first[1:] = inverse[order][1:] != inverse[order][:-1]
        latest, best = indices[order][first], to_end[order][first]
        with self._streams.borrowed(0) as rng:
            chosen = rng.choice(episodes.size, int(episodes.size * self.future_p), replace=False)
            draws = rng.uniform(size=chosen.size)
        if chosen.size == 0:
            return
        offset = np.round(draws * best[chosen]).astype(np.int64)
        future, _ = k.walk_forward(latest[chosen], offset, *nav)
        goal = self._achieved_after(future)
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
            achieved = self._achieved_after(indices[rows])
        rew = np.asarray(fn(achieved, new_goal))
        if rew.shape[:1] != (rows.size,):
            raise ValueError(
                f"compute_reward_fn returned shape {rew.shape}, expected ({rows.size},)"
            )
        batch.rew[rows] = rew

    def _achieved_after(self, slots: np.ndarray) -> np.ndarray:
        """The goal achieved by the step at each slot (``obs_next.achieved_goal``)."""
        if self._save_obs_next and "obs_next" in self._storage:
            source = self._storage.gather("obs_next", slots)
        else:
            source = self._storage.gather("obs", kernels().next_index(slots, *self._nav_args()))
        assert isinstance(source, Batch)
        return np.asarray(source.achieved_goal)

    # -- persistence ----------------------------------------------------------------------------

    def _persist_config(self) -> dict[str, Any]:
        config = super()._persist_config()
        config.update(horizon=self.horizon, future_k=self.future_k)
        return config

    def _restore_extra(self, config: dict[str, Any], extra: dict[str, np.ndarray]) -> None:
        horizon, future_k = _check_her_args(None, config["horizon"], config["future_k"])
        self._init_her(None, horizon, future_k)

    @classmethod
    def load_hdf5(
        cls, path: str, device: str | None = None, compute_reward_fn: RewardFn | None = None
    ) -> Any:
        """Load a saved HER buffer; the reward function is code: it is passed here, not stored."""
        buf = super().load_hdf5(path, device)
        if compute_reward_fn is not None:
            _check_her_args(compute_reward_fn, buf.horizon, buf.future_k)
            buf.compute_reward_fn = compute_reward_fn
        return buf


class HERVectorReplayBuffer(_LaneViews, HERReplayBuffer):
    """HER over ``buffer_num`` lanes of ``ceil(total_size / buffer_num)`` transitions each.

    Counts as a :class:`ReplayBufferManager` for ``isinstance``.
    """

    def __init__(
        self,
        total_size: int,
        buffer_num: int,
        compute_reward_fn: RewardFn,
        horizon: int,
        future_k: float = 8.0,
        **kwargs: Any,
    ) -> None:
        horizon, future_k = _check_her_args(compute_reward_fn, horizon, future_k)
        capacities = _vector_capacities(total_size, buffer_num)
        probe = ReplayBuffer(int(capacities[0]), **kwargs)
        self._configure(capacities, *probe._settings())
        self._init_her(compute_reward_fn, horizon, future_k)


ReplayBufferManager.register(HERVectorReplayBuffer)
