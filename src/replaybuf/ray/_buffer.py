"""``DistributedReplayBuffer``: a vector buffer whose lanes live in shards on Ray actors.

Layout: ``buffer_num`` lanes of ``ceil(total_size / buffer_num)`` slots, as in
:class:`~replaybuf.VectorReplayBuffer`, dealt to ``num_shards`` shards in
contiguous ranges (shard ``k`` owns lanes ``lane_start[k]`` to
``lane_start[k + 1]``). A global index is the slot a one-machine vector
buffer of the same size would use: lane ``j``'s slots are
``j * lane_size + [0, lane_size)``, so shard ``k``'s slot ``s`` is
``offsets[k] + s``.

Sampling is exact: one buffer holding every shard's transitions draws each
row from ``p_i / sum(p)`` (``p`` is 1 for uniform buffers, ``priority ** alpha``
for prioritized ones). Drawing a shard with probability ``M_k / M`` (``M_k`` its
mass: stored transitions, or total priority) and then a row within it with
``p_i / M_k`` gives the same ``p_i / M``; so the learner draws the batch's
per-shard counts from the multinomial of the masses and each shard draws its
count with its own sampler. Importance weights are computed by the learner
from the priorities of the drawn rows and the global minimum, with the same
formula as the one-machine sampler.
"""

from __future__ import annotations

import functools
import math
import os
import sys
import threading
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np

from replaybuf.batch import Batch
from replaybuf.batch._convert import tensor_to_numpy
from replaybuf.buffer.config import MAX_LANES, capacity, positive_int
from replaybuf.errors import BufferFileError, ReplayBufError
from replaybuf.limiter import RateLimiter, timeout_seconds
from replaybuf.ray import _manifest
from replaybuf.ray._limiter import MAX_WAITERS, LimiterServer, RemoteRateLimiter
from replaybuf.ray._linger import Linger
from replaybuf.ray._shard import ShardServer, buffer_config
from replaybuf.sampling.prioritized import check_beta, check_number
from replaybuf.sampling.stamps import stamp_of, stamped

if TYPE_CHECKING:
    from replaybuf.buffer.prefetch import Prefetcher

__all__ = ["DistributedReplayBuffer", "ShardRestartedWarning", "ShardUnavailableError"]

# The keyword arguments every shard's buffer takes (as VectorReplayBuffer's).
_SETTINGS = ("stack_num", "ignore_obs_next", "save_only_last_obs", "sample_avail")
_DEFAULT_SHARD_OPTIONS: dict[str, Any] = {"num_cpus": 0}
# Priority updates held per shard for the next status call before they are sent alone.
_MAX_HELD_UPDATES = 8
# How long a call waits for a shard that Ray is restarting before giving up.
_RESTART_TIMEOUT = 60.0

_F = TypeVar("_F", bound=Callable[..., Any])


def _locked(method: _F) -> _F:
    """Run ``method`` holding the handle's lock (its timer thread sends from the same
    state), first raising an error the timer met since the last call."""

    @functools.wraps(method)
    def locked(self: DistributedReplayBuffer, *args: Any, **kwargs: Any) -> Any:
        with self._mutex:
            self._raise_deferred()
            return method(self, *args, **kwargs)

    return locked  # type: ignore[return-value]


def _delay(value: Any) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise TypeError(f"max_add_delay must be None or seconds, got {type(value).__name__}")
    seconds = float(value)
    if not (0 <= seconds < math.inf):
        raise ValueError(f"max_add_delay must be None or finite seconds >= 0, got {value!r}")
    return seconds


class ShardUnavailableError(ReplayBufError, RuntimeError):
    """A shard's actor died and is not coming back (restarts off or used up).

    ``shard`` is the shard's position. The other shards keep their data.

    Examples
    --------
    >>> err = ShardUnavailableError(2, "its actor died")
    >>> err.shard, str(err)
    (2, 'shard 2 is unavailable: its actor died')
    """

    def __init__(self, shard: int, why: str) -> None:
        super().__init__(f"shard {shard} is unavailable: {why}")
        self.shard = shard


class _Restarting(ShardUnavailableError):
    """The shard's actor is being restarted by Ray (a call may be tried again)."""


class ShardRestartedWarning(UserWarning):
    """A shard's actor died and Ray restarted it: what it holds now and what was lost.

    Examples
    --------
    >>> issubclass(ShardRestartedWarning, UserWarning)
    True
    """


