"""Collect transitions from Gymnasium environments into a replay buffer.

:class:`Collector` steps a Gymnasium environment (a single ``Env`` or a
``gymnasium.vector.VectorEnv``) with a policy and writes each environment's
transitions into its own lane of a buffer, through
``buffer.add(batch, buffer_ids=<ids of the envs that stepped>)``::

    import gymnasium as gym
    from replaybuf import VectorReplayBuffer
    from replaybuf.collector import Collector

    envs = gym.make_vec("CartPole-v1", num_envs=8, vectorization_mode="sync")
    collector = Collector(None, envs, VectorReplayBuffer(20_000, 8))  # random actions
    stats = collector.collect(n_step=10_000, reset_before_collect=True)
    print(stats.n_collected_episodes, stats.returns_mean)

Importing this module imports Gymnasium only where it is needed (when a
collector is built), so that ``import replaybuf`` stays free of it.

Decisions worth knowing
-----------------------
Autoreset.
    Gymnasium vector environments reset finished sub-environments by
    themselves, in one of three modes (``env.metadata["autoreset_mode"]``):

    - ``NEXT_STEP`` (Gymnasium's default): the ``step()`` after an episode end
      ignores the action and returns the reset observation. That step is no
      transition: the collector neither stores nor counts it.
    - ``SAME_STEP``: the step that ends an episode already returns the reset
      observation; the real last observation is ``info["final_obs"]`` and the
      step's info is ``info["final_info"]``. The collector stores
      ``obs_next = final_obs`` (and the final info) and carries on from the
      reset observation.
    - ``DISABLED``: the collector resets finished sub-environments itself with
      ``env.reset(options={"reset_mask": ...})``.

    A single ``Env`` is treated as a vector of one environment that the
    collector resets when its episode ends.

Info.
    A vector environment's info is a dict of arrays with one row per
    sub-environment, each key ``k`` paired with a boolean mask ``_k`` that says
    which rows hold it. The collector stores every numeric or boolean entry
    (nested dicts too) *together with its mask*, rows selected for the
    environments that stepped; ``final_obs``/``final_info`` themselves are not
    stored. A key that is absent in one step reads as zeros with its mask
    ``False`` there (the buffer zero-fills columns a write does not carry), so
    ``info._k`` always tells whether ``info.k`` is real. A single ``Env``'s
    info is batched the same way. Pass ``store_info=False`` to store no info
    at all.

    A value that cannot be stored for a step is never stored as real:

    - an entry that is not a numeric or boolean array with a row per
      environment (objects, strings, ``None``, a nested dict with nothing
      numeric in it) is dropped *with its mask*, so it reads as an absent key:
      zeros, mask ``False`` (a ``_k`` counts as the mask of ``k`` only where
      the info holds ``k``);
    - ``SAME_STEP``: the rows that ended take their values from
      ``final_info``; where ``final_info`` lacks the key, or holds it in a
      layout that differs from the top level's (another shape, a dict against
      an array), the step's own value is unknown, so those rows are zeroed
      and their mask is ``False``. Differing dtypes are promoted, not cast
      down;
    - a value the buffer refuses (its shape or dtype does not fit the column
      that the key's first stored value made, e.g. a float where ints were
      stored) makes the collector store that step's transitions *without any
      info*: every info column, every mask included, reads zero/``False`` for
      them, and a ``RuntimeWarning`` names the refused value. If the buffer
      refuses the transitions without info too (a malformed observation or
      reward), nothing of the step is stored and the error escapes (see
      *Failures*).

Counting.
    ``collect(n_step=N)`` stops after the step in which at least ``N``
    transitions have been stored. A vector environment steps all of its
    sub-environments at once, so the count can pass ``N`` by up to
    ``num_envs - 1``; the bogus autoreset steps of ``NEXT_STEP`` are not
    counted.

    ``collect(n_episode=N)`` gives each sub-environment a quota of episodes
    (``N // num_envs``, the remainder one each to the first ones) and keeps
    only the transitions of the quota's episodes: a sub-environment that has
    finished its quota keeps stepping (a vector environment cannot step a
    subset), but what it does is discarded. So the episodes returned are not
    the ``N`` shortest ones that happened to finish first. Afterwards the
    environments are reset, as the discarded steps left some of them in the
    middle of an episode that the buffer does not hold. The one exception to
    "exactly N": a sub-environment whose episode is under way in the buffer
    (after an earlier ``n_step`` collection) always finishes that episode, and
    gets quota first; when more of them are under way than ``N``, each still
    finishes its episode and all of them are returned.

Episode statistics.
    The collector keeps each sub-environment's running return and length
    between calls, so an episode that spans several ``collect()`` calls is
    reported once, whole, by the call in which it ends. The returns and
    lengths reported are the collector's own count of the steps it stored
    since the environment's reset, not the buffer's (see *Failures* for where
    the two differ).

Failures.
    When an exception escapes ``collect()`` once it has begun (an environment
    whose ``step`` or ``reset`` raises, an observation, reward or action the
    buffer or the vector environment refuses, a failing policy, a
    ``KeyboardInterrupt``), the environments are in an unknown state: a
    vector environment may have stepped some sub-environments and not others,
    and the step in flight was not stored. The collector is then marked as
    needing a reset, and the next ``collect()`` starts with a fresh reset of
    every environment (as ``reset_before_collect=True`` would; the buffer
    keeps its content). So it never stores a transition from the stale
    observation, nor one of the unstored step's successors. The failed call
    stored only whole transitions that happened (the buffer refuses an add
    as a whole), in the order they happened.

    What carries over and what does not:

    - the per-environment state (observation, info, running returns and
      lengths, pending ``NEXT_STEP`` autoresets) is reset with the
      environments: an episode cut by the exception is never reported, and
      the first episode after the reset is counted from that reset only;
    - the lifetime counters ``collect_step`` and ``collect_episode`` include
      what the failed call stored (they count what went into the buffer),
      and ``collect_time`` its time; the episodes that ended in the failed
      call before the exception are stored but reported in no
      :class:`CollectStats` (the call returned none);
    - in the buffer, an episode cut by the reset ends there: the collector
      calls ``buffer.end_episodes(lanes)``, which marks the newest stored
      transition of each cut lane ``truncated`` and starts the lane's running
      episode again, so ``next()``/``prev()``, frame stacks, hindsight and the
      episode statistics ``add`` returns never join it to the episode that
      follows (the same happens on :meth:`Collector.reset_env` in the middle
      of an episode). :attr:`CollectStats.cut_lanes` of the call that resets
      names the lanes.

    Invalid arguments to ``collect()`` are refused before anything happens and
    need no reset.
"""

