"""The spec's buffer classes, as presets of :class:`ComposedReplayBuffer`.

Each class only chooses parts in its constructor — lane capacities, the
add layout, the sampler and transforms — with the reference's signature;
every behaviour comes from the composed buffer and the chosen parts. The
classes keep the reference's hierarchy, so ``isinstance`` answers as it
does there (a prioritized vector buffer is a ``PrioritizedReplayBuffer``
and a ``ReplayBufferManager``); as no class but the composed one has logic,
the multiple inheritance is only in the types.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from replaybuf.buffer.composed import ComposedReplayBuffer
from replaybuf.buffer.config import MAX_LANES, MAX_SLOTS, BufferConfig, capacity, positive_int
from replaybuf.core.compressed import parse_compress
from replaybuf.limiter import RateLimiter
from replaybuf.sampling import Hindsight, Prioritized
from replaybuf.sampling.hindsight import RewardFn

__all__ = [
    "CachedReplayBuffer",
    "HERReplayBuffer",
    "HERReplayBufferManager",
    "HERVectorReplayBuffer",
    "PrioritizedReplayBuffer",
    "PrioritizedReplayBufferManager",
    "PrioritizedVectorReplayBuffer",
    "ReplayBuffer",
    "ReplayBufferManager",
    "VectorReplayBuffer",
]

# The settings every face takes as keyword arguments (as ReplayBuffer's).
_SETTINGS = (
    "stack_num",
    "ignore_obs_next",
    "save_only_last_obs",
    "sample_avail",
    "random_seed",
    "rate_limiter",
    "storage",
    "path",
    "compress",
)


def _settings(face: str, kwargs: dict[str, Any]) -> dict[str, Any]:
    unknown = sorted(set(kwargs) - set(_SETTINGS))
    if unknown:
        raise TypeError(f"{face}() got unexpected keyword arguments {unknown}")
    return kwargs


def _compress(compress: Any) -> dict[str, Any]:
    """``compress=`` of a manager: its lane buffers' setting unless given (None)."""
    return {} if compress is None else {"compress": parse_compress(compress)}


def _is_zero(size: Any) -> bool:
    """``ReplayBuffer(0)``: the reference builds it (it holds nothing; add refuses)."""
    return isinstance(size, int | np.integer) and not isinstance(size, bool) and size == 0