@dataclass(frozen=True)
class _Layout:
    """What a distributed buffer is: sizes, lanes per shard, the buffer spec (JSON-able)."""

    total_size: int
    buffer_num: int
    num_shards: int
    prioritized: bool
    alpha: float | None
    beta: float | None
    weight_norm: bool
    settings: dict[str, Any]
    random_seed: int

    @property
    def lane_size(self) -> int:
        return -(-self.total_size // self.buffer_num)

    @property
    def lanes_per_shard(self) -> list[int]:
        base, extra = divmod(self.buffer_num, self.num_shards)
        return [base + (k < extra) for k in range(self.num_shards)]

    def shard_spec(self, k: int) -> dict[str, Any]:
        # Shard 0 keeps the seed itself, so one shard samples as one buffer does.
        seed = self.random_seed
        if k:
            seed = int(np.random.SeedSequence([self.random_seed, k]).generate_state(1)[0])
        return {
            "lanes": self.lanes_per_shard[k],
            "lane_size": self.lane_size,
            "prioritized": self.prioritized,
            "alpha": self.alpha,
            "beta": self.beta,
            "weight_norm": self.weight_norm,
            "settings": dict(self.settings),
            "random_seed": seed,
        }

    def to_json(self) -> dict[str, Any]:
        return {
            "total_size": self.total_size,
            "buffer_num": self.buffer_num,
            "num_shards": self.num_shards,
            "prioritized": self.prioritized,
            "alpha": self.alpha,
            "beta": self.beta,
            "buffer_kwargs": dict(
                self.settings,
                random_seed=self.random_seed,
                **({"weight_norm": self.weight_norm} if self.prioritized else {}),
            ),
        }


def _layout(
    total_size: Any,
    buffer_num: Any,
    num_shards: Any,
    prioritized: Any,
    alpha: Any,
    beta: Any,
    buffer_kwargs: Mapping[str, Any],
) -> _Layout:
    """The checked layout, or TypeError/ValueError naming the argument."""
    total_size = capacity(total_size, "total_size")
    buffer_num = positive_int(buffer_num, "buffer_num")
    if buffer_num > MAX_LANES:
        raise ValueError(f"buffer_num must be at most {MAX_LANES}, got {buffer_num}")
    num_shards = positive_int(num_shards, "num_shards")
    if num_shards > buffer_num:
        raise ValueError(
            f"num_shards ({num_shards}) must not exceed buffer_num ({buffer_num}): "
            "every shard owns at least one lane"
        )
    if not isinstance(prioritized, bool | np.bool_):
        raise TypeError(f"prioritized must be a bool, got {type(prioritized).__name__}")
    prioritized = bool(prioritized)
    allowed = _SETTINGS + ("random_seed",) + (("weight_norm",) if prioritized else ())
    unknown = sorted(set(buffer_kwargs) - set(allowed))
    if unknown:
        raise TypeError(
            f"DistributedReplayBuffer() got unexpected keyword arguments {unknown} "
            f"(buffer keywords: {sorted(allowed)})"
        )
    kwargs = dict(buffer_kwargs)
    weight_norm = kwargs.pop("weight_norm", True)
    seed = kwargs.pop("random_seed", 42)
    if prioritized:
        if alpha is None or beta is None:
            raise TypeError("a prioritized DistributedReplayBuffer needs alpha and beta")
        alpha, beta = check_number("alpha", alpha), check_beta(beta)
    elif alpha is not None or beta is not None:
        raise ValueError("alpha and beta are for prioritized=True buffers")
    layout = _Layout(
        total_size,
        buffer_num,
        num_shards,
        prioritized,
        alpha,
        beta,
        bool(weight_norm) if isinstance(weight_norm, bool | np.bool_) else weight_norm,
        kwargs,
        seed,
    )
    for k in range(num_shards):  # the buffer configuration checks the rest, allocating nothing
        config = buffer_config(layout.shard_spec(k))
    return _Layout(
        total_size,
        buffer_num,
        num_shards,
        prioritized,
        alpha,
        beta,
        layout.weight_norm,
        {name: getattr(config, name) for name in kwargs},
        int(seed),
    )


def _learner_rng(seed: int) -> np.random.Generator:
    """The generator of per-shard counts (separate from every shard's stream)."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, 2**32])))


def _shard_options(given: Any, num_shards: int) -> list[dict[str, Any]]:
    """One options dict per shard from ``shard_options`` (a dict, or one per shard)."""
    if given is None:
        given = _DEFAULT_SHARD_OPTIONS
    if isinstance(given, Mapping):
        given = [given] * num_shards
    elif not isinstance(given, Sequence) or isinstance(given, str) or len(given) != num_shards:
        raise TypeError(
            f"shard_options must be a dict or a sequence of {num_shards} dicts (one per shard)"
        )
    out = []
    for options in given:
        if not isinstance(options, Mapping):
            raise TypeError(f"shard_options must hold dicts, got {type(options).__name__}")
        for key in ("max_restarts", "max_task_retries", "max_concurrency"):
            if key in options:
                raise ValueError(f"shard_options must not set {key!r}: the buffer sets it")
        out.append(dict(options))
    return out


def _placement(options: Mapping[str, Any]) -> dict[str, Any]:
    """The shard options that say where an actor runs (the coordinator goes there too)."""
    return {k: v for k, v in options.items() if k in ("scheduling_strategy", "resources")}


class DistributedReplayBuffer:
    """A vector replay buffer sharded over Ray actors, sampled exactly as one buffer.

    ``buffer_num`` lanes (one per environment) of ``ceil(total_size /
    buffer_num)`` transitions are dealt to ``num_shards`` shard actors in
    contiguous ranges. Each shard holds a :class:`~replaybuf.VectorReplayBuffer`
    (``prioritized=True``: a :class:`~replaybuf.PrioritizedVectorReplayBuffer`)
    of its lanes. ``sample`` draws from all shards with the distribution of
    one buffer holding everything: uniform over every stored transition, or
    in proportion to ``priority ** alpha`` over all shards, with importance
    weights from the global minimum.

    The object is a handle: pass it to other Ray actors or tasks, and each
    copy adds from there. Adds are buffered per shard (``add_batch_rows``
    rows per remote call, or what has gathered once the oldest row has waited
    ``max_add_delay`` seconds) and sent asynchronously; at most
    ``max_adds_in_flight`` calls of one handle are in flight, so a slow shard
    slows its writers instead of queueing without bound. :meth:`flush` sends
    what is buffered and waits for it; ``sample`` and ``len`` send this
    handle's buffered adds first, and Ray runs one caller's calls to an actor
    in order, so they see them.

    Parameters
    ----------
    total_size, buffer_num:
        As for :class:`~replaybuf.VectorReplayBuffer`: the lanes and their size.
    num_shards:
        Number of shard actors (at most ``buffer_num``).
    prioritized:
        Prioritized replay (``weight_norm=`` may be given too, as for
        :class:`~replaybuf.PrioritizedVectorReplayBuffer`).
    alpha:
        With ``prioritized``: how much priorities count.
    beta:
        With ``prioritized``: the importance-sampling exponent.
    checkpoint_dir:
        Folder of :meth:`save` when called without one; a shard that Ray
        restarts loads its file of the checkpoint there.
    max_restarts:
        Ray's actor restarts per shard (``-1``: always; ``0``: none, a dead
        shard makes every call raise :class:`ShardUnavailableError`).
    add_batch_rows:
        Rows buffered per shard before one remote add call.
    max_adds_in_flight:
        Remote calls (adds and priority updates) one handle may have
        unanswered; the next one waits.
    max_add_delay:
        Seconds a buffered row waits at most before the handle sends it with
        whatever else has gathered for its shard (a background thread of the
        handle's process, started by its first add; with a rate limiter, rows
        not admitted yet wait on). ``None``: rows are sent only once
        ``add_batch_rows`` have gathered, or by ``flush``/``sample``/``len``.
    shard_options:
        Options for the shard actors (``ray.remote(...).options(**)``:
        ``num_cpus``, ``resources``, ``scheduling_strategy``, ...), or a
        sequence of one such dict per shard (to pin each to a node);
        default ``{"num_cpus": 0}``. A rate limiter's coordinator goes
        where shard 0's ``resources`` / ``scheduling_strategy`` say.
    **buffer_kwargs:
        ``stack_num``, ``ignore_obs_next``, ``save_only_last_obs``,
        ``sample_avail``, ``random_seed`` (and ``weight_norm``) of every
        shard's buffer. Shard 0 samples with ``random_seed``, shard ``k``
        with a seed derived from it.

    Examples
    --------
    >>> import ray
    >>> from replaybuf import Batch
    >>> from replaybuf.ray import DistributedReplayBuffer
    >>> _ = ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    >>> buf = DistributedReplayBuffer(64, buffer_num=4, num_shards=2, prioritized=True,
    ...                               alpha=0.6, beta=0.4)
    >>> for t in range(3):
    ...     buf.add(Batch(obs=[t] * 4, act=[0] * 4, rew=[1.0] * 4,
    ...                   terminated=[False] * 4, truncated=[False] * 4))
    >>> len(buf)
    12
    >>> batch, indices = buf.sample(8)
    >>> batch.obs.shape, batch.weight.shape
    ((8,), (8,))
    >>> buf.update_weight(indices, np.ones(8))
    >>> buf.close()
    >>> ray.shutdown()
    """

    def __init__(
        self,
        total_size: int,
        buffer_num: int,
        num_shards: int,
        prioritized: bool = False,
        alpha: float | None = None,
        beta: float | None = None,
        *,
        checkpoint_dir: str | os.PathLike[str] | None = None,
        max_restarts: int = 0,
        add_batch_rows: int = 64,
        max_adds_in_flight: int = 8,
        max_add_delay: float | None = 0.05,
        shard_options: Mapping[str, Any] | Sequence[Mapping[str, Any]] | None = None,
        rate_limiter: RateLimiter | None = None,
        **buffer_kwargs: Any,
    ) -> None:
        layout = _layout(
            total_size, buffer_num, num_shards, prioritized, alpha, beta, buffer_kwargs
        )
        self._start(
            layout,
            checkpoint_dir,
            max_restarts,
            add_batch_rows,
            max_adds_in_flight,
            shard_options,
            rate_limiter,
            restore=False,
            max_add_delay=max_add_delay,
        )

    def _start(
        self,
        layout: _Layout,
        checkpoint_dir: Any,
        max_restarts: Any,
        add_batch_rows: Any,
        max_adds_in_flight: Any,
        shard_options: Any,
        rate_limiter: RateLimiter | None,
        restore: bool,
        max_add_delay: Any = 0.05,
    ) -> None:
        """Check the handle's options, then start the shard actors (the only place that does)."""
        if rate_limiter is not None:
            if not isinstance(rate_limiter, RateLimiter):
                raise TypeError(
                    "rate_limiter must be a replaybuf.SampleToInsertRatio or MinSize, got "
                    f"{type(rate_limiter).__name__}"
                )
            if rate_limiter.bound:
                raise ValueError(
                    f"this {type(rate_limiter).__name__} already limits another buffer: make "
                    "one limiter per buffer"
                )
            if rate_limiter.min_size_to_sample > layout.lane_size * layout.buffer_num:
                raise ValueError(
                    f"min_size_to_sample = {rate_limiter.min_size_to_sample} is more than the "
                    f"buffer holds ({layout.lane_size * layout.buffer_num} transitions)"
                )
        if isinstance(max_restarts, bool) or not isinstance(max_restarts, int | np.integer):
            raise TypeError(f"max_restarts must be an int, got {type(max_restarts).__name__}")
        if max_restarts < -1:
            raise ValueError(f"max_restarts must be >= -1, got {max_restarts}")
        per_shard = _shard_options(shard_options, layout.num_shards)
        folder = None if checkpoint_dir is None else os.fspath(checkpoint_dir)
        self._configure(
            layout,
            positive_int(add_batch_rows, "add_batch_rows"),
            positive_int(max_adds_in_flight, "max_adds_in_flight"),
            int(max_restarts),
            folder,
            _delay(max_add_delay),
        )
        import ray

        actor: Any = ray.remote(ShardServer)
        self._shards: tuple[Any, ...] = tuple(
            actor.options(
                max_restarts=int(max_restarts), max_task_retries=0, max_concurrency=1, **options
            ).remote(k, layout.shard_spec(k), folder, restore)
            for k, options in enumerate(per_shard)
        )
        reports = self._ask([(k, "report", ()) for k in range(layout.num_shards)])
        self._tokens = [r["token"] for r in reports]
        self._seen_inserted = [r["inserted_at_checkpoint"] for r in reports]
        self._coordinator: Any = None
        if rate_limiter is not None:
            lengths = np.concatenate(
                self._ask([(k, "lane_lengths", ()) for k in range(layout.num_shards)])
            )
            self._coordinator = (
                ray.remote(LimiterServer)
                .options(num_cpus=0, max_concurrency=MAX_WAITERS, **_placement(per_shard[0]))
                .remote(rate_limiter, layout.lane_size, lengths)
            )
            self._limited(self._coordinator.stats.remote())  # started, or its error now

    def _limited(self, ref: Any) -> Any:
        """``ray.get(ref)`` of a call to the limiter's coordinator; its errors as they are."""
        import ray
        from ray.exceptions import RayActorError, RayTaskError

        try:
            return ray.get(ref)
        except RayTaskError as exc:
            cause = getattr(exc, "cause", None)
            if isinstance(cause, Exception):
                raise cause from None
            raise
        except RayActorError as exc:
            raise ReplayBufError(
                f"the rate limiter's coordinator actor died ({type(exc).__name__}); the "
                "buffer cannot add or sample under its limiter any more"
            ) from None

    @property
    def rate_limiter(self) -> RemoteRateLimiter | None:
        """The limiter counting over all shards (its stats and settings), or None."""
        if self._coordinator is None:
            return None
        return RemoteRateLimiter(self._coordinator, self._limited)

    def _configure(
        self,
        layout: _Layout,
        add_batch_rows: int,
        max_adds_in_flight: int,
        max_restarts: int,
        checkpoint_dir: str | None,
        max_add_delay: float | None,
    ) -> None:
        """Set what every handle knows; fresh local state (buffered adds, calls in flight)."""
        self._layout = layout
        self._max_add_delay = max_add_delay
        # The handle's state is shared with its timer thread (one per process, lazily).
        self._mutex = threading.RLock()
        self._linger: Linger | None = None
        self._deferred: BaseException | None = None
        self._closed = False
        self._add_batch_rows = add_batch_rows
        self._max_in_flight = max_adds_in_flight
        self._max_restarts = max_restarts
        self._checkpoint_dir = checkpoint_dir
        per = layout.lanes_per_shard
        self._lane_start = np.concatenate([[0], np.cumsum(per)]).astype(np.int64)
        self._shard_of_lane = np.repeat(np.arange(layout.num_shards), per).astype(np.int64)
        self._offsets = self._lane_start * layout.lane_size
        self._beta = layout.beta
        self._rng = _learner_rng(layout.random_seed)
        self._pending: list[list[tuple[Batch, np.ndarray]]] = [[] for _ in per]
        self._pending_rows = [0] * layout.num_shards
        self._since: list[float | None] = [None] * layout.num_shards  # oldest buffered row
        self._updates: list[list[tuple[Any, ...]]] = [[] for _ in per]
        self._in_flight: list[tuple[str, int, Any, int]] = []
        self.lost_rows = 0
        self.fault_reports: list[dict[str, Any]] = []

    # -- handles travel to other actors --------------------------------------------------------

    def __getstate__(self) -> dict[str, Any]:
        return {
            "layout": self._layout,
            "shards": self._shards,
            "tokens": list(self._tokens),
            "seen_inserted": list(self._seen_inserted),
            "options": (
                self._add_batch_rows,
                self._max_in_flight,
                self._max_restarts,
                self._checkpoint_dir,
                self._max_add_delay,
            ),
            "beta": self._beta,
            "coordinator": self._coordinator,
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        batch_rows, in_flight, restarts, folder, delay = state["options"]
        self._configure(state["layout"], batch_rows, in_flight, restarts, folder, delay)
        self._shards = tuple(state["shards"])
        self._tokens = list(state["tokens"])
        self._seen_inserted = list(state["seen_inserted"])
        self._beta = state["beta"]
        self._coordinator = state["coordinator"]
        # A copy's counts come from a stream of its own, not a replay of the original's.
        self._rng = np.random.default_rng()

    # -- plain facts ---------------------------------------------------------------------------

    @property
    def shards(self) -> tuple[Any, ...]:
        """The shard actors' handles, in shard order."""
        return self._shards

    @property
    def num_shards(self) -> int:
        """Number of shards."""
        return self._layout.num_shards

    @property
    def buffer_num(self) -> int:
        """Number of lanes (environments) over all shards."""
        return self._layout.buffer_num

    @property
    def maxsize(self) -> int:
        """Slots over all shards: ``buffer_num * ceil(total_size / buffer_num)``."""
        return int(self._offsets[-1])

    @property
    def prioritized(self) -> bool:
        """Whether sampling is by priority."""
        return self._layout.prioritized

    @property
    def offsets(self) -> np.ndarray:
        """Start of each shard's slots in the global indices (and the total at the end)."""
        return self._offsets.copy()

    @property
    def lane_start(self) -> np.ndarray:
        """First lane of each shard (and ``buffer_num`` at the end)."""
        return self._lane_start.copy()

    def shard_of_lane(self, buffer_ids: Any) -> np.ndarray:
        """The shard that owns each lane of ``buffer_ids``."""
        return self._shard_of_lane[self._lane_ids(buffer_ids, None)]

    @property
    def beta(self) -> float | None:
        """The importance-sampling exponent the learner's weights use."""
        return self._beta

    def set_beta(self, beta: float) -> None:
        """Set the importance-sampling exponent of the weights ``sample`` computes."""
        if not self._layout.prioritized:
            raise TypeError("a uniform DistributedReplayBuffer has no beta (prioritized=False)")
        self._beta = check_beta(beta)

    @_locked
    def __len__(self) -> int:
        return sum(s["transitions"] for s in self._statuses())

    def __repr__(self) -> str:
        kind = "prioritized" if self._layout.prioritized else "uniform"
        return (
            f"DistributedReplayBuffer(maxsize={self.maxsize}, buffer_num={self.buffer_num}, "
            f"num_shards={self.num_shards}, {kind})"
        )

    # -- results of remote calls ---------------------------------------------------------------

    def _result(self, k: int, ref: Any) -> Any:
        """``ray.get(ref)`` of a call to shard ``k``; errors say which shard."""
        import ray
        from ray.exceptions import ActorUnavailableError, RayActorError, RayTaskError

        try:
            return ray.get(ref)
        except RayTaskError as exc:
            cause = getattr(exc, "cause", None)
            if isinstance(cause, Exception):
                raise cause from None
            raise
        except ActorUnavailableError:
            raise _Restarting(k, "Ray is restarting its actor") from None
        except RayActorError as exc:
            restarts = (
                "Ray does not restart it (max_restarts=0)"
                if self._max_restarts == 0
                else f"its restarts (max_restarts={self._max_restarts}) are used up"
            )
            raise ShardUnavailableError(
                k,
                f"its actor died and {restarts}; the transitions it held are lost unless "
                f"restored from a checkpoint (the other shards keep theirs). Ray said: "
                f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}",
            ) from None

    def _ask(self, calls: Sequence[tuple[int, str, tuple[Any, ...]]]) -> list[Any]:
        """Results of calls ``(shard, method, args)``, made at once; errors name the shard.

        A call that finds its shard being restarted by Ray is made again once
        the shard is back (for up to a minute): every method asked this way
        only reads, or writes what it would write again.
        """
        import ray

        refs = [getattr(self._shards[k], name).remote(*args) for k, name, args in calls]
        try:
            return list(ray.get(refs))  # the usual case: every call answered
        except Exception:
            pass
        out = []
        for (k, name, args), ref in zip(calls, refs, strict=True):
            deadline, pause = time.monotonic() + _RESTART_TIMEOUT, 0.02
            while True:
                try:
                    out.append(self._result(k, ref))
                    break
                except _Restarting:
                    if time.monotonic() > deadline:
                        raise ShardUnavailableError(
                            k, f"Ray did not bring its actor back within {_RESTART_TIMEOUT:g} s"
                        ) from None
                    time.sleep(pause)
                    pause = min(2 * pause, 1.0)
                    ref = getattr(self._shards[k], name).remote(*args)
        return out

    def _statuses(self) -> list[dict[str, Any]]:
        """Every shard's status after this handle's buffered adds; restarts are reported."""
        self._send_all()
        # Priority updates ride on the status call: the masses then include them.
        updates, self._updates = self._updates, [[] for _ in self._updates]
        statuses = self._ask([(k, "status", (updates[k],)) for k in range(self.num_shards)])
        for k, status in enumerate(statuses):
            if status["token"] != self._tokens[k]:
                self._restarted(k)
            self._seen_inserted[k] = status["inserted"]
        return statuses

    def _restarted(self, k: int) -> None:
        """Shard ``k`` is a new incarnation: record and warn what it holds and what was lost."""
        report = self._ask([(k, "report", ())])[0]
        before = self._seen_inserted[k]
        kept = report["inserted_at_checkpoint"]
        if report["checkpoint"] is not None:
            source = (
                f"from checkpoint {report['checkpoint']} in {self._checkpoint_dir!r}, "
                f"taken after {kept} inserts"
            )
        else:
            source = "empty (" + (report["problem"] or "no checkpoint_dir to restart from") + ")"
        lost = max(0, before - kept)
        entry = dict(report, inserted_seen_before=before, lost_at_least=lost)
        self.fault_reports.append(entry)
        self._tokens[k] = report["token"]
        warnings.warn(
            ShardRestartedWarning(
                f"shard {k} died and Ray restarted it {source}; it holds "
                f"{report['transitions']} transitions now. At least {lost} inserted "
                f"transitions were lost (it had counted {before} inserts when last seen); "
                "the other shards lost nothing"
            ),
            stacklevel=3,
        )

    def _reap(self, wait_for: int = 0) -> None:
        """Collect answered calls (raising their errors); first wait until ``wait_for`` have."""
        if not self._in_flight:
            return
        import ray

        refs = [entry[2] for entry in self._in_flight]
        if wait_for:
            ready, _ = ray.wait(refs, num_returns=min(wait_for, len(refs)))
        else:
            ready, _ = ray.wait(refs, num_returns=len(refs), timeout=0)
        done = {id(r) for r in ready}
        keep: list[tuple[str, int, Any, int]] = []
        answered: list[tuple[str, int, Any, int]] = []
        for entry in self._in_flight:
            (answered if id(entry[2]) in done else keep).append(entry)
        self._in_flight = keep
        for kind, k, ref, rows in answered:
            try:
                self._result(k, ref)
            except _Restarting:  # the shard died with the call in it; Ray restarts the shard
                what = f"{rows} rows sent" if kind == "add" else "priority updates sent"
                self.lost_rows += rows
                warnings.warn(
                    ShardRestartedWarning(
                        f"{what} to shard {k} were lost: the shard died before applying "
                        "them (Ray restarts it)"
                    ),
                    stacklevel=4,
                )

    def _submit(self, kind: str, k: int, ref: Any, rows: int) -> None:
        self._in_flight.append((kind, k, ref, rows))

    def _make_room(self) -> None:
        """Back-pressure: wait until fewer than ``max_adds_in_flight`` calls are unanswered."""
        excess = len(self._in_flight) - self._max_in_flight + 1
        if excess > 0:
            self._reap(wait_for=excess)
        else:
            self._reap()

    # -- adding --------------------------------------------------------------------------------

    def _lane_ids(self, buffer_ids: Any, rows: int | None) -> np.ndarray:
        n = self._layout.buffer_num
        if buffer_ids is None:
            ids = np.arange(n, dtype=np.int64)
        else:
            ids = np.asarray(buffer_ids)
            if ids.ndim == 0:
                ids = ids.reshape(1)
            if ids.ndim != 1 or (ids.size and ids.dtype.kind not in "iu"):
                raise TypeError(f"buffer_ids must be a 1-d sequence of ints, got {buffer_ids!r}")
            ids = ids.astype(np.int64)
            if ids.size and (ids.min() < 0 or ids.max() >= n):
                bad = int(ids[(ids < 0) | (ids >= n)][0])
                raise IndexError(f"buffer id {bad} out of range [0, {n})")
            if np.unique(ids).size != ids.size:
                raise ValueError(f"buffer_ids must not repeat a lane, got {ids.tolist()}")
        if rows is not None and rows != ids.size:
            raise IndexError(f"the batch has {rows} rows for {ids.size} buffer ids")
        return ids

    @_locked
    def add(
        self, batch: Batch | Mapping[str, Any], buffer_ids: Any = None, *, timeout: Any = None
    ) -> None:
        """Add one transition per lane of ``buffer_ids`` (default: every lane in order).

        ``batch`` holds one row per id, with the keys a vector buffer takes.
        The rows go to the shards owning their lanes, buffered until
        ``add_batch_rows`` are waiting for a shard and then sent without
        waiting for the answer (unlike a one-machine buffer, ``add`` returns
        nothing). The ids and row count are checked here; a shard that
        refuses the data raises at a later ``add``, ``flush`` or ``sample``
        of this handle, with the shard named (a refused add stores nothing;
        the adds sent with it before it are stored). With a rate limiter,
        buffered rows wait for admission before they are sent (``timeout``
        seconds at most, then ``TimeoutError``, the rows still buffered).
        """
        limit = timeout_seconds(timeout)
        if isinstance(batch, Batch):
            data = batch
        elif isinstance(batch, Mapping):
            data = Batch(batch)
        else:
            raise TypeError(f"add() takes a Batch or a dict, got {type(batch).__name__}")
        try:
            rows = len(data)
        except TypeError:
            raise ValueError("add() needs a batch with one row per buffer id") from None
        ids = self._lane_ids(buffer_ids, rows)
        if ids.size == 0:
            return
        owners = self._shard_of_lane[ids]
        first = int(owners[0])
        if (owners == first).all():  # the usual case: a writer's lanes on one shard
            self._queue(first, data, ids - self._lane_start[first], limit)
            return
        for k in np.unique(owners):
            take = np.flatnonzero(owners == k)
            self._queue(int(k), data[take], ids[take] - self._lane_start[k], limit)

    def _queue(self, k: int, part: Batch, local: np.ndarray, timeout: float | None) -> None:
        first = not self._pending[k]
        if first:
            self._since[k] = time.monotonic()
        self._pending[k].append((part, local))
        self._pending_rows[k] += local.size
        if self._pending_rows[k] >= self._add_batch_rows:
            self._send(k, timeout)
        elif first and self._max_add_delay is not None:
            if self._linger is None or not self._linger.alive:
                self._linger = Linger(self, self._max_add_delay)
            self._linger.poke()

    def _send_overdue(self, delay: float) -> float | None:
        """From the timer: send every shard's rows whose oldest has waited ``delay``; when
        the next ones fall due (None: nothing is buffered)."""
        with self._mutex:
            if self._closed:
                return None
            now, due = time.monotonic(), None
            for k, since in enumerate(self._since):
                if since is not None and now - since >= delay:
                    try:  # a limiter's admission is asked for, not waited for
                        self._send(k, 0.0 if self._coordinator is not None else None)
                    except TimeoutError:
                        self._since[k] = now  # not admitted yet: asked again after a delay
                    except Exception as exc:  # raised by this handle's next call
                        self._since[k] = now if self._pending[k] else None
                        if self._deferred is None:
                            self._deferred = exc
                since = self._since[k]
                if since is not None:
                    due = since + delay if due is None else min(due, since + delay)
            return due

    def _send(self, k: int, timeout: float | None = None) -> None:
        chunks, rows = self._pending[k], self._pending_rows[k]
        if not chunks:
            return
        if self._coordinator is not None:  # admitted first: a refusal leaves them buffered
            lanes = np.concatenate([ids for _, ids in chunks]) + self._lane_start[k]
            per_lane = np.bincount(lanes, minlength=self._layout.buffer_num)
            self._limited(self._coordinator.insert.remote(per_lane, timeout))
        self._send_updates(k)  # held updates came first: keep this handle's order
        self._make_room()
        self._pending[k], self._pending_rows[k], self._since[k] = [], 0, None
        self._submit("add", k, self._shards[k].add_many.remote(chunks), rows)

    def _send_all(self, timeout: float | None = None) -> None:
        for k in range(self._layout.num_shards):
            self._send(k, timeout)

    @_locked
    def flush(self, timeout: float | None = None) -> None:
        """Send this handle's buffered adds and wait until every call it made is answered.

        Raises the first error a shard gave (naming it). A writer calls it
        before it finishes, so that nothing it added is left buffered. With a
        rate limiter, ``timeout`` bounds each wait for admission
        (``TimeoutError``; the rows not admitted stay buffered).
        """
        self._send_all(timeout_seconds(timeout))
        for k in range(self.num_shards):
            self._send_updates(k)
        self._reap(wait_for=len(self._in_flight))

    # -- sampling ------------------------------------------------------------------------------

    @_locked
    def sample(self, batch_size: int | None, *, timeout: Any = None) -> tuple[Batch, np.ndarray]:
        """``(batch, indices)`` drawn as one buffer of all shards' transitions would draw them.

        ``batch_size > 0`` rows with replacement: per-shard counts from the
        multinomial of the shards' masses (transitions, or total priority),
        then each shard's own draw, rows shuffled together. ``0``: every
        transition (shard by shard, in each shard's insertion order);
        ``None``: every transition in random order. Prioritized buffers add
        ``batch.weight``, the importance weights of one buffer (the minimum
        over the batch with ``weight_norm``, else over every shard).
        ``indices`` are global and remember the generations of their slots,
        so ``update_weight(indices, td)`` skips slots rewritten since. With a
        rate limiter, a sample of ``batch_size > 0`` rows waits until the
        limiter (counting over all shards) allows it (``timeout`` seconds at
        most, then ``TimeoutError`` with nothing drawn); ``0`` and ``None``
        are not limited.
        """
        return self._sample("sample", batch_size, {}, timeout)

    @_locked
    def sample_nstep(
        self, batch_size: int | None, n_step: int, gamma: float, *, timeout: Any = None
    ) -> tuple[Batch, np.ndarray]:
        """``(batch, indices)`` of :meth:`~replaybuf.ReplayBuffer.sample_nstep`, over all shards.

        Windows never cross lanes, so each shard computes its rows' returns;
        slots are drawn as by :meth:`sample`.
        """
        args = {"n_step": n_step, "gamma": gamma}
        return self._sample("sample_nstep", batch_size, args, timeout)

    @_locked
    def sample_sequences(
        self,
        batch_size: int,
        length: int,
        burn_in: int = 0,
        pad: bool = True,
        *,
        timeout: Any = None,
    ) -> tuple[Batch, np.ndarray]:
        """``(seq, starts)`` of :meth:`~replaybuf.ReplayBuffer.sample_sequences`, over all shards.

        With ``pad=True`` starts are drawn as by :meth:`sample`, exactly.
        With ``pad=False`` the per-shard counts still follow the shards'
        masses over all their transitions, not over the valid starts only, so
        shards with many short episodes are slightly over-represented.
        """
        args = {"length": length, "burn_in": burn_in, "pad": pad}
        return self._sample("sample_sequences", batch_size, args, timeout)

    def prefetch(
        self,
        batch_size: int,
        depth: int = 2,
        *,
        method: str = "sample",
        batches_per_call: int = 1,
        **kwargs: Any,
    ) -> Prefetcher:
        """An iterator of ``(batch, indices)`` with ``depth`` batches' requests in flight.

        As :meth:`ComposedReplayBuffer.prefetch
        <replaybuf.ComposedReplayBuffer.prefetch>` (``method`` one of
        ``"sample"``, ``"sample_nstep"``, ``"sample_sequences"``, with their
        keyword arguments and ``timeout=``), for shards: each batch is one
        asynchronous call to every shard, which takes the priority updates held
        for it, draws its count of rows and sends its status back with them,
        and ``depth`` batches are in flight while the learner trains (a plain
        ``sample`` makes two round trips to every shard, one after the other).
        The per-shard counts come from the multinomial of the shards' masses as
        they reported them with batch ``j - depth - 1`` at the oldest, for batch
        ``j``: they miss at most the adds and priority updates of the last
        ``depth + 1`` batches' time. A priority update made after receiving
        batch ``k`` reaches the shards with batch ``k + depth + 1`` (the rows
        within each shard follow it from there) and the shards' shares from
        batch ``k + 2 * depth + 2`` on at the latest. Without adds or updates
        the batches are the plain calls' (the same seed gives the same draws).
        A rate limiter admits each batch when it is drawn (one call to its
        coordinator); ``next()`` waits for it at most ``timeout``. The
        iterator's worker thread waits for the shards' answers and assembles
        the batches; ``close()`` (or the ``with`` block) stops it, and must
        come before :meth:`close`.

        ``batches_per_call=G`` draws ``G`` batches at once, in one call per
        shard, for learners whose per-call cost (about 0.5 ms per shard here)
        bounds them: the draws are still the plain calls' (without adds or
        updates), the limiter admits the ``G`` batches together, and the bounds
        above become ``k + depth + G`` (rows within each shard) and
        ``k + 2 * (depth + G)`` (the shards' shares).

        Examples
        --------
        >>> import ray
        >>> from replaybuf import Batch
        >>> from replaybuf.ray import DistributedReplayBuffer
        >>> _ = ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
        >>> buf = DistributedReplayBuffer(64, buffer_num=4, num_shards=2, prioritized=True,
        ...                               alpha=0.6, beta=0.4)
        >>> for t in range(3):
        ...     buf.add(Batch(obs=[t] * 4, act=[0] * 4, rew=[1.0] * 4,
        ...                   terminated=[False] * 4, truncated=[False] * 4))
        >>> with buf.prefetch(8, depth=4) as batches:
        ...     for _ in range(3):
        ...         batch, indices = next(batches)
        ...         buf.update_weight(indices, np.ones(8))
        >>> batch.weight.shape
        (8,)
        >>> buf.close()
        >>> ray.shutdown()
        """
        from replaybuf.buffer.plans import check_request
        from replaybuf.buffer.prefetch import Prefetcher, check_depth
        from replaybuf.ray._prefetch import RayPlan

        size, method, args, timeout = check_request(batch_size, method, kwargs)
        depth = check_depth(depth)
        per_call = positive_int(batches_per_call, "batches_per_call")
        if self._closed:
            raise RuntimeError("this DistributedReplayBuffer handle is closed")
        plan = RayPlan(self, size, method, args, timeout, per_call)
        return Prefetcher(plan, depth, "prefetch-ray")

    def _raise_deferred(self) -> None:
        """Raise (once) an error the handle's timer thread met since the last call."""
        if self._deferred is not None:
            exc, self._deferred = self._deferred, None
            raise exc

    def _counts(self, batch_size: Any, masses: np.ndarray) -> np.ndarray | None:
        """Rows per shard: multinomial over the masses; None for "every transition"."""
        if batch_size is None:
            return None
        if isinstance(batch_size, bool) or not isinstance(batch_size, int | np.integer):
            raise TypeError(f"batch_size must be an int or None, got {type(batch_size).__name__}")
        if batch_size <= 0:
            return None if batch_size == 0 else np.zeros(len(masses), dtype=np.int64)
        total = float(masses.sum())
        counts = np.zeros(len(masses), dtype=np.int64)
        if not total > 0:
            counts[0] = batch_size  # nothing to sample: shard 0 answers as an empty buffer
            return counts
        if len(masses) == 1:
            counts[0] = batch_size
            return counts
        return self._rng.multinomial(int(batch_size), masses / total).astype(np.int64)

    def _sample(
        self, method: str, batch_size: Any, kwargs: dict[str, Any], timeout: Any
    ) -> tuple[Batch, np.ndarray]:
        limit = timeout_seconds(timeout)
        self._reap()
        if self._coordinator is not None and isinstance(batch_size, int | np.integer):
            if batch_size > 0 and not isinstance(batch_size, bool):
                self._send_all()  # this handle's own rows count before it waits for them
                self._limited(self._coordinator.sample.remote(int(batch_size), limit))
        statuses = self._statuses()
        masses = np.array([s["mass"] for s in statuses], dtype=np.float64)
        counts = self._counts(batch_size, masses)
        per: dict[int, int | None]
        if counts is None:  # every transition (0: in insertion order, None: shuffled)
            asked = [k for k in range(len(statuses)) if statuses[k]["transitions"]] or [0]
            per = dict.fromkeys(asked, batch_size)
        else:
            # No count at all: batch_size < 0, which shard 0 answers with no rows.
            per = {k: int(c) for k, c in enumerate(counts) if c} or {0: int(batch_size)}
        answers = self._ask([(k, "sample", (method, c, kwargs)) for k, c in per.items()])
        return self._assemble(list(per), answers, statuses, batch_size != 0, None)

    def _assemble(
        self,
        shards: list[int],
        answers: Sequence[tuple[Any, np.ndarray, np.ndarray, np.ndarray | None]],
        statuses: list[dict[str, Any]],
        mix: bool,
        order: np.ndarray | None,
    ) -> tuple[Batch, np.ndarray]:
        """One batch of the shards' answers ``(batch, slots, generations, priorities)``:
        global indices, rows shuffled together (``mix``; by ``order`` when it was drawn
        already, as a prefetcher draws it), importance weights over all shards."""
        parts, slots, generations = [], [], []
        priorities: list[np.ndarray] = []
        for k, (part, local, gen, prio) in zip(shards, answers, strict=True):
            parts.append(part)
            slots.append(local + self._offsets[k])
            generations.append(gen)
            if prio is not None:
                priorities.append(prio)
        batch = parts[0] if len(parts) == 1 else Batch.cat(parts)
        flat = np.concatenate(slots) if slots else np.zeros(0, dtype=np.int64)
        gens = np.concatenate(generations) if generations else np.zeros(0, dtype=np.int64)
        if order is not None and order.size == flat.size:
            pass  # drawn with the counts
        elif len(parts) > 1 and mix and order is None:
            order = self._rng.permutation(flat.size)  # shards' rows mixed, as one buffer's are
        else:
            # A copy: Ray hands out read-only arrays. (A prefetched batch whose shard
            # gave fewer rows than asked, e.g. one restarted empty, keeps them in order.)
            order = np.arange(flat.size)
        batch, flat, gens = batch[order], flat[order], gens[order]
        if self._layout.prioritized:
            prio = (np.concatenate(priorities) if priorities else np.zeros(0))[order]
            batch.__dict__["weight"] = self._weights(prio, statuses)
        indices, stamp = stamped(flat.size, -1)  # clock -1: always compare generations
        indices[:] = flat
        stamp[:] = gens
        return batch, indices

    def _weights(self, prio: np.ndarray, statuses: list[dict[str, Any]]) -> np.ndarray:
        """Importance weights ``(p / m) ** -beta`` as one prioritized buffer computes them.

        ``m`` is the smallest priority of the batch with ``weight_norm``
        (weights normalised to a maximum of 1), else the smallest of every
        shard's stored transitions.
        """
        if self._layout.weight_norm:
            lowest = float(prio.min()) if prio.size else 0.0
        else:
            mins = [s["min"] for s in statuses if s["mass"] > 0]
            lowest = min(mins) if mins else 0.0
        if not (math.isfinite(lowest) and lowest > 0):
            return np.ones(prio.shape)
        beta = self._beta
        assert beta is not None
        return (prio / lowest) ** -beta

    # -- priorities ----------------------------------------------------------------------------

    @_locked
    def update_weight(self, index: Any, new_weight: Any, eta: float = 0.9) -> None:
        """Send new priorities to the shards that own ``index``; stale slots are skipped there.

        ``new_weight`` has one TD error per index (or one row per sequence
        start, as for the one-machine buffers). With the very indices a
        ``sample*`` call returned, a slot rewritten since it was sampled is
        ignored by its shard. Indices, shapes and finiteness are checked here
        before anything is sent; the calls are asynchronous (a shard's refusal
        raises at a later call of this handle).
        """
        if not self._layout.prioritized:
            raise TypeError("a uniform DistributedReplayBuffer has no priorities to update")
        idx = np.asarray(index)
        if idx.size and idx.dtype.kind not in "iu":
            raise TypeError(f"index must hold integers, got dtype {idx.dtype}")
        idx = idx.astype(np.int64).reshape(-1)
        torch = sys.modules.get("torch")
        if torch is not None and isinstance(new_weight, torch.Tensor):
            new_weight = tensor_to_numpy(new_weight, "new_weight")
        errors = np.asarray(new_weight)
        if errors.dtype.kind not in "biuf":
            raise TypeError(f"new_weight must hold real numbers, got dtype {errors.dtype}")
        if errors.ndim not in (1, 2) or errors.shape[0] != idx.size:
            raise ValueError(f"got new_weight of shape {errors.shape} for {idx.size} indices")
        if not np.isfinite(errors).all():
            raise ValueError("new_weight holds a NaN or infinite value")
        if idx.size and (idx.min() < 0 or idx.max() >= self.maxsize):
            raise IndexError(f"indices out of range [0, {self.maxsize})")
        holder = stamp_of(index)
        known = holder.generation if holder is not None else None
        owner = np.searchsorted(self._offsets, idx, side="right") - 1
        self._send_all()  # this handle's adds first: its calls reach each shard in order
        for k in np.unique(owner):
            rows = np.flatnonzero(owner == k)
            local = idx[rows] - self._offsets[k]
            generation = None if known is None else known[rows]
            self._updates[k].append((local, errors[rows], generation, eta))
            if len(self._updates[k]) >= _MAX_HELD_UPDATES:
                self._send_updates(int(k))

    def _send_updates(self, k: int) -> None:
        """Send shard ``k`` the priority updates held for it (else the next status takes them)."""
        if self._updates[k]:
            items, self._updates[k] = self._updates[k], []
            self._make_room()
            self._submit("update", k, self._shards[k].update_many.remote(items), 0)

    @_locked
    def stats(self) -> list[dict[str, Any]]:
        """Each shard's counters (transitions, inserts, stale updates), after :meth:`flush`."""
        self.flush()
        return self._ask([(k, "stats", ()) for k in range(self.num_shards)])

    @property
    def stale_updates(self) -> int:
        """Priority updates the shards skipped because their slot was rewritten since."""
        return sum(s["stale_updates"] for s in self.stats())

    @_locked
    def get(self, index: Any) -> Batch:
        """The transitions at global ``index`` (in its order), read from their shards."""
        idx = np.asarray(index, dtype=np.int64).reshape(-1)
        if idx.size and (idx.min() < 0 or idx.max() >= self.maxsize):
            raise IndexError(f"indices out of range [0, {self.maxsize})")
        self.flush()
        owner = np.searchsorted(self._offsets, idx, side="right") - 1
        shards = np.unique(owner)
        rows = [np.flatnonzero(owner == k) for k in shards]
        parts = self._ask(
            [
                (int(k), "get", (idx[r] - self._offsets[k],))
                for k, r in zip(shards, rows, strict=True)
            ]
        )
        batch = parts[0] if len(parts) == 1 else Batch.cat(parts)
        where = np.concatenate(rows) if rows else np.zeros(0, dtype=np.int64)
        return batch[np.argsort(where, kind="stable")] if len(parts) > 1 else batch

    # -- checkpoints ---------------------------------------------------------------------------

    @_locked
    def save(self, path: str | os.PathLike[str] | None = None) -> None:
        """Write a checkpoint: every shard's file plus a manifest, atomic as a whole.

        ``path`` is a folder (default: ``checkpoint_dir``); on a cluster it
        must be one every shard's machine sees (a shared file system). Each
        shard saves its own state as it is when its call runs (adds from other
        writers may go on meanwhile). The manifest is replaced only after every
        shard file is written, and the files of earlier checkpoints are removed
        only after that, so a crash leaves the previous checkpoint or the new
        one, never a manifest naming a missing or older file.
        """
        folder = self._checkpoint_dir if path is None else os.fspath(path)
        if folder is None:
            raise ValueError("save() needs a folder (or checkpoint_dir when the buffer was made)")
        folder = os.path.abspath(folder)
        os.makedirs(folder, exist_ok=True)
        self.flush()
        checkpoint = _manifest.new_checkpoint_id()
        names = [_manifest.shard_file(k, checkpoint) for k in range(self.num_shards)]
        entries = self._ask([(k, "save", (os.path.join(folder, n),)) for k, n in enumerate(names)])
        manifest = {
            "checkpoint": checkpoint,
            "layout": self._layout.to_json(),
            "shards": [dict(entry, file=name) for name, entry in zip(names, entries, strict=True)],
            "learner": {"beta": self._beta, "rng": self._rng.bit_generator.state},
        }
        _manifest.write(folder, manifest)
        _manifest.remove_unnamed(folder, manifest)

    @classmethod
    def restore(
        cls,
        path: str | os.PathLike[str],
        *,
        max_restarts: int = 0,
        add_batch_rows: int = 64,
        max_adds_in_flight: int = 8,
        max_add_delay: float | None = 0.05,
        shard_options: Mapping[str, Any] | Sequence[Mapping[str, Any]] | None = None,
        rate_limiter: RateLimiter | None = None,
    ) -> DistributedReplayBuffer:
        """A buffer with new shard actors holding the checkpoint saved in folder ``path``.

        The manifest and the presence and size of every shard file are
        checked before any actor starts (:class:`~replaybuf.BufferFileError`
        naming the problem). ``path`` becomes the buffer's ``checkpoint_dir``:
        restarted shards load from it and :meth:`save` writes there by default.
        Checkpoints hold no rate limiter: ``rate_limiter`` binds a new one, the
        restored transitions counting towards its minimum size.
        """
        folder = os.path.abspath(os.fspath(path))
        manifest = _manifest.read(folder)
        raw = manifest["layout"]
        try:
            layout = _layout(
                raw["total_size"],
                raw["buffer_num"],
                raw["num_shards"],
                raw["prioritized"],
                raw["alpha"],
                raw["beta"],
                raw["buffer_kwargs"],
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise BufferFileError(f"{folder}: the manifest's layout is not valid: {exc}") from None
        if len(manifest["shards"]) != layout.num_shards:
            raise BufferFileError(
                f"{folder}: the manifest names {len(manifest['shards'])} shard files "
                f"for {layout.num_shards} shards"
            )
        buf = cls.__new__(cls)
        buf._start(
            layout,
            folder,
            max_restarts,
            add_batch_rows,
            max_adds_in_flight,
            shard_options,
            rate_limiter,
            True,
            max_add_delay=max_add_delay,
        )
        learner = manifest["learner"]
        if learner.get("beta") is not None:
            buf._beta = check_beta(learner["beta"])
        try:
            buf._rng.bit_generator.state = learner["rng"]
        except (KeyError, TypeError, ValueError):
            buf.close()
            raise BufferFileError(
                f"{folder}: the manifest's learner 'rng' state is not valid"
            ) from None
        return buf

    def close(self) -> None:
        """Flush this handle, then end the shard actors (their data is gone; save first)."""
        import ray

        with self._mutex:
            linger, self._linger = self._linger, None
            if linger is not None:
                linger.stop(wait=0.0)  # it may be waiting for this lock
            deferred, self._deferred = self._deferred, None
            self._closed = True
        if linger is not None:
            linger.stop()
        try:
            if deferred is not None:
                raise deferred
            self.flush()
        finally:
            for shard in self._shards:
                ray.kill(shard, no_restart=True)
            if self._coordinator is not None:
                ray.kill(self._coordinator, no_restart=True)