from __future__ import annotations

import time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, ClassVar, Protocol, cast

import numpy as np

if TYPE_CHECKING:
    import gymnasium as gym

    from replaybuf.buffer.composed import ComposedReplayBuffer as ReplayBuffer

__all__ = ["CollectStats", "Collector", "Policy"]

# The default buffer's capacity (over all lanes) when none is given.
DEFAULT_BUFFER_SIZE = 10_000

_NEXT_STEP, _SAME_STEP, _DISABLED = "NextStep", "SameStep", "Disabled"
_FINAL_KEYS = frozenset({"final_obs", "final_info", "_final_obs", "_final_info"})


class Policy(Protocol):
    """What a collector calls to act: ``policy(obs_batch, info) -> actions``.

    ``obs_batch`` has a leading dimension of ``num_envs`` (a dict of such arrays
    for dict observations); ``info`` is the info dict of the latest step or
    reset, as the vector environment returned it. The result is an array (or
    anything ``np.asarray`` takes, a CPU torch tensor included) with one
    action per environment.
    """

    def __call__(self, obs: Any, info: Mapping[str, Any]) -> Any: ...


@dataclass(frozen=True)
class CollectStats:
    """What one :meth:`Collector.collect` call did.

    Attributes
    ----------
    n_collected_steps:
        Transitions stored in the buffer.
    n_collected_episodes:
        Episodes that ended during the call (and were stored).
    returns:
        Return of each of those episodes, in the order they ended; an episode
        that began in an earlier call is counted whole.
    lens:
        Length of each of those episodes, in the same order.
    returns_mean:
        Mean of ``returns`` (NaN without episodes).
    returns_std:
        Standard deviation of ``returns`` (NaN without episodes).
    lens_mean:
        Mean of ``lens`` (NaN without episodes).
    lens_std:
        Standard deviation of ``lens`` (NaN without episodes).
    collect_time:
        Wall-clock seconds the call took.
    steps_per_s:
        ``n_collected_steps / collect_time``.
    cut_lanes:
        Lanes whose episode under way in the buffer was cut off by the reset
        this call began with (``reset_before_collect=True``, or the reset
        after an exception ended the previous call): their last stored
        transition is not done, so the buffer joins that episode to the one
        that follows in the lane (see the module documentation, *Failures*).

    Examples
    --------
    >>> import gymnasium as gym
    >>> collector = Collector(None, gym.make("CartPole-v1"))
    >>> collector.reset_env(seed=0)
    >>> stats = collector.collect(n_episode=2)
    >>> stats.n_collected_episodes, stats.n_collected_steps == int(stats.lens.sum())
    (2, True)
    """

    n_collected_steps: int
    n_collected_episodes: int
    returns: np.ndarray = field(repr=False)
    lens: np.ndarray = field(repr=False)
    returns_mean: float
    returns_std: float
    lens_mean: float
    lens_std: float
    collect_time: float
    steps_per_s: float
    cut_lanes: tuple[int, ...] = ()

    @classmethod
    def from_episodes(
        cls,
        n_steps: int,
        returns: list[float],
        lens: list[int],
        collect_time: float,
        cut_lanes: tuple[int, ...] = (),
    ) -> CollectStats:
        """Build the statistics from the raw per-episode numbers."""
        rets = np.asarray(returns, dtype=np.float64)
        lengths = np.asarray(lens, dtype=np.int64)
        some = rets.size > 0
        return cls(
            n_collected_steps=int(n_steps),
            n_collected_episodes=int(rets.size),
            returns=rets,
            lens=lengths,
            returns_mean=float(rets.mean()) if some else float("nan"),
            returns_std=float(rets.std()) if some else float("nan"),
            lens_mean=float(lengths.mean()) if some else float("nan"),
            lens_std=float(lengths.std()) if some else float("nan"),
            collect_time=float(collect_time),
            steps_per_s=float(n_steps / collect_time) if collect_time > 0 else float("nan"),
            cut_lanes=tuple(int(j) for j in cut_lanes),
        )