def _lanes(total_size: int, buffer_num: int) -> tuple[int, ...]:
    total_size = capacity(total_size, "total_size")
    buffer_num = positive_int(buffer_num, "buffer_num")
    if buffer_num > MAX_LANES:
        raise ValueError(f"buffer_num must be at most {MAX_LANES}, got {buffer_num}")
    lane = -(-total_size // buffer_num)
    if lane * buffer_num > MAX_SLOTS:
        raise ValueError(
            f"{buffer_num} lanes of {lane} transitions exceed the 2**48 = {MAX_SLOTS} a buffer "
            "may hold (total_size, buffer_num)"
        )
    return (lane,) * buffer_num


def _from_list(
    face: str, buffer_list: Sequence[ComposedReplayBuffer], lane_type: type
) -> BufferConfig:
    """The configuration of a manager of ``buffer_list`` (empty ``lane_type`` buffers, alike)."""
    buffers = list(buffer_list)
    if not buffers:
        raise ValueError(f"buffer_list is empty: a {face} needs at least one buffer")
    first = buffers[0]
    for j, buf in enumerate(buffers):
        if type(buf) is not lane_type:
            raise TypeError(
                f"buffer_list[{j}] is a {type(buf).__name__}; a {face} manages "
                f"{lane_type.__name__} lanes"
            )
        if buf.config.replace(capacities=first.config.capacities) != first.config:
            raise ValueError(f"buffer_list[{j}] is configured differently from buffer_list[0]")
        if len(buf) or buf._storage.tree:
            raise ValueError(f"buffer_list[{j}] is not empty; a {face} starts from empty buffers")
        if buf.rate_limiter is not None:
            raise ValueError(
                f"buffer_list[{j}] has a rate limiter, which would limit none of the "
                f"{face}'s calls: pass rate_limiter= to the {face}"
            )
    return first.config.replace(capacities=tuple(b.maxsize for b in buffers), rows_per_lane=True)


class ReplayBuffer(ComposedReplayBuffer):
    """A circular buffer of transitions that tracks episodes (one lane, uniform sampling).

    Parameters
    ----------
    size:
        Capacity in transitions; when full, the oldest transition is overwritten.
    stack_num:
        Frames stacked by :meth:`get` and in sampled ``obs``/``obs_next``; stacks
        never reach across an episode start.
    ignore_obs_next:
        Do not store ``obs_next``; rebuild it from the next transition's ``obs``.
    save_only_last_obs:
        Observations arrive already stacked; store only their last frame.
    sample_avail:
        With ``stack_num > 1``, sample only transitions with a complete stack.
    random_seed:
        Seed of the sampling generator (NumPy's ``RandomState`` stream, so that
        draws match the reference's).
    rate_limiter:
        A :class:`~replaybuf.SampleToInsertRatio` or :class:`~replaybuf.MinSize`
        (every face takes one): ``sample`` and ``add`` then wait as it says.
    compress:
        Columns kept compressed (every face takes it; a manager defaults to its
        lane buffers' setting): ``"lz4"`` for every image-like column (uint8, at
        least two dimensions per row) or ``{"obs": "lz4"}`` for named key paths.
        Needs the ``compress`` extra. Reads and samples are exactly those of an
        uncompressed buffer; see the README's "Compressed observations".

    Examples
    --------
    >>> buf = ReplayBuffer(size=3)
    >>> for i in range(4):
    ...     _ = buf.add(Batch(obs=i, act=0, rew=1.0, terminated=i == 3,
    ...                       truncated=False, obs_next=i + 1, info={}))
    >>> buf.obs[: len(buf)]
    array([3, 1, 2])
    """

    def __init__(
        self,
        size: int,
        stack_num: int = 1,
        ignore_obs_next: bool = False,
        save_only_last_obs: bool = False,
        sample_avail: bool = False,
        random_seed: int = 42,
        *,
        rate_limiter: RateLimiter | None = None,
        storage: str = "ram",
        path: str | None = None,
        compress: str | Mapping[str, str] | None = None,
    ) -> None:
        ComposedReplayBuffer.__init__(
            self,
            (0 if _is_zero(size) else capacity(size, "size"),),
            stack_num=stack_num,
            ignore_obs_next=ignore_obs_next,
            save_only_last_obs=save_only_last_obs,
            sample_avail=sample_avail,
            random_seed=random_seed,
            rows_per_lane=False,
            rate_limiter=rate_limiter,
            storage=storage,
            path=path,
            compress=compress,
        )


class ReplayBufferManager(ReplayBuffer):
    """One buffer made of several lanes (sub-buffers) laid out in one contiguous storage.

    Each lane is a circular queue of its own with its own episode tracking;
    ``prev``/``next`` and frame stacks never cross a lane edge; sampling is
    uniform over every stored transition.

    Parameters
    ----------
    buffer_list:
        Empty ``ReplayBuffer`` objects with the same configuration; lane ``j``
        gets the capacity of ``buffer_list[j]``. The buffers themselves are not
        used afterwards.
    rate_limiter:
        As for :class:`ReplayBuffer` (the lane buffers must have none).

    Examples
    --------
    >>> buf = ReplayBufferManager([ReplayBuffer(3), ReplayBuffer(3)])
    >>> buf.subbuffer_edges
    array([0, 3, 6])
    """

    def __init__(
        self,
        buffer_list: Sequence[ReplayBuffer],
        *,
        rate_limiter: RateLimiter | None = None,
        storage: str = "ram",
        path: str | None = None,
        compress: str | Mapping[str, str] | None = None,
    ) -> None:
        config = _from_list("ReplayBufferManager", buffer_list, ReplayBuffer)
        self._build(config.replace(storage=storage, **_compress(compress)), path=path)
        self._bind_limiter(rate_limiter)


class VectorReplayBuffer(ReplayBufferManager):
    """``buffer_num`` lanes of ``ceil(total_size / buffer_num)`` transitions each.

    The usual buffer for vectorized environments: environment ``i`` writes
    to lane ``i`` through ``add(batch, buffer_ids=...)``.

    Parameters
    ----------
    total_size:
        Total capacity (rounded up to a multiple of ``buffer_num``).
    buffer_num:
        Number of lanes.
    **kwargs:
        ``stack_num``, ``ignore_obs_next``, ``save_only_last_obs``,
        ``sample_avail``, ``random_seed``, ``rate_limiter``, as for :class:`ReplayBuffer`.

    Examples
    --------
    >>> buf = VectorReplayBuffer(total_size=100, buffer_num=4)
    >>> buf.subbuffer_edges
    array([  0,  25,  50,  75, 100])
    """

    def __init__(self, total_size: int, buffer_num: int, **kwargs: Any) -> None:
        ComposedReplayBuffer.__init__(
            self,
            _lanes(total_size, buffer_num),
            rows_per_lane=True,
            **_settings("VectorReplayBuffer", kwargs),
        )


class PrioritizedReplayBuffer(ReplayBuffer):
    """A replay buffer that samples transitions in proportion to ``priority ** alpha``.

    Parameters
    ----------
    size:
        Capacity in transitions.
    alpha:
        Prioritization exponent (> 0; small values approach uniform sampling).
    beta:
        Importance-sampling exponent (>= 0), usually annealed towards 1 with
        ``set_beta``.
    weight_norm:
        Divide the importance weights of a batch by their maximum.
    **kwargs:
        As for :class:`ReplayBuffer`.

    Notes
    -----
    Sampled batches carry the importance weights in ``batch.weight``; feed the
    new TD errors back with ``update_weight(indices, td_errors)``. An update for
    a transition overwritten since it was sampled is ignored (``stale_updates``
    counts them).

    Examples
    --------
    >>> buf = PrioritizedReplayBuffer(size=8, alpha=0.6, beta=0.4)
    >>> for i in range(4):
    ...     _ = buf.add(Batch(obs=i, act=0, rew=0.0, terminated=False, truncated=False))
    >>> batch, idx = buf.sample(2)
    >>> batch.weight
    array([1., 1.])
    >>> buf.update_weight(idx, np.array([0.5, 2.0]))
    """

    def __init__(
        self,
        size: int,
        alpha: float,
        beta: float,
        weight_norm: bool = True,
        **kwargs: Any,
    ) -> None:
        ComposedReplayBuffer.__init__(
            self,
            (capacity(size, "size"),),
            Prioritized(alpha, beta, weight_norm),
            rows_per_lane=False,
            **_settings("PrioritizedReplayBuffer", kwargs),
        )


class PrioritizedReplayBufferManager(PrioritizedReplayBuffer, ReplayBufferManager):
    """Prioritized replay over lanes given as empty ``PrioritizedReplayBuffer`` objects.

    One sum tree spans every lane, so sampling is proportional to priority
    over all stored transitions.

    Examples
    --------
    >>> lanes = [PrioritizedReplayBuffer(4, alpha=0.6, beta=0.4) for _ in range(2)]
    >>> PrioritizedReplayBufferManager(lanes).maxsize
    8
    """

    def __init__(
        self,
        buffer_list: Sequence[PrioritizedReplayBuffer],
        *,
        rate_limiter: RateLimiter | None = None,
        storage: str = "ram",
        path: str | None = None,
        compress: str | Mapping[str, str] | None = None,
    ) -> None:
        config = _from_list("PrioritizedReplayBufferManager", buffer_list, PrioritizedReplayBuffer)
        self._build(config.replace(storage=storage, **_compress(compress)), path=path)
        self._bind_limiter(rate_limiter)


class PrioritizedVectorReplayBuffer(PrioritizedReplayBufferManager):
    """Prioritized replay over ``buffer_num`` lanes of ``ceil(total_size / buffer_num)`` each.

    One sum tree spans every lane, so sampling is proportional to priority
    over all stored transitions; lanes keep their own episodes as in
    :class:`VectorReplayBuffer`.

    Examples
    --------
    >>> buf = PrioritizedVectorReplayBuffer(100, 4, alpha=0.6, beta=0.4)
    >>> buf.buffer_num, buf.maxsize
    (4, 100)
    """

    def __init__(
        self,
        total_size: int,
        buffer_num: int,
        alpha: float,
        beta: float,
        weight_norm: bool = True,
        **kwargs: Any,
    ) -> None:
        ComposedReplayBuffer.__init__(
            self,
            _lanes(total_size, buffer_num),
            Prioritized(alpha, beta, weight_norm),
            rows_per_lane=True,
            **_settings("PrioritizedVectorReplayBuffer", kwargs),
        )


class CachedReplayBuffer(ReplayBufferManager):
    """A main buffer plus ``cached_buffer_num`` cache lanes of ``max_episode_length`` each.

    Layout: ``| main lane | cache lane 0 | ... | cache lane n-1 |`` over one
    storage. Environment ``i`` writes to cache lane ``i``; when its episode
    ends, the episode is copied into the main lane (in order, wrapping as a
    circular queue) and the cache lane is emptied. Sampling draws from every
    stored transition, main and caches alike, as for any many-lane buffer.

    Parameters
    ----------
    main_buffer:
        An empty plain :class:`ReplayBuffer`; its size and settings are used
        for the main lane (and its settings for the cache lanes).
    cached_buffer_num:
        Number of cache lanes (one per environment).
    max_episode_length:
        Capacity of each cache lane. A longer episode keeps only its last
        ``max_episode_length`` steps when it is committed.
    rate_limiter:
        As for :class:`ReplayBuffer` (``main_buffer`` must have none); the rows
        cached and the rows in the main lane count alike.

    Notes
    -----
    ``add(batch, buffer_ids)`` takes cache ids ``0 .. cached_buffer_num - 1``.
    It returns, per row, the slot written and the episode's return, length
    and start; for a row that ends an episode the slot and start are those
    of the committed copy in the main lane (``-1`` if nothing was committed).

    Examples
    --------
    >>> buf = CachedReplayBuffer(ReplayBuffer(10), cached_buffer_num=2, max_episode_length=5)
    >>> buf.subbuffer_edges
    array([ 0, 10, 15, 20])
    """

    def __init__(
        self,
        main_buffer: ReplayBuffer,
        cached_buffer_num: int,
        max_episode_length: int,
        *,
        rate_limiter: RateLimiter | None = None,
        storage: str = "ram",
        path: str | None = None,
        compress: str | Mapping[str, str] | None = None,
    ) -> None:
        caches = positive_int(cached_buffer_num, "cached_buffer_num")
        if caches > MAX_LANES:
            raise ValueError(f"cached_buffer_num must be at most {MAX_LANES}, got {caches}")
        length = capacity(max_episode_length, "max_episode_length")
        plain = isinstance(main_buffer, ReplayBuffer) and (
            type(main_buffer) is ReplayBuffer
            or (  # a subclass that only adapts the interface (replaybuf.tianshou's)
                main_buffer.buffer_num == 1
                and type(main_buffer.config.sampler).__name__ == "Uniform"
                and not main_buffer.config.transforms
            )
        )
        if not plain:
            raise TypeError(
                f"main_buffer must be a plain ReplayBuffer, got {type(main_buffer).__name__}"
            )
        if len(main_buffer) or main_buffer._storage.tree:
            raise ValueError("main_buffer must be empty")
        if main_buffer.rate_limiter is not None:
            raise ValueError(
                "main_buffer has a rate limiter: pass rate_limiter= to the CachedReplayBuffer"
            )
        self._build(
            main_buffer.config.replace(
                capacities=(main_buffer.maxsize, *(length,) * caches),
                rows_per_lane=True,
                cached=True,
                storage=storage,
                **_compress(compress),
            ),
            path=path,
        )
        self._bind_limiter(rate_limiter)


class HERReplayBuffer(ReplayBuffer):
    """A replay buffer for goal-conditioned tasks that relabels sampled goals in hindsight.

    Observations must be dicts with ``observation``, ``achieved_goal`` and
    ``desired_goal``. Sampled batches are relabelled (see
    :mod:`replaybuf.sampling.hindsight`); the storage never is.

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
        ComposedReplayBuffer.__init__(
            self,
            (capacity(size, "size"),),
            transforms=(Hindsight(compute_reward_fn, horizon, future_k),),
            rows_per_lane=False,
            **_settings("HERReplayBuffer", kwargs),
        )


class HERReplayBufferManager(HERReplayBuffer, ReplayBufferManager):
    """Hindsight relabelling over lanes given as empty ``HERReplayBuffer`` objects.

    Examples
    --------
    >>> fn = lambda ag, g: np.zeros(len(ag))
    >>> HERReplayBufferManager([HERReplayBuffer(4, fn, horizon=3)] * 2).buffer_num
    2
    """

    def __init__(
        self,
        buffer_list: Sequence[HERReplayBuffer],
        *,
        rate_limiter: RateLimiter | None = None,
        storage: str = "ram",
        path: str | None = None,
        compress: str | Mapping[str, str] | None = None,
    ) -> None:
        config = _from_list("HERReplayBufferManager", buffer_list, HERReplayBuffer)
        self._build(config.replace(storage=storage, **_compress(compress)), path=path)
        self._bind_limiter(rate_limiter)


class HERVectorReplayBuffer(HERReplayBufferManager):
    """HER over ``buffer_num`` lanes of ``ceil(total_size / buffer_num)`` transitions each.

    Examples
    --------
    >>> fn = lambda ag, g: np.zeros(len(ag))
    >>> HERVectorReplayBuffer(20, 4, fn, horizon=5).subbuffer_edges.tolist()
    [0, 5, 10, 15, 20]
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
        ComposedReplayBuffer.__init__(
            self,
            _lanes(total_size, buffer_num),
            transforms=(Hindsight(compute_reward_fn, horizon, future_k),),
            rows_per_lane=True,
            **_settings("HERVectorReplayBuffer", kwargs),
        )
