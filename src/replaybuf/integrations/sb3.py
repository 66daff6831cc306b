"""stable-baselines3 replay buffers backed by replaybuf (``replaybuf.sb3``).

:class:`ReplayBuffer`, :class:`DictReplayBuffer` and
:class:`PrioritizedReplayBuffer` take SB3's constructor arguments and return
SB3's sample tuples, so they go wherever SB3 takes a ``replay_buffer_class``
(DQN, SAC, TD3, ...). Underneath, a :class:`~replaybuf.VectorReplayBuffer`
(or its prioritized sibling) holds one lane per environment: SB3 adds one row
per environment per step, and each lane keeps its own episodes.

What a sample means is SB3's:

- ``dones`` is 1 only where the episode *terminated*: a time-limit
  truncation (``infos[i]["TimeLimit.truncated"]``) gives 0 when
  ``handle_timeout_termination`` (the default), so the target bootstraps;
- ``next_observations`` is the true next observation, at an episode end the
  ``terminal_observation`` SB3's algorithms put in ``next_obs``;
- ``rewards`` and ``dones`` have shape ``(batch, 1)``, ``actions``
  ``(batch, action_dim)``; observations and rewards are normalised through
  ``env`` (a ``VecNormalize``) as SB3 does;
- with ``n_steps > 1``, ``rewards`` is the discounted sum of up to
  ``n_steps`` rewards within the episode and ``discounts`` is
  ``gamma ** m`` for a window of ``m`` steps (SB3 >= 2.6's convention, which
  its DQN, SAC and TD3 read); the window stops at a termination, a
  truncation or the newest transition, as in SB3's ``NStepReplayBuffer``.

Invariants of the adapter (beyond those of the replaybuf buffer):

- lane ``j`` holds environment ``j``'s transitions, ``capacity`` slots from
  slot ``j * capacity``; ``pos`` and ``full`` count rows as SB3's do;
- with ``optimize_memory_usage`` observations are stored once:
  ``obs_next`` of a slot is the next slot's ``obs``, except at an episode
  end (its true next observation is kept in ``_final_obs`` until the slot
  is overwritten) and at a lane's newest slot (``_pending[j]``);
- an episode whose next step does not start from its last ``next_obs``
  (``learn()`` reset the environments) is ended as truncated before the new
  row is added, so no episode and no n-step window crosses a reset.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common import buffers as sb3_buffers
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from replaybuf.buffer.presets import PrioritizedVectorReplayBuffer, VectorReplayBuffer

__all__ = [
    "DictReplayBuffer",
    "PrioritizedReplayBuffer",
    "PrioritizedReplayBufferSamples",
    "ReplayBuffer",
]

Obs = np.ndarray | dict[str, np.ndarray]


class PrioritizedReplayBufferSamples(NamedTuple):
    """SB3's ``ReplayBufferSamples`` plus importance weights and the sampled slots.

    ``weights`` has shape ``(batch, 1)``; ``indices`` go back to
    :meth:`PrioritizedReplayBuffer.update_priorities`.

    Examples
    --------
    >>> import numpy as np
    >>> from gymnasium import spaces
    >>> from replaybuf.sb3 import PrioritizedReplayBuffer
    >>> buf = PrioritizedReplayBuffer(100, spaces.Box(-1, 1, (3,)), spaces.Discrete(2),
    ...                               device="cpu", alpha=0.6, beta=0.4)
    >>> for t in range(10):
    ...     buf.add(np.full((1, 3), t / 10), np.full((1, 3), (t + 1) / 10), np.array([[0]]),
    ...             np.array([1.0]), np.array([t == 9]), [{}])
    >>> samples = buf.sample(4)
    >>> tuple(samples.weights.shape), samples.indices.shape
    ((4, 1), (4,))
    >>> buf.update_priorities(samples.indices, np.ones(4))
    """

    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    discounts: th.Tensor | None
    weights: th.Tensor
    indices: np.ndarray


def _count(value: Any, name: str, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if value < low:
        raise ValueError(f"{name} must be >= {low}, got {value}")
    return int(value)


def _unit(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.number):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    if not (math.isfinite(value) and 0 <= value <= 1):
        raise ValueError(f"{name} must lie in [0, 1], got {value}")
    return float(value)


class ReplayBuffer(sb3_buffers.ReplayBuffer):
    """SB3's ``ReplayBuffer``, stored in a replaybuf :class:`~replaybuf.VectorReplayBuffer`.

    Parameters
    ----------
    buffer_size:
        As for SB3's ``ReplayBuffer``: ``buffer_size // n_envs`` rows per
        environment.
    observation_space:
        The observations' space, as for SB3's ``ReplayBuffer``.
    action_space:
        The actions' space, as for SB3's ``ReplayBuffer``.
    device:
        Where sampled tensors go, as for SB3's ``ReplayBuffer``.
    n_envs:
        Number of environments (one lane each).
    optimize_memory_usage:
        Store each observation once (replaybuf's ``ignore_obs_next``), the
        true next observation of episode ends aside. Unlike SB3's, this works
        together with ``handle_timeout_termination`` and with ``n_steps``.
    handle_timeout_termination:
        Treat time-limit truncations as non-terminal (``dones`` 0 there).
    n_steps:
        n-step returns at sample time (``n_steps=1``: plain transitions).
    gamma:
        Discount of the n-step returns.
    seed:
        Seed of the buffer's sampling generator (default: drawn from NumPy's
        global generator, which SB3's ``set_random_seed`` seeds).

    Examples
    --------
    >>> from stable_baselines3 import DQN
    >>> import replaybuf.sb3
    >>> model = DQN("MlpPolicy", "CartPole-v1", learning_starts=100,
    ...             replay_buffer_class=replaybuf.sb3.ReplayBuffer,
    ...             replay_buffer_kwargs={"n_steps": 3})
    >>> _ = model.learn(300)
    >>> model.replay_buffer.size()
    300
    """

    # What sample() returns: SB3's named tuple for this buffer's observations.
    _samples_type: Any = ReplayBufferSamples

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        *,
        n_steps: int = 1,
        gamma: float = 0.99,
        seed: int | None = None,
    ) -> None:
        buffer_size = _count(buffer_size, "buffer_size", 1)
        n_envs = _count(n_envs, "n_envs", 1)
        self.n_steps = _count(n_steps, "n_steps", 1)
        self.gamma = _unit(gamma, "gamma")
        self._check_space(observation_space)
        if not isinstance(action_space, spaces.Box | spaces.Discrete | spaces.MultiDiscrete) and (
            not isinstance(action_space, spaces.MultiBinary)
        ):
            raise NotImplementedError(f"action space {action_space} is not supported")
        # Sets the spaces, obs_shape, action_dim, pos, full, device and n_envs.
        sb3_buffers.BaseBuffer.__init__(
            self, buffer_size, observation_space, action_space, device, n_envs=n_envs
        )
        self.buffer_size = max(buffer_size // n_envs, 1)
        self.optimize_memory_usage = bool(optimize_memory_usage)
        self.handle_timeout_termination = bool(handle_timeout_termination)
        self._act_dtype = np.dtype(self._maybe_cast_dtype(action_space.dtype))
        if seed is None:
            seed = int(np.random.randint(2**31 - 1))
        self._buffer = self._make_buffer(self.buffer_size * n_envs, n_envs, seed)
        # The bytes of each lane's newest next_obs (see _obs_key; None before the first add).
        self._pending_key: Any = None
        # The latest add's terminated and truncated flags (the lanes whose episode it ended
        # start a new one anyway); kept as given, combined only when a lane's row moved.
        self._ended: tuple[np.ndarray, np.ndarray] | None = None
        self._final_obs: dict[int, Obs] = {}  # slot -> true next obs of an episode end
        self._lanes = np.arange(n_envs, dtype=np.int64)
        # The shapes add() takes as they are; flags of a step without time-limit ends.
        self._act_shape = (n_envs, self.action_dim)
        self._act_size = n_envs * self.action_dim
        self._lanes_1d = (n_envs,)
        self._no_trunc = np.zeros(n_envs, dtype=bool)
        # Array observations that go to the buffer as they are (None: Dict observations).
        self._obs_dtype = (
            None
            if isinstance(observation_space, spaces.Dict)
            else (np.dtype(observation_space.dtype))
        )
        self._obs_rows_shape = None if self._obs_dtype is None else (n_envs, *self.obs_shape)
        self._keys: tuple[str, ...] = ("obs", "act", "rew", "terminated", "truncated")
        if not self.optimize_memory_usage:
            self._keys += ("obs_next",)

    # -- construction -----------------------------------------------------------------------

    def _check_space(self, space: spaces.Space) -> None:
        if isinstance(space, spaces.Dict):
            raise TypeError(
                f"{type(self).__name__} takes array observations; for a Dict observation "
                "space use replaybuf.sb3.DictReplayBuffer"
            )

    def _make_buffer(self, total: int, n_envs: int, seed: int) -> Any:
        return VectorReplayBuffer(
            total, n_envs, ignore_obs_next=self.optimize_memory_usage, random_seed=seed
        )

    @property
    def replaybuf(self) -> Any:
        """The replaybuf buffer underneath (one lane per environment)."""
        return self._buffer

    # -- SB3's bookkeeping --------------------------------------------------------------------

    @property
    def dones(self) -> _EndMarker:  # type: ignore[override]
        """``dones[pos] = True`` (what SB3's ``learn`` does to cut the newest trajectory) ends
        every lane's running episode as truncated."""
        return _EndMarker(self)

    def reset(self) -> None:
        """Forget every transition."""
        self._buffer.reset()
        self._pending_key = None
        self._ended = None
        self._final_obs.clear()
        self.pos = 0
        self.full = False

    # -- adding -------------------------------------------------------------------------------

    def _obs_rows(self, obs: Any, name: str) -> Obs:
        """``obs`` as ``(n_envs, *obs_shape)`` rows of the space's dtype (``obs`` itself when
        it is that already: the buffer copies what it stores)."""
        shape = (self.n_envs, *self.obs_shape)
        dtype = self.observation_space.dtype
        if type(obs) is np.ndarray and obs.dtype == dtype and obs.shape == shape:
            return obs
        try:
            return np.asarray(obs, dtype=dtype).reshape(shape)
        except ValueError:
            raise ValueError(
                f"{name} must hold {self.n_envs} observation(s) of shape {self.obs_shape}, "
                f"got shape {np.shape(obs)}"
            ) from None

    def add(
        self,
        obs: Any,
        next_obs: Any,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Add one transition per environment, as SB3's off-policy algorithms call it.

        ``next_obs[i]`` is the true next observation (SB3 puts
        ``infos[i]["terminal_observation"]`` there at an episode end), and
        ``infos[i]["TimeLimit.truncated"]`` marks a time-limit truncation.
        Arrays of the spaces' dtypes and shapes go to the buffer's compiled
        commit as SB3 hands them over (others are converted first).
        """
        n = self.n_envs
        rows, nxt = obs, next_obs
        if not (
            type(obs) is np.ndarray
            and obs.dtype is self._obs_dtype
            and obs.shape == self._obs_rows_shape
        ):
            rows = self._obs_rows(obs, "obs")
        if not (
            type(nxt) is np.ndarray
            and nxt.dtype is self._obs_dtype
            and nxt.shape == self._obs_rows_shape
        ):
            nxt = self._obs_rows(next_obs, "next_obs")
        act = self._actions(action)
        if type(reward) is np.ndarray and reward.dtype is _F32 and reward.shape == self._lanes_1d:
            rew = reward
        else:
            rew = np.asarray(reward, dtype=np.float32).reshape(-1)
        if type(done) is np.ndarray and done.dtype is _BOOL and done.shape == self._lanes_1d:
            ended = done
        else:
            ended = np.asarray(done).reshape(-1).astype(bool)
        if rew.shape != self._lanes_1d or ended.shape != self._lanes_1d or len(infos) != n:
            raise ValueError(
                f"reward, done and infos must have one entry per environment ({n}), got "
                f"{rew.size}, {ended.size} and {len(infos)}"
            )
        term, trunc = ended, self._no_trunc
        if self.handle_timeout_termination:
            timeouts = [i for i, info in enumerate(infos) if info.get("TimeLimit.truncated")]
            if timeouts:
                term, trunc = ended.copy(), np.zeros(n, dtype=bool)
                term[timeouts] = False
                trunc[timeouts] = True
        if self._obs_dtype is None:  # Dict observations: a key is a tuple of bytes
            key, start = self._obs_key(nxt), self._obs_key(rows)
        else:
            key, start = nxt.tobytes(), rows.tobytes()
        if start != self._pending_key and self._pending_key is not None:
            self._cut_reset_lanes(rows)
        if self.optimize_memory_usage:
            args: tuple[Any, ...] = (term, trunc, rew, rows, act)
        else:
            args = (term, trunc, rew, rows, act, nxt)
        ptr = self._buffer._add_arranged(self._keys, self._lanes, args)
        if self.optimize_memory_usage:
            final = self._final_obs
            if final:
                for slot in ptr.tolist():
                    final.pop(slot, None)
            for i in np.flatnonzero(term | trunc).tolist():
                final[int(ptr[i])] = _row(nxt, i)
        self._pending_key = key  # bytes: our own copy, whatever the caller does with nxt
        self._ended = (term, trunc)
        self.pos += 1
        if self.pos == self.buffer_size:
            self.full = True
            self.pos = 0

    def _actions(self, action: Any) -> np.ndarray:
        """``action`` as ``(n_envs, action_dim)`` of the action dtype (a view when it is)."""
        if type(action) is np.ndarray and action.dtype == self._act_dtype:
            if action.shape == self._act_shape:
                return action
            if action.size == self._act_size:
                return action.reshape(self._act_shape)
        try:
            return np.asarray(action, dtype=self._act_dtype).reshape(self._act_shape)
        except ValueError:
            raise ValueError(
                f"action must hold {self.n_envs} action(s) of {self.action_dim} value(s), "
                f"got shape {np.shape(action)}"
            ) from None

    def _obs_key(self, obs: Obs) -> bytes:
        """The bytes of ``obs``: what tells whether a row starts where its lane stopped."""
        assert isinstance(obs, np.ndarray)
        return obs.tobytes()

    @property
    def _pending(self) -> Obs | None:
        """Each lane's newest ``next_obs`` (None before the first add)."""
        key = self._pending_key
        if key is None:
            return None
        return self._obs_of(key)

    def _obs_of(self, key: bytes) -> Obs:
        shape = (self.n_envs, *self.obs_shape)
        return np.frombuffer(key, dtype=self.observation_space.dtype).reshape(shape)

    def _cut_reset_lanes(self, rows: Obs) -> None:
        """End the episodes of lanes whose new row does not start from their last next_obs."""
        pending = self._pending
        if pending is None:
            return
        moved = ~_same_rows(pending, rows)
        if self._ended is not None:
            term, trunc = self._ended
            moved &= ~(term | trunc)
        if not moved.any():
            return
        open_lanes = np.zeros(self.n_envs, dtype=bool)
        open_lanes[self._lane_of(self._buffer.unfinished_index())] = True
        cut = np.flatnonzero(moved & open_lanes)
        if cut.size:
            self._end_lanes(cut)

    def _end_lanes(self, lanes: np.ndarray) -> None:
        """End the running episodes of ``lanes`` as truncated (their newest row)."""
        slots = self._buffer.end_episodes(lanes)
        if self.optimize_memory_usage and self._pending is not None:
            for lane, slot in zip(lanes.tolist(), slots.tolist(), strict=True):
                if slot >= 0:
                    self._final_obs[int(slot)] = _row(self._pending, lane)

    def _lane_of(self, slots: np.ndarray) -> np.ndarray:
        return np.asarray(slots, dtype=np.int64) // self.buffer_size

    # -- sampling -----------------------------------------------------------------------------

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> Any:
        """``batch_size`` transitions drawn uniformly, as SB3's ``ReplayBufferSamples``."""
        batch_size = _count(batch_size, "batch_size", 1)
        if len(self._buffer) == 0:
            raise ValueError("cannot sample from an empty replay buffer: add transitions first")
        if self.n_steps == 1:
            batch, slots = self._buffer.sample(batch_size)
        else:
            batch, slots = self._buffer.sample_nstep(batch_size, self.n_steps, self.gamma)
        return self._get_samples(slots, env, batch)

    def _get_samples(
        self, batch_inds: np.ndarray, env: VecNormalize | None = None, batch: Any = None
    ) -> Any:
        """The samples at replaybuf slots ``batch_inds`` (read from ``batch`` when given)."""
        buf = self._buffer
        if batch is None:
            batch = buf[np.asarray(batch_inds, dtype=np.int64)]
        obs = self._normalize_obs(_as_obs(batch.obs), env)
        if self.n_steps == 1:
            next_obs = self._true_next(batch_inds, _as_obs(batch.obs_next), batch.done)
            rewards = np.asarray(batch.rew, dtype=np.float32).reshape(-1, 1)
            dones = np.asarray(batch.terminated, dtype=np.float32).reshape(-1, 1)
            discounts = None
        else:
            # The window's last step decides: terminated there -> no bootstrap.
            last, steps = self._window_ends(batch_inds)
            next_obs = self._true_next(last, _as_obs(batch.obs_next), buf.done[last])
            rewards = np.asarray(batch.returns, dtype=np.float32).reshape(-1, 1)
            dones = buf.terminated[last].astype(np.float32).reshape(-1, 1)
            discounts = (self.gamma**steps).astype(np.float32).reshape(-1, 1)
        if env is not None:
            rewards = env.normalize_reward(rewards).astype(np.float32)
        next_obs = self._normalize_obs(next_obs, env)
        return self._samples(batch, batch_inds, obs, next_obs, dones, rewards, discounts)

    def _samples(
        self,
        batch: Any,
        slots: np.ndarray,
        obs: Any,
        next_obs: Any,
        dones: np.ndarray,
        rewards: np.ndarray,
        discounts: np.ndarray | None,
    ) -> Any:
        return self._samples_type(
            self._tensor(obs),
            self._tensor(batch.act),
            self._tensor(next_obs),
            self._tensor(dones),
            self._tensor(rewards),
            None if discounts is None else self._tensor(discounts),
        )

    def _tensor(self, value: Any) -> Any:
        # The arrays are fresh gathers: no copy is needed to keep them from the storage.
        if isinstance(value, Mapping):
            return {k: th.as_tensor(v, device=self.device) for k, v in value.items()}
        return th.as_tensor(value, device=self.device)

    def _window_ends(self, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Last slot and length of each n-step window (it stops at an episode end or the
        newest transition, where ``next`` stays put)."""
        last = np.asarray(slots, dtype=np.int64)
        steps = np.ones(last.shape, dtype=np.int64)
        for _ in range(self.n_steps - 1):
            nxt = self._buffer.next(last)
            steps += nxt != last
            last = nxt
        return last, steps

    def _true_next(self, slots: np.ndarray, next_obs: Obs, done: np.ndarray) -> Obs:
        """``next_obs`` with the rows ``ignore_obs_next`` cannot rebuild put right."""
        if not self.optimize_memory_usage:
            return next_obs
        slots = np.asarray(slots, dtype=np.int64)
        done = np.asarray(done, dtype=bool)
        lanes = self._lane_of(slots)
        newest = (slots == self._buffer.last_index[lanes]) & ~done
        for i in np.flatnonzero(done).tolist():
            _set_row(next_obs, i, self._final_obs[int(slots[i])])
        if newest.any():
            assert self._pending is not None
            for i in np.flatnonzero(newest).tolist():
                _set_row(next_obs, i, _row(self._pending, int(lanes[i])))
        return next_obs


class DictReplayBuffer(ReplayBuffer):
    """SB3's ``DictReplayBuffer`` (a ``spaces.Dict`` observation space) on replaybuf.

    Takes :class:`ReplayBuffer`'s arguments; unlike SB3's it supports
    ``optimize_memory_usage`` and ``n_steps``. Observations are stored as a
    nested column per key.

    Examples
    --------
    >>> from gymnasium import spaces
    >>> space = spaces.Dict({"pos": spaces.Box(-1, 1, (2,)), "goal": spaces.Discrete(3)})
    >>> buf = DictReplayBuffer(100, space, spaces.Discrete(2), device="cpu")
    >>> obs = {"pos": np.zeros((1, 2), np.float32), "goal": np.array([1])}
    >>> buf.add(obs, obs, np.array([0]), np.array([1.0]), np.array([False]), [{}])
    >>> sorted(buf.sample(4).observations)
    ['goal', 'pos']
    """

    observation_space: spaces.Dict
    _samples_type = DictReplayBufferSamples

    def _check_space(self, space: spaces.Space) -> None:
        if not isinstance(space, spaces.Dict):
            raise TypeError(
                f"DictReplayBuffer needs a Dict observation space, got {type(space).__name__}; "
                "use replaybuf.sb3.ReplayBuffer"
            )

    def _obs_key(self, obs: Obs) -> Any:
        assert isinstance(obs, dict)
        return tuple(obs[k].tobytes() for k in self.observation_space.spaces)

    def _shapes(self) -> dict[str, tuple[int, ...]]:
        return self.obs_shape  # type: ignore[return-value]  # SB3 keeps a dict for Dict spaces

    def _obs_of(self, key: Any) -> Obs:
        return {
            k: np.frombuffer(part, dtype=self.observation_space.spaces[k].dtype).reshape(
                (self.n_envs, *shape)
            )
            for part, (k, shape) in zip(key, self._shapes().items(), strict=True)
        }

    def _obs_rows(self, obs: Any, name: str) -> Obs:
        if not isinstance(obs, Mapping):
            raise TypeError(f"{name} must be a dict of arrays, got {type(obs).__name__}")
        missing = set(self.obs_shape) - set(obs)
        if missing:
            raise KeyError(f"{name} lacks the key(s) {sorted(missing)}")
        out = {}
        for key, shape in self.obs_shape.items():  # type: ignore[attr-defined]
            space = self.observation_space.spaces[key]
            try:
                out[key] = np.asarray(obs[key], dtype=space.dtype).reshape((self.n_envs, *shape))
            except ValueError:
                raise ValueError(
                    f"{name}[{key!r}] must hold {self.n_envs} value(s) of shape {shape}, "
                    f"got shape {np.shape(obs[key])}"
                ) from None
        return out


class PrioritizedReplayBuffer(ReplayBuffer):
    """Prioritized experience replay (Schaul et al., 2016) for SB3, on replaybuf.

    A :class:`~replaybuf.PrioritizedVectorReplayBuffer` with one lane per
    environment. Samples are :class:`PrioritizedReplayBufferSamples`: SB3's
    fields plus ``weights`` (importance weights, normalised by the batch
    maximum) and ``indices``; :meth:`update_priorities` takes the TD errors.
    :class:`~replaybuf.sb3.PrioritizedDQN` does both.

    Parameters
    ----------
    alpha:
        How much priorities count (0 < alpha; priority ``(|td| + eps) ** alpha``).
    beta:
        Importance-sampling exponent at the start of training.
    beta_schedule:
        ``None``: ``beta`` throughout; ``"linear"``: from ``beta`` to 1 over
        training; or a callable of SB3's ``progress_remaining`` (1 -> 0)
        returning beta. :meth:`set_progress` applies it (PrioritizedDQN calls it).
    n_steps:
        As for :class:`ReplayBuffer` (as are the other arguments).
    gamma:
        As for :class:`ReplayBuffer`.
    seed:
        As for :class:`ReplayBuffer`.

    Examples
    --------
    >>> from replaybuf.sb3 import PrioritizedDQN
    >>> model = PrioritizedDQN("MlpPolicy", "CartPole-v1", learning_starts=50,
    ...                        replay_buffer_kwargs={"alpha": 0.6, "beta": 0.4,
    ...                                              "beta_schedule": "linear"})
    >>> _ = model.learn(120)
    >>> round(model.replay_buffer.beta, 2) > 0.4
    True
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        *,
        alpha: float = 0.6,
        beta: float = 0.4,
        beta_schedule: str | Callable[[float], float] | None = None,
        n_steps: int = 1,
        gamma: float = 0.99,
        seed: int | None = None,
    ) -> None:
        if not (beta_schedule is None or beta_schedule == "linear" or callable(beta_schedule)):
            raise ValueError(
                f"beta_schedule must be None, 'linear' or a callable, got {beta_schedule!r}"
            )
        self.alpha = alpha
        self._beta0 = beta
        self.beta_schedule = beta_schedule
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device,
            n_envs,
            optimize_memory_usage,
            handle_timeout_termination,
            n_steps=n_steps,
            gamma=gamma,
            seed=seed,
        )

    def _make_buffer(self, total: int, n_envs: int, seed: int) -> Any:
        # The replaybuf buffer checks alpha and beta (ValueError naming them).
        return PrioritizedVectorReplayBuffer(
            total,
            n_envs,
            alpha=self.alpha,
            beta=self._beta0,
            ignore_obs_next=self.optimize_memory_usage,
            random_seed=seed,
        )

    @property
    def beta(self) -> float:
        """The importance-sampling exponent now."""
        return float(self._buffer.options["beta"])

    def set_progress(self, progress_remaining: float) -> None:
        """Set beta from the schedule for SB3's ``progress_remaining`` (1 at the start, 0 at
        the end of training); nothing to do without a schedule."""
        schedule = self.beta_schedule
        if schedule is None:
            return
        done = 1.0 - min(max(float(progress_remaining), 0.0), 1.0)
        if schedule == "linear":
            beta = self._beta0 + (1.0 - self._beta0) * done
        else:
            assert callable(schedule)
            beta = float(schedule(progress_remaining))
        self._buffer.set_beta(beta)

    def update_priorities(self, indices: np.ndarray, td_errors: Any) -> None:
        """Set the priorities of sampled ``indices`` from their TD errors (array or tensor)."""
        if isinstance(td_errors, th.Tensor):
            td_errors = td_errors.detach().reshape(-1).cpu().numpy()
        self._buffer.update_weight(indices, np.abs(np.asarray(td_errors, dtype=np.float64)))

    def _samples(
        self,
        batch: Any,
        slots: np.ndarray,
        obs: Any,
        next_obs: Any,
        dones: np.ndarray,
        rewards: np.ndarray,
        discounts: np.ndarray | None,
    ) -> Any:
        weights = np.asarray(batch.weight, dtype=np.float32).reshape(-1, 1)
        return PrioritizedReplayBufferSamples(
            self._tensor(obs),
            self._tensor(batch.act),
            self._tensor(next_obs),
            self._tensor(dones),
            self._tensor(rewards),
            None if discounts is None else self._tensor(discounts),
            self._tensor(weights),
            slots,
        )


class _EndMarker:
    """What ``buffer.dones`` gives: ``dones[pos] = True`` ends every lane's running episode."""

    def __init__(self, owner: ReplayBuffer) -> None:
        self._owner = owner

    def __setitem__(self, index: Any, value: Any) -> None:
        if not np.all(value):
            raise ValueError("only dones[pos] = True (cut the newest trajectory) is supported")
        owner = self._owner
        newest = (owner.pos - 1) % owner.buffer_size
        if np.ndim(index) != 0 or int(index) != newest:
            raise IndexError(f"only the newest row (pos - 1 = {newest}) can be marked done")
        owner._end_lanes(np.arange(owner.n_envs))


_F32 = np.dtype(np.float32)
_BOOL = np.dtype(bool)


def _row(obs: Obs, i: int) -> Obs:
    if isinstance(obs, dict):
        return {k: v[i].copy() for k, v in obs.items()}
    return obs[i].copy()


def _set_row(obs: Obs, i: int, value: Obs) -> None:
    if isinstance(obs, dict):
        assert isinstance(value, dict)
        for k, v in obs.items():
            v[i] = value[k]
    else:
        obs[i] = value


def _same_rows(a: Obs, b: Obs) -> np.ndarray:
    """Per row, whether ``a`` and ``b`` hold the same bytes (so NaN equals NaN)."""
    if isinstance(a, dict):
        assert isinstance(b, dict)
        out = np.ones(len(next(iter(a.values()))), dtype=bool)
        for k in a:
            out &= _same_rows(a[k], b[k])
        return out
    assert isinstance(b, np.ndarray)
    n = a.shape[0]
    return np.all(
        np.ascontiguousarray(a).view(np.uint8).reshape(n, -1)
        == np.ascontiguousarray(b).view(np.uint8).reshape(n, -1),
        axis=1,
    )


def _as_obs(value: Any) -> Obs:
    """A sampled obs column as SB3 wants it: an array, or a dict of arrays for Dict spaces."""
    if isinstance(value, np.ndarray):
        return value
    return {k: v for k, v in value.__dict__.items()}