class Collector:
    """Step environments with a policy and store the transitions in a buffer.

    Parameters
    ----------
    policy:
        ``policy(obs_batch, info) -> actions`` (see :class:`Policy`), or None to
        act uniformly at random from the action space.
    env:
        A ``gymnasium.Env`` (treated as one environment) or a
        ``gymnasium.vector.VectorEnv`` such as ``SyncVectorEnv`` or
        ``AsyncVectorEnv``, in any autoreset mode.
    buffer:
        Where transitions go; environment ``i`` writes to lane ``i``, so the
        buffer needs at least ``num_envs`` lanes (a plain buffer has one).
        None makes a :class:`~replaybuf.VectorReplayBuffer` of
        ``max(DEFAULT_BUFFER_SIZE, num_envs)`` transitions with a lane per
        environment.
    exploration_noise:
        Pass every action batch through ``policy.exploration_noise(actions,
        obs_batch)`` before stepping (e.g. epsilon-greedy for training, while
        an evaluation collector of the same policy acts greedily).
    store_info:
        Store the numeric entries of the environments' info (see the module
        documentation); False stores an empty ``info``.

    Raises
    ------
    ValueError
        The buffer has fewer lanes than there are environments.
    TypeError
        ``env`` is not a Gymnasium environment, or ``exploration_noise`` is
        asked of a policy without an ``exploration_noise`` method.

    Examples
    --------
    >>> import gymnasium as gym
    >>> envs = gym.make_vec("CartPole-v1", num_envs=2, vectorization_mode="sync")
    >>> collector = Collector(None, envs)
    >>> collector.reset_env(seed=0)
    >>> stats = collector.collect(n_step=100)
    >>> 100 <= stats.n_collected_steps == len(collector.buffer) < 102
    True
    """

    def __init__(
        self,
        policy: Policy | Callable[[Any, Mapping[str, Any]], Any] | None,
        env: gym.Env[Any, Any] | gym.vector.VectorEnv[Any, Any, Any],
        buffer: ReplayBuffer | None = None,
        exploration_noise: bool = False,
        store_info: bool = True,
    ) -> None:
        import gymnasium as gym

        if isinstance(env, gym.vector.VectorEnv):
            self._env: Any = env
        elif isinstance(env, gym.Env):
            self._env = _OneEnv(env)
        else:
            raise TypeError(f"env must be a gymnasium Env or VectorEnv, got {type(env).__name__}")
        self.env = env
        self.env_num = int(self._env.num_envs)
        self._mode = _autoreset_mode(self._env)
        if buffer is None:
            from replaybuf.buffer.presets import VectorReplayBuffer

            buffer = VectorReplayBuffer(max(DEFAULT_BUFFER_SIZE, self.env_num), self.env_num)
        if buffer.buffer_num < self.env_num:
            raise ValueError(
                f"the buffer has {buffer.buffer_num} lane(s) for {self.env_num} environments; "
                "each environment needs a lane of its own (use a VectorReplayBuffer with "
                f"buffer_num >= {self.env_num})"
            )
        if exploration_noise and not callable(getattr(policy, "exploration_noise", None)):
            raise TypeError(
                "exploration_noise=True needs a policy with an exploration_noise method"
            )
        self.policy = policy
        self.buffer = buffer
        self.exploration_noise = bool(exploration_noise)
        self.store_info = bool(store_info)
        # Observations of a vector env built with copy=False are overwritten by its next step.
        self._copy_obs = (
            isinstance(env, gym.vector.VectorEnv) and getattr(env.unwrapped, "copy", True) is False
        )
        self._all_ids = np.arange(self.env_num, dtype=np.int64)
        # True until the environments are reset, and again after a collect() that raised.
        self._needs_reset = True
        self._obs: Any = None
        self._info: dict[str, Any] = {}
        self._pending = np.zeros(self.env_num, dtype=bool)
        self._ep_rew = np.zeros(self.env_num, dtype=np.float64)
        self._ep_len = np.zeros(self.env_num, dtype=np.int64)
        self.collect_step = 0
        self.collect_episode = 0
        self.collect_time = 0.0

    # -- resetting ----------------------------------------------------------------------------

    def reset(
        self,
        reset_buffer: bool = True,
        seed: int | None = None,
        options: dict[str, Any] | None = None,
    ) -> None:
        """Reset the environments, the lifetime counters and (by default) the buffer.

        Parameters
        ----------
        reset_buffer:
            Also empty the buffer.
        seed:
            Passed to the environments' ``reset`` (see :meth:`reset_env`).
        options:
            Passed to the environments' ``reset`` too.
        """
        if reset_buffer:
            self.buffer.reset()
            self._ep_len[:] = 0  # nothing is under way in an empty buffer
        self.collect_step, self.collect_episode, self.collect_time = 0, 0, 0.0
        self.reset_env(seed=seed, options=options)

    def reset_env(self, seed: int | None = None, options: dict[str, Any] | None = None) -> None:
        """Reset every environment and the running episode statistics.

        Parameters
        ----------
        seed:
            Seed of the reset (a vector environment seeds sub-environment ``i``
            with ``seed + i``); also seeds the action space that random actions
            come from.
        options:
            Options for the environments' ``reset``.

        Notes
        -----
        An episode under way in the buffer ends there: its newest stored
        transition is marked truncated (``buffer.end_episodes``).
        """
        self._reset_envs(seed, options)

    def _reset_envs(self, seed: int | None, options: dict[str, Any] | None) -> tuple[int, ...]:
        """Reset the environments and every per-environment state; return the lanes cut off."""
        cut = tuple(int(j) for j in np.flatnonzero(self._ep_len > 0))
        if cut:
            # The reset ends those episodes: say so in the buffer (their newest stored
            # transitions become truncated), so they are not joined to the next ones.
            self.buffer.end_episodes(list(cut))
        # Forgotten before the reset: a reset that raises must not leave them for later
        # (nor report the same cut twice). Until it succeeds, the envs are in no known state.
        self._needs_reset = True
        self._obs, self._info = None, {}
        self._pending[:] = False
        self._ep_rew[:] = 0.0
        self._ep_len[:] = 0
        obs, info = self._env.reset(seed=seed, options=options)
        if seed is not None:
            self._env.action_space.seed(seed)
        self._obs = _copy_tree(obs) if self._copy_obs else obs
        self._info = info
        self._needs_reset = False
        return cut

    def close(self) -> None:
        """Close the environment."""
        self._env.close()

    # -- collecting ---------------------------------------------------------------------------

    def collect(
        self,
        n_step: int | None = None,
        n_episode: int | None = None,
        random: bool = False,
        reset_before_collect: bool = False,
        progress: bool = False,
    ) -> CollectStats:
        """Collect ``n_step`` transitions or ``n_episode`` episodes into the buffer.

        Parameters
        ----------
        n_step:
            Store at least this many transitions (at most ``num_envs - 1`` more).
        n_episode:
            Store exactly this many whole episodes, spread evenly over the
            environments (see the module documentation for the one exception).
        random:
            Act uniformly at random instead of asking the policy.
        reset_before_collect:
            Reset the environments first (they are reset anyway if they never
            were, or if the previous call raised: see the module documentation,
            *Failures*).
        progress:
            Show a tqdm progress bar (needs tqdm: ``pip install "replaybuf[gym]"``).

        Returns
        -------
        CollectStats
            Counts, per-episode returns and lengths, and timing of this call.

        Warns
        -----
        RuntimeWarning
            When the buffer refused a step's info and the step was stored
            without it. (Episodes cut by the reset this call begins with are
            ended as truncated and named in ``CollectStats.cut_lanes``.)
        """
        if (n_step is None) == (n_episode is None):
            raise ValueError(
                f"pass exactly one of n_step and n_episode, got {n_step=}, {n_episode=}"
            )
        for name, value in (("n_step", n_step), ("n_episode", n_episode)):
            if value is not None and (
                isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1
            ):
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        bar = _progress_bar(n_step if n_step is not None else n_episode, n_step is None, progress)
        start = time.perf_counter()
        tally = _Tally()
        cut: tuple[int, ...] = ()
        try:
            if self._needs_reset or reset_before_collect:
                cut = self._reset_envs(None, None)
            if n_step is not None:
                self._run(int(n_step), None, random, bar, tally)
            else:
                assert n_episode is not None
                self._run(None, self._quotas(int(n_episode)), random, bar, tally)
                # Discarded steps left some environments inside episodes the buffer lacks.
                self.reset_env()
        except BaseException:
            # The environments may have moved past what was stored (or be half-stepped):
            # the next collect() starts from a fresh reset (see "Failures").
            self._needs_reset = True
            raise
        finally:
            if bar is not None:
                bar.close()
            elapsed = time.perf_counter() - start
            # The lifetime counters count what went into the buffer, even if the call raised.
            self.collect_step += tally.steps
            self.collect_episode += len(tally.returns)
            self.collect_time += elapsed
        return CollectStats.from_episodes(tally.steps, tally.returns, tally.lens, elapsed, cut)

    def _quotas(self, n_episode: int) -> np.ndarray:
        """Episodes each environment contributes: even shares, under-way episodes first."""
        num = self.env_num
        quota = np.full(num, n_episode // num, dtype=np.int64)
        under_way = np.flatnonzero(self._ep_len > 0)
        idle = np.flatnonzero(self._ep_len == 0)
        extra = n_episode % num
        for i in np.concatenate([under_way, idle])[:extra]:
            quota[i] += 1
        quota[under_way] = np.maximum(quota[under_way], 1)
        return quota

    def _actions(self, obs: Any, random: bool) -> Any:
        if random or self.policy is None:
            return self._env.action_space.sample()
        act = self.policy(obs, self._info)
        if self.exploration_noise:
            act = cast(Any, self.policy).exploration_noise(act, obs)
        act = _to_numpy(act)
        if act.shape[:1] != (self.env_num,):
            raise ValueError(
                f"the policy returned actions of shape {act.shape} for {self.env_num} environments"
            )
        return act

    def _run(
        self, n_step: int | None, quota: np.ndarray | None, random: bool, bar: Any, tally: _Tally
    ) -> None:
        """The collection loop; counts the stored steps and ended episodes into ``tally``.

        ``tally`` is updated as the loop goes, so that it is right when the
        loop raises. What can fail in a step happens before its ``add`` (which
        stores all of the step or nothing): the running statistics never lag
        behind the buffer.
        """
        env, buffer, mode = self._env, self.buffer, self._mode
        all_ids = self._all_ids
        active = np.ones(self.env_num, dtype=bool) if quota is None else quota > 0
        returns, lens = tally.returns, tally.lens
        while True:
            obs = self._obs
            act = self._actions(obs, random)
            obs_next, rew, term, trunc, info = env.step(act)
            if self._copy_obs:
                obs_next = _copy_tree(obs_next)
            rew = np.asarray(rew)
            term = np.asarray(term, dtype=bool)
            trunc = np.asarray(trunc, dtype=bool)
            _check_step(rew, term, trunc, self.env_num)
            done = term | trunc
            rew_total = np.asarray(
                rew.reshape(self.env_num, -1).sum(axis=1) if rew.ndim > 1 else rew,
                dtype=np.float64,
            )
            # Rows that are real transitions of an episode this buffer is recording.
            valid = ~self._pending
            store = valid & active
            true_next = obs_next
            step_info = info
            if mode == _SAME_STEP and done.any():
                true_next = _with_final_obs(obs_next, info, done)
                step_info = _with_final_info(info, done)
            if store.all():
                ids: np.ndarray = all_ids
                rows: Any = slice(None)
            else:
                ids = np.flatnonzero(store)
                rows = ids
            if ids.size:
                batch = {
                    "obs": _take(obs, rows),
                    "act": _take(act, rows),
                    "rew": _take(rew, rows),
                    "terminated": term[rows],
                    "truncated": trunc[rows],
                    "obs_next": _take(true_next, rows),
                    "info": _numeric_info(step_info, rows, self.env_num) if self.store_info else {},
                }
                _add_steps(buffer, batch, ids)
                tally.steps += int(ids.size)
            # Running statistics of the episodes being stored (not of discarded ones).
            self._ep_rew[store] += rew_total[store]
            self._ep_len[store] += 1
            ended = done & valid
            finished_before = len(returns)
            if ended.any():
                for i in np.flatnonzero(ended & store):
                    returns.append(float(self._ep_rew[i]))
                    lens.append(int(self._ep_len[i]))
                    if quota is not None:
                        quota[i] -= 1
                        if quota[i] <= 0:
                            active[i] = False
                self._ep_rew[ended] = 0.0
                self._ep_len[ended] = 0
            if mode == _NEXT_STEP:
                # The next step of an env that just ended is its reset, not a transition.
                self._pending = ended
            elif mode == _DISABLED and done.any():
                obs_next, info = env.reset(options={"reset_mask": done.copy()})
                if self._copy_obs:
                    obs_next = _copy_tree(obs_next)
            self._obs = obs_next
            self._info = info
            if bar is not None:
                bar.update(ids.size if quota is None else len(returns) - finished_before)
            if quota is None:
                assert n_step is not None
                if tally.steps >= n_step:
                    break
            elif not active.any():
                break

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(env_num={self.env_num}, autoreset={self._mode}, "
            f"buffer={type(self.buffer).__name__}(maxsize={self.buffer.maxsize}))"
        )


@dataclass
class _Tally:
    """What a collection loop stored so far: transitions, and the episodes that ended."""

    steps: int = 0
    returns: list[float] = field(default_factory=list)
    lens: list[int] = field(default_factory=list)


def _check_step(rew: np.ndarray, term: np.ndarray, trunc: np.ndarray, num: int) -> None:
    """ValueError unless a step gave a reward and flags per environment (checked before the
    add: nothing after a successful add may fail, or the statistics would lag the buffer)."""
    for name, value in (("rewards", rew), ("terminations", term), ("truncations", trunc)):
        if value.shape[:1] != (num,) or (name != "rewards" and value.ndim != 1):
            raise ValueError(
                f"the environment returned {name} of shape {value.shape} for {num} environments"
            )


def _add_steps(buffer: Any, batch: dict[str, Any], ids: np.ndarray) -> None:
    """``buffer.add(batch, buffer_ids=ids)``; if the buffer refuses the info, add without it.

    A refused add changes nothing in the buffer, so trying again is safe. Without
    ``info`` the buffer zero-fills every info column for these rows, masks included:
    the transitions are stored and no info value claims to be real.
    """
    try:
        buffer.add(batch, buffer_ids=ids)
    except (TypeError, ValueError) as exc:
        if not batch["info"]:
            raise
        # Raises again (chained to exc) when something besides the info is wrong.
        buffer.add({**batch, "info": {}}, buffer_ids=ids)
        warnings.warn(
            f"the buffer refused this step's info ({exc}); the step's transitions were stored "
            "without info: every info value reads 0 and every mask False there",
            RuntimeWarning,
            stacklevel=4,
        )


# -- environments ----------------------------------------------------------------------------


def _autoreset_mode(env: Any) -> str:
    """The autoreset mode as a string; NEXT_STEP when the env does not say (gymnasium 1.0)."""
    mode = getattr(env, "metadata", {}).get("autoreset_mode", _NEXT_STEP)
    value = getattr(mode, "value", mode)
    if value not in (_NEXT_STEP, _SAME_STEP, _DISABLED):
        raise ValueError(f"unknown autoreset mode {mode!r}")
    return str(value)


class _OneEnv:
    """A single ``gymnasium.Env`` seen as a vector of one, with autoreset disabled.

    Only what :class:`Collector` uses: batched spaces, ``reset`` (with
    ``options["reset_mask"]``) and ``step`` with batched inputs and outputs.
    """

    num_envs = 1
    metadata: ClassVar[dict[str, Any]] = {"autoreset_mode": _DISABLED}

    def __init__(self, env: Any) -> None:
        from gymnasium.vector.utils import batch_space

        self.env = env
        self.unwrapped = env.unwrapped
        self.single_action_space = env.action_space
        self.single_observation_space = env.observation_space
        self.action_space = batch_space(env.action_space, 1)
        self.observation_space = batch_space(env.observation_space, 1)

    def reset(
        self, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        options = dict(options) if options else {}
        options.pop("reset_mask", None)  # one env: a partial reset is a reset
        obs, info = self.env.reset(seed=seed, options=options or None)
        return _batched(obs), _batched_info(info)

    def step(self, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        obs, rew, term, trunc, info = self.env.step(_first(actions))
        return (
            _batched(obs),
            np.array([rew]),
            np.array([term], dtype=bool),
            np.array([trunc], dtype=bool),
            _batched_info(info),
        )

    def close(self) -> None:
        self.env.close()


def _batched(value: Any) -> Any:
    # A copy: an env may hand out the same array again, changed, on its next step.
    if isinstance(value, Mapping):
        return {k: _batched(v) for k, v in value.items()}
    return np.array(value)[None]


def _first(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {k: _first(v) for k, v in value.items()}
    return value[0]


def _batched_info(info: Mapping[str, Any]) -> dict[str, Any]:
    """A single env's info in the vector layout: arrays of one row plus ``_key`` masks."""
    out: dict[str, Any] = {}
    for key, value in info.items():
        if isinstance(value, Mapping):
            out[key] = _batched_info(value)
        elif isinstance(value, bool | int | float | np.number | np.bool_ | np.ndarray):
            out[key] = np.array(value)[None]
        else:
            arr = np.empty(1, dtype=object)
            arr[0] = value
            out[key] = arr
        out["_" + key] = np.ones(1, dtype=bool)
    return out


# -- data helpers -----------------------------------------------------------------------------


def _to_numpy(value: Any) -> np.ndarray:
    if hasattr(value, "detach") and hasattr(value, "cpu"):
        value = value.detach().cpu().numpy()
    return np.asarray(value)


def _take(value: Any, rows: Any) -> Any:
    """Rows of an array, or of every array in a (nested) dict of arrays."""
    if isinstance(value, Mapping):
        return {k: _take(v, rows) for k, v in value.items()}
    if isinstance(rows, slice):
        return value
    return value[rows]


def _copy_tree(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {k: _copy_tree(v) for k, v in value.items()}
    return np.array(value, copy=True)


def _with_final_obs(obs: Any, info: Mapping[str, Any], done: np.ndarray) -> Any:
    """SAME_STEP autoreset: the returned obs with ``info["final_obs"]`` put back where done."""
    final = info.get("final_obs")
    if final is None:
        raise ValueError("a SAME_STEP vector env ended an episode without info['final_obs']")
    out = _copy_tree(obs)
    for i in np.flatnonzero(done):
        _set_row(out, int(i), final[i])
    return out


def _set_row(dst: Any, i: int, value: Any) -> None:
    """``dst[i] = value`` for a final observation, refusing what the batch cannot hold as it is.

    Plain assignment would broadcast a wrong shape or cut a float down to an
    int: a final observation that does not fit is an error, as it is for the
    vector environment's own batching.
    """
    if isinstance(dst, dict):
        if not isinstance(value, Mapping):
            raise TypeError(f"info['final_obs'][{i}] is not a dict like the observations")
        for k in dst:
            _set_row(dst[k], i, value[k])
        return
    row = dst[i, ...]  # a view, also for a row of a 1-d array
    arr = np.asarray(value)
    if arr.shape != row.shape:
        raise ValueError(
            f"info['final_obs'][{i}] has shape {arr.shape}, the observations' rows {row.shape}"
        )
    np.copyto(row, arr, casting="same_kind")


def _with_final_info(info: Mapping[str, Any], done: np.ndarray) -> dict[str, Any]:
    """SAME_STEP autoreset: rows that ended take their info from ``info["final_info"]``.

    Without a ``final_info`` the ended rows' own info is unknown (the top level
    holds their reset's): it is zeroed there, masks included.
    """
    final = info.get("final_info")
    top = {k: v for k, v in info.items() if k not in _FINAL_KEYS}
    return _merge_rows(top, final if isinstance(final, Mapping) else {}, done)


def _vector(value: Any, num: int) -> bool:
    """Whether ``value`` is in the vector info layout: an array with a row per environment."""
    return isinstance(value, np.ndarray) and value.shape[:1] == (num,)


def _merge_rows(top: Mapping[str, Any], final: Mapping[str, Any], rows: np.ndarray) -> dict:
    """``top`` with the rows ``rows`` (a bool mask) taken from ``final``, key by key.

    Where a key's rows cannot come from ``final`` (it lacks the key, or holds it
    in another layout) they are zeroed and the key's mask ``_key`` is False
    there, so that no mask claims a value the step did not give.
    """
    num = rows.shape[0]
    out: dict[str, Any] = {}
    unknown: list[str] = []  # keys whose ended rows are not the step's own
    for key in [*top, *(k for k in final if k not in top)]:
        a, b = top.get(key), final.get(key)
        if isinstance(a, Mapping) or isinstance(b, Mapping):
            if a is None or isinstance(a, Mapping):
                if b is not None and not isinstance(b, Mapping):
                    unknown.append(key)
                out[key] = _merge_rows(a or {}, b if isinstance(b, Mapping) else {}, rows)
            else:  # an array at the top level, a dict in final_info: keep the top level's
                out[key] = _merge_rows({key: a}, {}, rows)[key]
                unknown.append(key)
            continue
        if a is not None and not _vector(a, num):
            out[key] = a  # not in the vector layout: not stored anyway (nor its mask)
            continue
        if b is not None and not (_vector(b, num) and (a is None or a.shape[1:] == b.shape[1:])):
            b = None  # incompatible layouts: the ended rows' values are unknown
        if a is None and b is None:
            continue
        if b is None:
            unknown.append(key)
            base = np.array(a, copy=True)
            base[rows] = None if base.dtype.kind == "O" else 0
        elif a is None:
            base = np.zeros_like(b)
            base[rows] = b[rows]
        else:
            # Promote rather than cast down (a float final value into int reset values).
            base = np.array(a, dtype=np.result_type(a, b), copy=True)
            base[rows] = b[rows]
        out[key] = base
    for key in unknown:
        mask = out.get("_" + key)
        if isinstance(mask, np.ndarray) and mask.shape == (num,) and mask.dtype == bool:
            mask[rows] = False
    return out


def _numeric_info(info: Mapping[str, Any], rows: Any, num: int) -> dict[str, Any]:
    """The numeric and boolean entries of a vector info (masks included), at ``rows``.

    A mask goes with its value: when ``k`` is dropped (not numeric, not one row
    per environment, a dict with nothing numeric), so is ``_k``, and the buffer
    zero-fills its column for these rows: False. (``_k`` is a mask only where
    the info holds ``k``; otherwise it is an entry of its own.)
    """
    out: dict[str, Any] = {}
    for key, value in info.items():
        if key in _FINAL_KEYS:
            continue
        if isinstance(value, Mapping):
            sub = _numeric_info(value, rows, num)
            if sub:
                out[key] = sub
        elif _vector(value, num) and value.dtype.kind in "biuf":
            out[key] = value if isinstance(rows, slice) else value[rows]
    for key in info:
        if key not in out and "_" + key in out:
            del out["_" + key]
    return out


def _progress_bar(total: int | None, episodes: bool, enabled: bool) -> Any:
    if not enabled:
        return None
    try:
        from tqdm.auto import tqdm
    except ImportError as exc:  # pragma: no cover - tqdm comes with the gym extra
        raise ModuleNotFoundError('progress=True needs tqdm: pip install "replaybuf[gym]"') from exc
    return tqdm(total=total, unit="ep" if episodes else "step", dynamic_ncols=True, leave=False)
