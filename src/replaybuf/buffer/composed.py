"""``ComposedReplayBuffer``: a buffer built from parts you choose; every face is one of these.

A buffer is a :class:`~replaybuf.buffer.config.BufferConfig` made real:

- one backing (:mod:`replaybuf.core.backing`) that allocates every array;
- a :class:`~replaybuf.core.lanes.LaneState` (one or more circular lanes)
  over one :class:`~replaybuf.core.storage.ColumnStorage` of columns;
- the sampling generators (:class:`~replaybuf.core.generators.Streams`);
- a sampler built from the configured spec (wrapped in the complete-stack
  filter for ``sample_avail``), and the configured transforms;
- a writer (:mod:`replaybuf.buffer.writing`): the one add path.

The spec's classes (:mod:`replaybuf.buffer.presets`) only choose these
parts in their constructors.

Invariants (besides those of the lanes and the storage):

- the storage has ``maxsize`` rows; a slot holds a transition iff its lane
  says it is stored; ``done[s] == terminated[s] | truncated[s]`` for every
  stored slot ``s``.
- every public mutating method validates its whole input first; if it
  raises, the buffer is exactly as before.

Concurrency contract: every public method (and every method a sampler or
transform adds, such as ``update_weight``) holds the buffer's re-entrant
lock for its whole duration, so calls from several threads are serialised:
no row is lost or torn, no tree is seen half-updated, and a sample sees the
buffer as it was between two writes. Column attributes (``buf.obs``) and
``buf.weight`` are the live arrays and tree: reading them while another
thread writes is not synchronised. Lane views share their owner's lock.
A memory-mapped or shared buffer's lock also holds across processes; an add
that takes the compiled commit holds the thread part of it in Python and the
process part inside the commit (the same lock, for less time).
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager, nullcontext
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

import numpy as np

from replaybuf.batch import Batch
from replaybuf.buffer import columnops, filebacked, indexing, reading, restack, whole
from replaybuf.buffer.config import BufferConfig, capacity, positive_int
from replaybuf.buffer.writing import AddResult, EpisodeCacheWriter, LaneWriter
from replaybuf.core.backing import Backing, make_backing
from replaybuf.core.compressed import parse_compress
from replaybuf.core.dirfiles import remove_own_files
from replaybuf.core.filebacking import FileBacking
from replaybuf.core.generators import Streams
from replaybuf.core.lanes import LaneState
from replaybuf.core.lazy import kernels
from replaybuf.core.storage import ColumnStorage
from replaybuf.limiter import RateLimiter, timeout_seconds
from replaybuf.sampling import (
    Sampler,
    SamplerContext,
    SamplerSpec,
    StackAvailable,
    Transform,
    TransformSpec,
    Uniform,
)

if TYPE_CHECKING:
    from replaybuf.buffer.prefetch import Prefetcher

__all__ = ["ComposedReplayBuffer", "LaneView"]

IndexLike = int | slice | np.ndarray | Sequence[int]
_B = TypeVar("_B", bound="ComposedReplayBuffer")
_R = TypeVar("_R")
# Set on the instance; __getattr__ must never look these up as columns.
_OWN = frozenset({"config", "sampler", "maxsize", "stack_num"})


class ComposedReplayBuffer:
    """A replay buffer composed of lanes, a storage, a sampler and transforms.

    Parameters
    ----------
    capacities:
        Capacity of each lane (an int: one lane of that capacity).
    sampler:
        A sampler spec: :class:`~replaybuf.sampling.Uniform` (default) or
        :class:`~replaybuf.sampling.Prioritized`.
    transforms:
        Transform specs applied to sampled batches (:class:`~replaybuf.sampling.Hindsight`).
    stack_num:
        Frames stacked in sampled ``obs``/``obs_next``, as for :class:`~replaybuf.ReplayBuffer`.
    ignore_obs_next:
        Do not store ``obs_next``; rebuild it from the next transition's ``obs``.
    save_only_last_obs:
        Observations arrive already stacked; store only their last frame.
    sample_avail:
        With ``stack_num > 1``, sample only transitions with a complete stack.
    random_seed:
        Seed of the sampling generators.
    rows_per_lane:
        ``add`` takes one row per lane; default: when there are several lanes.
    cached:
        Lane 0 is the main lane, the others cache episodes until they end.
    storage:
        Where the arrays live (``"ram"``).
    rate_limiter:
        A :class:`~replaybuf.SampleToInsertRatio` or :class:`~replaybuf.MinSize`:
        sampling and adding then wait as it says (:mod:`replaybuf.limiter`).
    compress:
        Columns kept compressed (needs the ``compress`` extra, python-lz4):
        ``"lz4"`` for every image-like column (uint8, at least two dimensions
        per row), or a mapping of key paths to codecs (``{"obs": "lz4"}``).
        Sampling returns exactly the rows an uncompressed buffer returns.

    Examples
    --------
    >>> from replaybuf.sampling import Prioritized
    >>> buf = ComposedReplayBuffer([50, 50], sampler=Prioritized(alpha=0.6, beta=0.4))
    >>> _ = buf.add(Batch(obs=np.zeros((2, 3)), act=[0, 1], rew=[1.0, 0.0],
    ...                   terminated=[False, True], truncated=[False, False]))
    >>> batch, indices = buf.sample(4)
    >>> batch.weight.shape, buf.subbuffer_edges.tolist()
    ((4,), [0, 50, 100])
    """

    # Keys that are stored data: assigning them as attributes is refused.
    _reserved_keys: ClassVar[tuple[str, ...]] = reading.RESERVED_KEYS
    _required_keys_for_add: ClassVar[set[str]] = {
        "obs",
        "act",
        "rew",
        "terminated",
        "truncated",
        "done",
    }

    config: BufferConfig
    sampler: Sampler
    maxsize: int

    def __init__(
        self,
        capacities: int | Sequence[int],
        sampler: SamplerSpec | None = None,
        *,
        transforms: Sequence[TransformSpec] = (),
        stack_num: int = 1,
        ignore_obs_next: bool = False,
        save_only_last_obs: bool = False,
        sample_avail: bool = False,
        random_seed: int = 42,
        rows_per_lane: bool | None = None,
        cached: bool = False,
        storage: str = "ram",
        rate_limiter: RateLimiter | None = None,
        path: str | None = None,
        compress: str | Mapping[str, str] | None = None,
    ) -> None:
        lanes: tuple[int, ...] = (
            (capacity(capacities, "capacities"),)
            if isinstance(capacities, int | np.integer)
            else tuple(capacities)
        )
        if rows_per_lane is None:
            rows_per_lane = len(lanes) > 1
        self._build(
            BufferConfig(
                capacities=lanes,
                stack_num=stack_num,
                ignore_obs_next=ignore_obs_next,
                save_only_last_obs=save_only_last_obs,
                sample_avail=sample_avail,
                random_seed=random_seed,
                sampler=Uniform() if sampler is None else sampler,
                transforms=tuple(transforms),
                rows_per_lane=rows_per_lane,
                cached=cached,
                storage=storage,
                compress=parse_compress(compress),
            ),
            path=path,
        )
        self._bind_limiter(rate_limiter)

    @classmethod
    def from_config(cls: type[_B], config: BufferConfig) -> _B:
        """An empty buffer of this class built from ``config``."""
        buf = cls.__new__(cls)
        buf._build(config)
        return buf

    def _build(
        self, config: BufferConfig, path: str | None = None, backing: Backing | None = None
    ) -> None:
        """Make every part of the buffer from ``config`` (the only place that does).

        ``path``: the directory of a memory-mapped or shared buffer; ``backing``:
        an existing one to build on (a buffer reopened). Raises MemoryError
        naming the size asked for when the arrays do not fit.
        """
        made = backing is None
        if backing is None:
            try:
                backing = make_backing(config.storage, path)
            except MemoryError as exc:
                raise MemoryError(f"cannot make the buffer's storage: {exc}") from None
        try:
            # A new directory gets its arrays in one manifest change (one fsync, not one
            # per array); a process killed on the way leaves a directory holding no buffer.
            with backing.changes() if made else nullcontext():
                self._make_parts(config, backing)
        except BaseException:
            if isinstance(backing, FileBacking) and backing.get_meta("class") is None:
                backing.abandon()  # a new directory that never held a buffer: not left behind
                remove_own_files(backing.root, folder=backing.kind == "shared")
            raise

    def _make_parts(self, config: BufferConfig, backing: Backing) -> None:
        try:
            lock: Any = threading.RLock()
            if isinstance(backing, FileBacking):
                lock = self.__dict__["_lock"] = filebacked.make_lock(self, backing)
                if backing.attaching:  # other processes may use it: build under the lock
                    lock.acquire()
            lanes = LaneState(np.array(config.capacities, dtype=np.int64), backing)
            storage = ColumnStorage(lanes.total, backing, config.compress, lanes)
            streams = Streams(config.random_seed, 1 if lanes.num == 1 else lanes.num + 1, backing)
            ctx = SamplerContext(
                backing, lanes, storage, streams, config.stack_num, not config.ignore_obs_next, lock
            )
            self._assemble(config, ctx)
            if isinstance(backing, FileBacking):
                filebacked.finish(self, backing, type(self).__name__)
        except MemoryError as exc:
            raise MemoryError(
                f"cannot allocate a buffer of size {config.maxsize} (transitions, in "
                f"{config.lanes} lane(s)): {exc}"
            ) from None

    def _assemble(self, config: BufferConfig, ctx: SamplerContext) -> None:
        sampler = config.sampler.build(ctx)
        if config.sample_avail and config.stack_num > 1:
            sampler = StackAvailable(sampler, ctx)
        transforms = [spec.build(ctx) for spec in config.transforms]
        state = self.__dict__
        state.update(
            config=config,
            sampler=sampler,
            maxsize=ctx.lanes.total,
            _ctx=ctx,
            _lanes=ctx.lanes,
            _storage=ctx.storage,
            _streams=ctx.streams,
            _lock=ctx.lock,
            _transforms=transforms,
            _writer=make_writer(config, ctx, sampler, transforms),
            _api=api_of(sampler, transforms),
            _settable={n: t for t in transforms for n in t.settable},
            _limiter=RateLimiter.reopened(ctx),
            # File-backed buffers' adds through a commit that takes the lock itself.
            _fast_add=None,
            # Lane views made from this buffer, kept in step when stack_num changes.
            _views=weakref.WeakSet(),
        )

    def _bind_limiter(self, limiter: RateLimiter | None) -> None:
        """Make ``limiter`` this buffer's rate limiter (its state moves to the backing)."""
        if limiter is None:
            return
        if not isinstance(limiter, RateLimiter):
            raise TypeError(
                "rate_limiter must be a replaybuf.SampleToInsertRatio or MinSize, got "
                f"{type(limiter).__name__}"
            )
        if self._limiter is not None:
            raise ValueError(
                f"this buffer already has a rate limiter ({self._limiter!r}): change its "
                "settings instead"
            )
        limiter.bind(self._ctx)
        self.__dict__["_limiter"] = limiter

    @property
    def stack_num(self) -> int:
        """Frames per stack of the ``obs``/``obs_next`` that reads and samples give.

        Settable on a buffer in RAM, as in the reference: ``buf.stack_num = 4``
        makes every later read stack 4 frames (``sample_avail`` then draws only
        complete 4-frame stacks), lane views included. The value is checked as
        the constructor checks it (at most the smallest lane capacity; a HER
        buffer keeps 1) and a refused one changes nothing. A memory-mapped or
        shared buffer refuses a change: other handles of its directory read with
        the value it was made with.

        Examples
        --------
        >>> buf = ReplayBuffer(8)
        >>> for i in range(3):
        ...     _ = buf.add(Batch(obs=i, act=0, rew=0.0, terminated=False, truncated=False))
        >>> buf.stack_num = 2
        >>> buf[2].obs.tolist(), buf.options["stack_num"]
        ([1, 2], 2)
        """
        return self.config.stack_num

    @stack_num.setter
    def stack_num(self, value: int) -> None:
        restack.set_stack_num(self, value)

    @property
    def rate_limiter(self) -> RateLimiter | None:
        """The buffer's rate limiter (None: sampling and adding never wait)."""
        return self._limiter

    # -- plain facts --------------------------------------------------------------------------

    def __len__(self) -> int:
        with self._lock:
            return len(self._lanes)

    @property
    def buffer_num(self) -> int:
        """Number of lanes (sub-buffers)."""
        return self._lanes.num

    @property
    def subbuffer_edges(self) -> np.ndarray:
        """Lane boundaries: lane ``j`` owns slots ``[edges[j], edges[j + 1])``."""
        return self._lanes.edges.copy()

    @property
    def last_index(self) -> np.ndarray:
        """Slot of the newest transition of each lane."""
        with self._lock:
            return self._lanes.newest()

    @property
    def options(self) -> dict[str, Any]:
        """The settings, as the reference shows them (a fresh dict)."""
        config = self.config
        options: dict[str, Any] = {
            "stack_num": config.stack_num,
            "ignore_obs_next": config.ignore_obs_next,
            "save_only_last_obs": config.save_only_last_obs,
            "sample_avail": config.sample_avail,
        }
        options.update(self.sampler.options())
        for transform in self._transforms:
            options.update(transform.options())
        return options

    @property
    def nbytes(self) -> int:
        """Bytes held by the stored columns (the buffer's data memory)."""
        return self._storage.nbytes

    def __repr__(self) -> str:
        """A summary: face, length, capacity, lanes, settings, and each stored key's dtype
        and shape (never the slots: ``print(buf[:])`` shows the data)."""
        from replaybuf.buffer import summary

        try:
            with self._lock:
                return summary.summary(self)
        except ValueError:  # a closed memory-mapped or shared buffer
            return f"{type(self).__name__}(closed, path={self.path!r})"

    def __getattr__(self, key: str) -> Any:
        # Only reached when normal lookup fails: the sampler's and transforms' API
        # (update_weight, ...), then stored columns, read as attributes.
        if key.startswith("_") or key in _OWN:
            raise AttributeError(key)
        state = self.__dict__
        owner = state.get("_api", {}).get(key)
        if owner is not None:
            return getattr(owner, key)
        storage = state.get("_storage")
        if storage is not None and key in storage:
            return storage.column(key)
        raise AttributeError(f"{type(self).__name__} has no attribute or stored key '{key}'")

    def __setattr__(self, key: str, value: Any) -> None:
        if key in self._reserved_keys:
            raise AttributeError(f"'{key}' is stored data; write it with add()")
        settable = self.__dict__.get("_settable", {})
        if key in settable:
            with self._lock:
                setattr(settable[key], key, value)
            return
        object.__setattr__(self, key, value)

    # -- adding -------------------------------------------------------------------------------

    def add(
        self,
        batch: Batch | Mapping[str, Any],
        buffer_ids: Any = None,
        *,
        timeout: float | None = None,
    ) -> AddResult:
        """Add one transition, or one per lane with ``buffer_ids``.

        Parameters
        ----------
        batch:
            A Batch or dict with ``obs``, ``act``, ``rew``, ``terminated`` and
            ``truncated`` (``done`` is computed as their OR), optionally
            ``obs_next``, ``info``, ``policy``.
        buffer_ids:
            For a one-transition buffer, None (one transition) or ``[0]`` (a
            batch with a leading dimension of 1). For a many-lane buffer, the
            lane of each row (default: every lane in order).
        timeout:
            With a rate limiter: seconds to wait for it at most (None: as long as
            it takes), then TimeoutError, with nothing added.

        Returns
        -------
        (index, ep_rew, ep_len, ep_start):
            Arrays with one entry per added transition: where it was stored,
            and the return, length and start slot of the episode it ends
            (return and length are 0 while the episode goes on).
        """
        kind = type(batch)
        if kind is dict:
            data: Mapping[str, Any] = batch  # type: ignore[assignment]
        elif kind is Batch:
            data = batch.__dict__
        elif isinstance(batch, Mapping):
            data = batch
        elif isinstance(batch, Batch):
            data = batch.__dict__
        else:
            raise TypeError(f"add() takes a Batch or a dict, got {type(batch).__name__}")
        limiter = self._limiter
        if limiter is None and timeout is None:
            fast = self._fast_add  # file-backed buffers: a commit that locks by itself
            if fast is not None:
                result = fast(data, buffer_ids)
                if result is not None:
                    return result
            with self._lock:
                return self._writer.add(data, buffer_ids)
        return self._limited(limiter, "insert", self._writer.add, (data, buffer_ids), timeout)

    def _add_arranged(
        self, keys: tuple[str, ...], lanes: np.ndarray, args: tuple[Any, ...]
    ) -> np.ndarray:
        """``add`` of the dict ``keys`` and ``args`` stand for, giving the slots written (see
        :meth:`~replaybuf.buffer.writing.LaneWriter.add_arranged`): for adapters that hand
        the same arrays over every step (``replaybuf.sb3``); read the slots before the next
        call, which may reuse their array."""
        if self._limiter is not None or self.config.cached:
            values = iter(args[3:])
            steps = {"terminated": args[0], "truncated": args[1], "rew": args[2]}
            data = {k: steps[k] if k in steps else next(values) for k in keys}
            return self.add(data, lanes)[0]
        with self._lock:
            return self._writer.add_arranged(keys, lanes, args)

    def extend(
        self,
        batch: Batch | Mapping[str, Any],
        buffer_id: int = 0,
        *,
        timeout: float | None = None,
    ) -> AddResult:
        """Add many consecutive transitions of one lane in one call.

        Row ``r`` of every value is the lane's ``r``-th next step, so the
        values have a leading dimension of the number of steps (``obs`` of
        shape ``(n, *obs_shape)``, flags and rewards of shape ``(n,)``).
        Episode ends inside are honoured exactly as ``n`` calls of ``add``
        would honour them, and the result is what those calls return, one
        entry per row. The whole batch is checked first (a refused call
        changes nothing); each column is then copied once. More rows than
        the lane holds keep only the newest, as adding them one by one would.

        Parameters
        ----------
        batch:
            A Batch or dict of stacked steps, with the keys ``add`` takes.
        buffer_id:
            The lane the steps belong to (0 for a one-lane buffer; a cache
            id for a cached buffer).
        timeout:
            With a rate limiter: seconds to wait for it at most (None: as long
            as it takes), then TimeoutError, with nothing added.

        Returns
        -------
        (index, ep_rew, ep_len, ep_start):
            Per row, as ``add`` returns them.

        Examples
        --------
        >>> buf = ReplayBuffer(8)
        >>> steps = Batch(obs=np.arange(5), act=np.zeros(5, int), rew=np.ones(5),
        ...               terminated=[False, False, True, False, False],
        ...               truncated=np.zeros(5, bool))
        >>> idx, ep_rew, ep_len, _ = buf.extend(steps)
        >>> idx.tolist(), ep_rew.tolist(), ep_len.tolist()
        ([0, 1, 2, 3, 4], [0.0, 0.0, 3.0, 0.0, 0.0], [0, 0, 3, 0, 0])
        """
        kind = type(batch)
        if kind is dict or isinstance(batch, Mapping):
            data: Mapping[str, Any] = batch  # type: ignore[assignment]
        elif isinstance(batch, Batch):
            data = batch.__dict__
        else:
            raise TypeError(f"extend() takes a Batch or a dict, got {type(batch).__name__}")
        limiter = self._limiter
        if limiter is None and timeout is None:
            with self._lock:
                return self._writer.extend(data, buffer_id)
        return self._limited(limiter, "insert", self._writer.extend, (data, buffer_id), timeout)

    def _limited(
        self,
        limiter: RateLimiter | None,
        side: str,
        run: Callable[..., _R],
        args: tuple[Any, ...],
        timeout: Any,
    ) -> _R:
        """``run(*args)`` under the lock, once ``limiter`` allows it (``side``: insert or sample).

        The hot paths call this only with a limiter or a timeout (a closure in
        them would cost every call its cells).
        """
        if limiter is None:
            timeout_seconds(timeout)  # checked though unused: a typo should not pass
            with self._lock:
                return run(*args)
        if side == "insert":
            return limiter.admit_insert(run, args, timeout)
        return limiter.admit_sample(run, args, timeout)

    def end_episodes(self, buffer_ids: Any = None) -> np.ndarray:
        """End the episodes under way in the lanes ``buffer_ids`` (default: all) as truncated.

        For an environment reset in the middle of an episode (a collector
        recovering from a failure, say): the newest stored transition of each
        such lane is marked ``truncated`` (so ``done``), and the lane's running
        episode return and length start again, so the episode cut short is not
        joined to the one that follows. ``buffer_ids`` are the ids ``add``
        takes (cache ids for a cached buffer, whose ended episodes are then
        committed). Returns, per id, the slot marked (in the main lane for a
        cached buffer), or -1 where no episode was under way.

        Examples
        --------
        >>> from replaybuf import VectorReplayBuffer
        >>> buf = VectorReplayBuffer(8, 2)
        >>> _ = buf.add(Batch(obs=np.zeros((2, 1)), act=[0, 0], rew=[1.0, 1.0],
        ...                   terminated=[False, True], truncated=[False, False]))
        >>> buf.end_episodes().tolist(), bool(buf.truncated[0])
        ([0, -1], True)
        """
        with self._lock:
            return self._writer.end_episodes(buffer_ids)

    # -- navigating ---------------------------------------------------------------------------

    def prev(self, index: int | np.ndarray | Sequence[int]) -> Any:
        """Index of the previous transition in the same episode (itself at an episode start).

        Also stops at the oldest stored transition and never leaves a lane.
        """
        return self._navigate(index, kernels().prev_index)

    def next(self, index: int | np.ndarray | Sequence[int]) -> Any:
        """Index of the next transition in the same episode (itself at an episode end).

        Also stops at the newest stored transition and never leaves a lane.
        """
        return self._navigate(index, kernels().next_index)

    def _navigate(self, index: Any, kernel: Any) -> Any:
        arr = np.asarray(index)
        if arr.dtype.kind not in "iu":
            raise TypeError(f"indices must be integers, got dtype {arr.dtype}")
        flat = np.ascontiguousarray(arr, dtype=np.int64).reshape(-1)
        with self._lock:
            out = kernel(flat, *self._ctx.nav())
        if arr.ndim == 0:
            return out[0]
        return out.reshape(arr.shape)

    def unfinished_index(self) -> np.ndarray:
        """Slots of the newest transition of every lane whose episode has not ended."""
        with self._lock:
            lanes = self._lanes
            done = self._storage.tree.get("done")
            if not isinstance(done, np.ndarray):
                return np.zeros(0, dtype=np.int64)
            last = lanes.newest()[lanes.lengths > 0]
            return last[~done[last]]

    def get_buffer_indices(self, start: int, stop: int) -> np.ndarray:
        """Slots from ``start`` up to ``stop`` (exclusive) within one lane, wrapping around.

        ``stop`` may be smaller than ``start`` when the range wraps past the
        lane's end. Raises ValueError when the range leaves its lane, touches
        slots that hold no transition, or contains an episode end before its
        last slot (it is not one episode's range).
        """
        with self._lock:
            done = self._storage.tree.get("done")
            return indexing.episode_range(self._lanes, done, start, stop)

    # -- reading ------------------------------------------------------------------------------

    def __getitem__(self, index: str | IndexLike) -> Any:
        """Transitions at ``index`` as a Batch (stacked obs when ``stack_num > 1``).

        A one-lane buffer reads like a Batch of its ``len(buf)`` rows in storage
        order; a multi-lane buffer is indexed by slot. ``buf[:]`` is every
        stored transition in insertion order; a string gives that column.
        """
        if isinstance(index, str):
            return self._storage.column(index)
        with self._lock:
            slots = indexing.resolve(self._lanes, index)
            batch = reading.batch_at(self._ctx, slots)
            extras = self.sampler.extras(np.asarray(slots, dtype=np.int64))
            if extras:
                batch.__dict__.update(extras)
            return batch

    def get(
        self,
        index: int | np.ndarray | Sequence[int],
        key: str,
        default_value: Any = None,
        stack_num: int | None = None,
    ) -> Any:
        """Column ``key`` at ``index``, stacked over ``stack_num`` frames (default: the buffer's).

        ``get(t, "obs")`` with ``stack_num=4`` is ``[obs[t-3], obs[t-2], obs[t-1], obs[t]]``,
        where the stack repeats the first frame instead of crossing an episode start.
        A key that is not stored gives ``default_value`` when one is given, else KeyError.
        """
        storage = self._storage
        with self._lock:
            if key not in storage:
                if default_value is not None:
                    return default_value
                raise KeyError(f"'{key}' is not stored in this buffer")
            n = self.stack_num if stack_num is None else positive_int(stack_num, "stack_num")
            target = np.asarray(index) if isinstance(index, list) else index
            slots = indexing.resolve(self._lanes, target)
            if n == 1:
                return storage.gather(key, slots)
            return storage.gather(key, reading.stack_slots(self._ctx, slots, n))

    def isnull(self) -> Batch:
        """Masks of the nulls (NaN, None) of ``self[:]``, as the reference's ``isnull``."""
        return columnops.isnull(self)

    def hasnull(self) -> bool:
        """Whether any stored transition holds a null (NaN, None)."""
        return columnops.hasnull(self)

    def dropnull(self) -> None:
        """Drop the stored transitions that hold a null (see :func:`columnops.dropnull`)."""
        with self._lock, filebacked.whole_operation(self, "dropnull"):
            columnops.dropnull(self)

    def set_array_at_key(
        self, seq: Any, key: str, index: Any = None, default_value: float | None = None
    ) -> None:
        """Write ``seq`` into column ``key`` at slots ``index`` (see :mod:`.columnops`).

        Examples
        --------
        >>> from replaybuf import ReplayBuffer
        >>> buf = ReplayBuffer(4)
        >>> for i in range(3):
        ...     _ = buf.add(Batch(obs=i, act=0, rew=1.0, terminated=i == 2, truncated=False))
        >>> buf.set_array_at_key(np.array([3.0, 2.0, 1.0]), "ret", index=[0, 1, 2])
        >>> buf.ret[:4].tolist()
        [3.0, 2.0, 1.0, nan]
        """
        with self._lock, filebacked.whole_operation(self, "set_array_at_key"):
            columnops.set_array_at_key(self, seq, key, index, default_value)

    def stored_indices(self) -> np.ndarray:
        """Slots of every stored transition, lane by lane, oldest first."""
        with self._lock:
            return self._lanes.stored_in_order()

    def columns(self) -> list[tuple[str, np.ndarray]]:
        """Every stored column (the live arrays) with its ``/``-joined key path."""
        with self._lock:
            return list(self._storage.leaves())

    def generations(self, index: int | np.ndarray | Sequence[int]) -> np.ndarray:
        """How many times each slot of ``index`` was written: a slot whose count changed
        holds a different transition (pass them to ``update_weight(..., generation=)``)."""
        slots = np.asarray(index, dtype=np.int64)
        if slots.size and (slots.min() < 0 or slots.max() >= self.maxsize):
            raise IndexError(f"indices out of range [0, {self.maxsize})")
        with self._lock:
            return self._lanes.generation[slots]

    # -- sampling -----------------------------------------------------------------------------

    def sample_indices(self, batch_size: int | None, *, timeout: float | None = None) -> np.ndarray:
        """Slots to sample.

        ``batch_size > 0``: that many, with replacement (uniformly, or as the
        sampler weighs them); ``None``: every sampleable transition exactly
        once, in random order; ``0``: all of them in insertion order; ``< 0``:
        none. Empty when nothing can be sampled. With a rate limiter it waits
        for it as :meth:`sample` does.
        """
        size = _batch_size(batch_size)
        limiter = self._limiter
        if limiter is None and timeout is None:
            with self._lock:
                return self._indices(size)
        if size is not None and size < 0:
            limiter = None  # nothing is sampled: nothing to wait for or count
        return self._limited(limiter, "sample", self._indices, (size,), timeout)

    def _indices(self, size: int | None) -> np.ndarray:
        if size is not None and size < 0:
            return np.zeros(0, dtype=np.int64)
        sampler = self.sampler
        if size == 0:
            return sampler.candidates()
        if size is None:
            with self._streams.borrowed(stream=0) as rs:
                return rs.permutation(sampler.candidates())
        return sampler.draw_slots(size)

    def sample(
        self, batch_size: int | None, *, timeout: float | None = None
    ) -> tuple[Batch, np.ndarray]:
        """``(batch, indices)``: a sample of transitions and the slots they came from.

        A prioritized buffer adds the importance weights as ``batch.weight``;
        transforms (hindsight relabelling) act on the batch, never on the storage.
        With a rate limiter the call waits until it allows a sample, at most
        ``timeout`` seconds (None: as long as it takes), then raises
        TimeoutError with nothing sampled; the rows returned are counted
        (every row of ``batch_size`` 0 or None too).
        """
        size = _batch_size(batch_size)
        limiter = self._limiter
        if limiter is None and timeout is None:
            with self._lock:
                return self._sample(size)
        if size is not None and size < 0:
            limiter = None  # nothing is sampled: nothing to wait for or count
        return self._limited(limiter, "sample", self._sample, (size,), timeout)

    def _sample(self, size: int | None) -> tuple[Batch, np.ndarray]:
        indices, extras = self._draw(size)
        batch = reading.batch_at(self._ctx, indices)
        if extras:
            batch.__dict__.update(extras)
        for transform in self._transforms:
            transform.apply(batch, indices)
        return batch, indices

    def _gather(
        self, indices: np.ndarray, extras: dict[str, np.ndarray]
    ) -> tuple[Batch, np.ndarray]:
        """The batch of drawn ``indices`` (the second half of :meth:`_sample`, for prefetch)."""
        batch = reading.batch_at(self._ctx, indices)
        if extras:
            batch.__dict__.update(extras)
        for transform in self._transforms:
            transform.apply(batch, indices)
        return batch, indices

    def _draw(self, size: int | None) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Indices as ``sample_indices`` gives them, with the sampler's per-row extras."""
        if size is not None and size > 0:
            return self.sampler.draw(size)
        indices = self._indices(size)
        return indices, self.sampler.extras(indices)

    def sample_nstep(
        self, batch_size: int | None, n_step: int, gamma: float, *, timeout: float | None = None
    ) -> tuple[Batch, np.ndarray]:
        """``(batch, indices)``: a sample with n-step returns computed now, from the stored rewards.

        ``batch`` has the keys of :meth:`sample` (``weight`` too when
        prioritized), with ``obs_next`` the observation to bootstrap from, plus
        ``returns`` (the discounted sum of the up to ``n_step`` rewards from
        each index that stay in its episode) and ``bootstrap_discount``
        (``gamma ** m`` for a window of ``m`` steps, or 0 when it ends in a
        termination). A truncation, or the newest transition of an unfinished
        episode, ends the window early and bootstraps.

        ``obs_next`` is the stored ``obs_next`` of the window's last step; a
        buffer that stores none (``ignore_obs_next``, or transitions added
        without it) reads the ``obs`` of the step after the window instead,
        which is the same observation. Where the window ends with its episode
        nothing comes after it: ``obs_next`` is then the last step's own
        ``obs`` (the reference's rule for ``ignore_obs_next``), harmless after
        a termination (``bootstrap_discount`` is 0) but not the true next
        observation at a truncation or an unfinished episode's newest step:
        store ``obs_next`` where those matter.

        ``batch_size`` is as for :meth:`sample` (``None``: every transition
        once, ``0``: all in insertion order), and so is ``timeout`` (with a
        rate limiter). Unlike :meth:`sample`, an empty buffer (or one with
        nothing to sample) and a negative ``batch_size`` are a ValueError, as
        is a buffer that stores neither ``obs_next`` nor ``obs``. See
        :mod:`replaybuf.sampling.nstep`.

        Examples
        --------
        >>> from replaybuf import ReplayBuffer
        >>> buf = ReplayBuffer(8)
        >>> for t in range(3):
        ...     _ = buf.add(Batch(obs=t, act=0, rew=1.0, terminated=t == 2, truncated=False,
        ...                       obs_next=t + 1))
        >>> batch, idx = buf.sample_nstep(0, n_step=2, gamma=0.5)
        >>> batch.returns.tolist(), batch.bootstrap_discount.tolist(), batch.obs_next.tolist()
        ([1.5, 1.5, 1.0], [0.25, 0.0, 0.0], [2, 3, 3])
        """
        from replaybuf.buffer import windowed

        return windowed.sample_nstep(self, batch_size, n_step, gamma, timeout)

    def sample_sequences(
        self,
        batch_size: int,
        length: int,
        burn_in: int = 0,
        pad: bool = True,
        *,
        timeout: float | None = None,
    ) -> tuple[Batch, np.ndarray]:
        """``(seq, starts)``: ``batch_size`` sequences of ``length`` consecutive steps.

        Every leaf of ``seq`` has shape ``(batch_size, length, ...)``
        (stacked frames and rebuilt ``obs_next`` included). A sequence never
        crosses an episode start: with ``pad=True`` any stored transition may
        start one, and the steps past its episode's end (or past the newest
        transition of an unfinished one) are padding, zero in every leaf and
        False in ``seq.mask``; with ``pad=False`` only starts with ``length``
        steps left in their episode are drawn (a ValueError if there is no
        such start, as on an empty buffer; ``batch_size`` 0 gives no
        sequences). ``seq.burn_in`` marks the first ``burn_in`` steps, the prefix
        a recurrent model only warms its state on. With priorities, starts are
        drawn by priority, ``seq.weight`` has one weight per sequence, and
        ``update_weight(starts, td)`` takes TD errors of shape
        ``(batch_size, length)`` (R2D2's mix, see ``update_weight``). A rate
        limiter counts each sequence as one sample (``timeout`` as for :meth:`sample`).

        Examples
        --------
        >>> from replaybuf import ReplayBuffer
        >>> buf = ReplayBuffer(8)
        >>> for t in range(5):
        ...     _ = buf.add(Batch(obs=t, act=0, rew=1.0, terminated=t == 2, truncated=False))
        >>> seq, starts = buf.sample_sequences(2, length=3, pad=False)
        >>> seq.obs.shape, starts.tolist(), seq.obs[0].tolist()
        ((2, 3), [0, 0], [0, 1, 2])
        """
        from replaybuf.buffer import windowed

        return windowed.sample_sequences(self, batch_size, length, burn_in, pad, timeout)

    def prefetch(
        self, batch_size: int, depth: int = 2, *, method: str = "sample", **kwargs: Any
    ) -> Prefetcher:
        """An endless iterator of ``(batch, indices)`` prepared ``depth`` batches ahead.

        Each batch is what ``method`` (``"sample"``, ``"sample_nstep"`` or
        ``"sample_sequences"``) called with ``batch_size`` and ``kwargs``
        returns (``n_step`` and ``gamma``; ``length``, ``burn_in`` and ``pad``;
        ``timeout`` for the rate limiter); the copying happens in a background
        thread while the caller trains. Use it in a ``with`` block (or call
        ``close()``): its thread stops then, or when the iterator is collected.

        Draws happen in the caller's thread, in order: batch ``k + depth`` is
        drawn when batch ``k`` is handed out (batches ``0 .. depth - 1`` when
        the iterator is made). So, with a fixed seed, the index draws are the
        ones the same number of plain calls would make, and a priority update
        (``update_weight``) made after receiving batch ``k`` applies to the
        draws from batch ``k + depth + 1`` on: a batch handed out may predate
        the latest ``depth`` updates, never more. Its indices carry the
        generations of its draw, so an update for a slot rewritten since is
        skipped, as for any sample. A batch whose buffer was written between its
        draw and its copy is drawn again with the copy (every batch sees the
        buffer as it was between two writes); a rate limiter admits and counts
        each batch when it is first drawn (prepared batches never handed out
        count too), and ``next()`` waits for it at most ``timeout`` seconds (then
        ``TimeoutError``, with nothing changed: call ``next()`` again). Errors of
        a sample (in the caller's thread or the worker's) are raised by
        ``next()``. For a memory-mapped buffer the pages of each prepared batch's
        rows are requested from the disk together, ahead of the copy.

        Examples
        --------
        >>> from replaybuf import PrioritizedReplayBuffer
        >>> buf = PrioritizedReplayBuffer(100, alpha=0.6, beta=0.4)
        >>> for t in range(10):
        ...     _ = buf.add(Batch(obs=t, act=0, rew=1.0, terminated=False, truncated=False))
        >>> with buf.prefetch(4, depth=2, method="sample_nstep", n_step=3, gamma=0.9) as it:
        ...     for _ in range(3):
        ...         batch, indices = next(it)
        ...         buf.update_weight(indices, np.abs(batch.returns))
        >>> batch.returns.shape, it.closed
        ((4,), True)
        """
        from replaybuf.buffer import plans

        return plans.prefetcher(self, batch_size, depth, method, kwargs)

    def iter_batches(
        self,
        batch_size: int,
        shuffle: bool = True,
        drop_last: bool = False,
        *,
        n_step: int | None = None,
        gamma: float = 0.99,
        length: int | None = None,
        burn_in: int = 0,
        pad: bool = True,
        stride: int | None = None,
    ) -> Iterator[tuple[Batch, np.ndarray]]:
        """One epoch: ``(batch, indices)`` pairs that visit every sampleable transition once.

        The order is a permutation from the buffer's generator (so it
        reproduces from ``random_seed``), or insertion order with
        ``shuffle=False``; the last batch is smaller unless ``drop_last``.
        With ``n_step`` (and ``gamma``) the batches are those of
        :meth:`sample_nstep`. With ``length`` they are sequences as
        :meth:`sample_sequences` gives them, starting every ``stride`` steps
        of each episode (default ``length``: with ``pad=True`` every
        transition is then a real step of exactly one sequence). The epoch
        covers what was stored when it began: a write to the buffer during it
        makes the next step raise RuntimeError. A rate limiter neither holds an
        epoch back nor counts it (it could not wait for adds that end it).

        Examples
        --------
        >>> from replaybuf import ReplayBuffer
        >>> buf = ReplayBuffer(8)
        >>> for t in range(5):
        ...     _ = buf.add(Batch(obs=t, act=0, rew=1.0, terminated=False, truncated=False))
        >>> sorted(int(i) for _, idx in buf.iter_batches(2) for i in idx)
        [0, 1, 2, 3, 4]
        """
        from replaybuf.buffer import windowed

        return windowed.iter_batches(
            self, batch_size, shuffle, drop_last, n_step, gamma, length, burn_in, pad, stride
        )

    # -- whole-buffer operations ----------------------------------------------------------------

    def reset(self, keep_statistics: bool = False) -> None:
        """Forget every transition (the columns stay allocated, zeroed).

        With ``keep_statistics`` the running episode return and length carry on.
        Everything is cleared in place: lane views stay true. A rate limiter
        counts from zero again (its waiting statistics carry on).
        """
        with (
            self._lock,
            filebacked.whole_operation(self, "reset_keep" if keep_statistics else "reset"),
        ):
            self._lanes.reset(keep_statistics)
            self._storage.clear_rows()
            self.sampler.on_reset()
            if self._limiter is not None:
                self._limiter.on_reset()

    def update(self, buffer: ComposedReplayBuffer) -> np.ndarray:
        """Append every transition of ``buffer`` (in insertion order); return their slots.

        Episode statistics are left as they are. When ``buffer`` holds more
        than ``maxsize`` transitions only the newest ``maxsize`` are kept.
        """
        if not isinstance(buffer, ComposedReplayBuffer):
            raise TypeError(f"update() takes a replay buffer, got {type(buffer).__name__}")
        if self._lanes.num > 1:
            raise NotImplementedError(
                f"{type(self).__name__} cannot be updated from another buffer "
                "(which lane would the data go to?): add it lane by lane instead"
            )
        with buffer._lock:  # read the source consistently, then write here
            order = buffer._lanes.stored_in_order()[-self.maxsize :]
            rows = {k: buffer._storage.gather(k, order) for k in buffer._storage.keys()}
        if order.size == 0:
            return np.zeros(0, dtype=np.int64)
        if self.config.ignore_obs_next:
            rows.pop("obs_next", None)
        with self._lock:
            return self._writer.append(0, rows, order.size)

    def set_batch(self, batch: Batch) -> None:
        """Make ``batch`` (``maxsize`` rows of reserved keys) the buffer's columns.

        The lane state (pointers, lengths) is not changed; ``done`` is recomputed
        as ``terminated | truncated``. The columns are copied into the buffer's
        storage. The batch is checked as loading checks a file or a state
        (:func:`~replaybuf.buffer.whole.check_batch_columns`: bool flags of one
        per slot, float rewards, every column of a transition when some are
        stored, only values a file holds), so whatever is accepted saves and
        loads back; if it is refused (TypeError/ValueError naming the key),
        nothing changes.
        """
        tree = whole.batch_columns(batch, self.maxsize, self._reserved_keys)
        with self._lock:
            whole.check_batch_columns(tree, self._lanes)
        with self._lock, filebacked.whole_operation(self, "set_batch"):
            # Rows of slots that hold nothing stay zero, as everywhere.
            self._storage.load_columns(tree, self._lanes.stored_ranges())
            stored = self._lanes.stored_in_order()
            self._lanes.bump(stored)
            self.sampler.refresh()

    @classmethod
    def from_data(
        cls,
        obs: Any,
        act: Any,
        rew: Any,
        terminated: Any,
        truncated: Any,
        done: Any = None,
        obs_next: Any = None,
        **buffer_kwargs: Any,
    ) -> Any:
        """A full buffer of exactly these transitions (numpy arrays or h5py datasets).

        ``done`` is accepted for compatibility and recomputed as
        ``terminated | truncated``. ``buffer_kwargs`` go to the constructor
        (e.g. ``alpha``/``beta`` for a prioritized buffer).
        """
        n, columns = whole.columns_from_data(
            obs=obs, act=act, rew=rew, terminated=terminated, truncated=truncated, obs_next=obs_next
        )
        buf = cls(n, **buffer_kwargs)
        if buf.buffer_num != 1:
            raise TypeError(f"from_data() builds one-lane buffers, not {cls.__name__}")
        lane_state = whole.lane_state_of_data(n, columns["done"], columns["rew"])
        with buf._lock:
            buf._lanes.load_state_dict(lane_state)
            buf._lanes.bump(np.arange(n, dtype=np.int64))
            buf._storage.load_columns(columns)
            buf.sampler.on_write(np.arange(n, dtype=np.int64))
        return buf

    # -- state and persistence ------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """The buffer's whole state (copies): lanes, columns, generators and sampler.

        With :attr:`config` it is everything a file or a pickle holds;
        :meth:`load_state_dict` takes it back.
        """
        with self._lock:
            return self._state(copy=True)

    def _state(self, copy: bool) -> dict[str, Any]:
        return {
            "lanes": self._lanes.state_dict(),
            "data": self._storage.state_dict(copy=copy),
            "rng": self._streams.state_dict(),
            "sampler": self.sampler.state_dict(),
        }

    @contextmanager
    def locked_state(self) -> Iterator[dict[str, Any]]:
        """The live state (columns not copied) while the buffer's lock is held.

        For writers of files and snapshots: nothing changes the buffer until
        the ``with`` block ends, and nothing may be written through it.
        """
        with self._lock:
            yield self._state(copy=False)

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Replace the buffer's state by ``state`` (as :meth:`state_dict` gives it).

        Everything is checked first, on a fresh buffer of the same
        configuration; if anything is refused (ValueError/TypeError/KeyError
        naming the field) this buffer is unchanged.
        """
        staged = type(self).from_state(self.config, state)
        with self._lock, filebacked.whole_operation(self, "load_state_dict"):
            self._lanes.load_state_dict(staged._lanes.state_dict())
            self._storage.load_columns(staged._storage.state_dict(copy=False))
            self._streams.load_state_dict(staged._streams.state_dict())
            self.sampler.load_state_dict(staged.sampler.state_dict())

    @classmethod
    def from_state(cls: type[_B], config: BufferConfig, state: Mapping[str, Any]) -> _B:
        """A buffer of ``config`` holding ``state``; raises (naming the field) if they disagree.

        Column leaves may be arrays or array sources with ``read_direct(out)``
        (h5py datasets), which are read straight into the buffer's memory.
        """
        # Staged in RAM: a memory-mapped or shared buffer is made by its constructor or open().
        buf = cls.from_config(filebacked.config_for(config, "ram"))
        for part in ("lanes", "data", "rng", "sampler"):
            if part not in state:
                raise KeyError(f"state lacks '{part}'")
        data = state["data"]
        if not isinstance(data, Mapping):
            raise TypeError("state 'data' must be a tree of columns")
        whole.check_tree_rows(data, buf.maxsize)
        taken = set(buf.sampler.batch_keys).intersection(data)
        if taken:
            raise ValueError(f"columns {sorted(taken)} collide with the sampler's batch keys")
        buf._lanes.load_state_dict(state["lanes"])
        # A fresh buffer: checked after loading, dropped if refused.
        buf._storage.load_columns(data, buf._lanes.stored_ranges())
        whole.check_columns(buf._storage.tree, buf._lanes)
        buf._streams.load_state_dict(state["rng"])
        buf.sampler.load_state_dict(state["sampler"])
        buf.sampler.check_loaded()
        return buf

    def __getstate__(self) -> dict[str, Any]:
        if "_backing" in self.__dict__:  # memory-mapped or shared: a handle, not the data
            return filebacked.handle_state(self)
        with self._lock:
            return {"config": self.config, "state": self._state(copy=True)}

    def __setstate__(self, saved: dict[str, Any]) -> None:
        if "attach" in saved:
            filebacked.from_handle(self, saved)
            return
        staged = type(self).from_state(saved["config"], saved["state"])
        self.__dict__.update(staged.__dict__)

    # -- memory-mapped and shared buffers --------------------------------------------------------

    @classmethod
    def open(cls: type[_B], path: str, compute_reward_fn: Any = None) -> _B:
        """Reopen the memory-mapped (or shared) buffer in directory ``path``; adding continues.

        The buffer comes back as the face that made it (which must be this
        class or a subclass). If the process that wrote it died in the middle
        of an add, that add is rolled back: each transition is wholly there or
        absent, and a :class:`~replaybuf.buffer.filebacked.RecoveryWarning`
        says how many trailing transitions were dropped (also in
        :attr:`recoveries`). Raises :class:`~replaybuf.BufferFileError` for a
        directory that is not a buffer, or a damaged one.

        Examples
        --------
        >>> import tempfile, os
        >>> from replaybuf import ReplayBuffer
        >>> folder = os.path.join(tempfile.mkdtemp(), "buf")
        >>> buf = ReplayBuffer(100, storage="memmap", path=folder)
        >>> _ = buf.add(Batch(obs=1.0, act=0, rew=1.0, terminated=False, truncated=False))
        >>> buf.close()
        >>> again = ReplayBuffer.open(folder)
        >>> len(again), again.obs[0]
        (1, np.float64(1.0))
        >>> again.close()
        """
        return filebacked.open_buffer(cls, path, compute_reward_fn)

    @property
    def path(self) -> str | None:
        """The directory of a memory-mapped or shared buffer (None in RAM)."""
        backing = self.__dict__.get("_backing")
        return None if backing is None else backing.root

    @property
    def recoveries(self) -> list[Any]:
        """Operations of dead processes rolled back so far by this handle
        (:class:`~replaybuf.core.journal.Recovery`: operation, transitions dropped)."""
        return filebacked.recoveries(self)

    def flush(self) -> None:
        """Make everything written so far durable (memory-mapped: ``msync`` every file).

        Without it, what was written survives the death of the process (the
        pages are the kernel's), not a crash of the machine. RAM: nothing to do.
        """
        backing = self.__dict__.get("_backing")
        if backing is not None:
            with self._lock:
                backing.flush()

    def close(self) -> None:
        """Let go of the files (memory-mapped, shared); a shared buffer's memory is
        released when its last handle, in any process, closes. RAM: nothing to do."""
        backing = self.__dict__.get("_backing")
        if backing is not None and not backing.closed:
            with self._lock:
                backing.close()
            backing.read_lock = None  # views of a closed handle read what it held
            self._lock.close()

    def __enter__(self: _B) -> _B:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def save_hdf5(self, path: str, compression: str | None = None) -> None:
        """Save the configuration and whole state to an HDF5 file.

        The file is replaced atomically and contains no pickled objects.
        ``compression`` is None, ``"gzip"`` or ``"lzf"``.
        """
        from replaybuf.io import hdf5  # h5py is imported on first use

        hdf5.save(self, path, compression)

    @classmethod
    def load_hdf5(
        cls,
        path: str,
        device: str | None = None,
        compute_reward_fn: Any = None,
        max_bytes: int | None = None,
        drop_unknown: bool = False,
        rate_limiter: RateLimiter | None = None,
    ) -> Any:
        """Load a buffer saved by :meth:`save_hdf5` or by Tianshou's; adding continues from there.

        Raises :class:`~replaybuf.BufferFileError` for a missing, damaged or
        foreign file. ``device`` is accepted for compatibility and ignored
        (buffers hold numpy arrays). A hindsight buffer's reward function is
        code, so the file does not hold it: pass it as ``compute_reward_fn``.
        ``max_bytes`` bounds the memory the file's columns may claim (default:
        what this process can allocate: the least of its address-space limit,
        its cgroup's memory limit and the available memory), checked before
        anything is read; data a file declares but does not hold is damage.

        A file written by Tianshou 2.0.1's ``save_hdf5`` is recognised by its
        layout and read without running any of its pickles (README, "Migrating
        files from Tianshou"): the face is chosen by the file (``cls`` must be
        it or a base of it). A key holding something outside the allow-list
        is a :class:`~replaybuf.BufferFileError` naming it; ``drop_unknown=True``
        drops such keys instead (it does nothing for replaybuf's own files).

        Files hold no rate limiter: ``rate_limiter`` binds one to the loaded
        buffer (its stored rows count towards ``min_size_to_sample``).
        """
        from replaybuf.io import hdf5

        if rate_limiter is not None and not isinstance(rate_limiter, RateLimiter):
            raise TypeError(
                "rate_limiter must be a replaybuf.SampleToInsertRatio or MinSize, got "
                f"{type(rate_limiter).__name__}"
            )
        buf = hdf5.load(
            cls,
            path,
            compute_reward_fn=compute_reward_fn,
            max_bytes=max_bytes,
            drop_unknown=drop_unknown,
        )
        buf._bind_limiter(rate_limiter)
        return buf

    # -- lanes as buffers -----------------------------------------------------------------------

    @property
    def buffers(self) -> tuple[LaneView, ...]:
        """One read-only buffer per lane, viewing this buffer's memory and lane state.

        Reading, navigating and sampling through a view work as on a plain
        buffer (uniformly, with the lane's own generator); writing raises.
        """
        return tuple(LaneView(self, j) for j in range(self._lanes.num))

    @property
    def main_buffer(self) -> LaneView:
        """A view of the main lane (cached buffers only)."""
        if not self.config.cached:
            raise AttributeError(f"{type(self).__name__} has no main_buffer (it caches nothing)")
        return LaneView(self, 0)

    @property
    def cached_buffers(self) -> tuple[LaneView, ...]:
        """Views of the cache lanes (cached buffers only)."""
        if not self.config.cached:
            raise AttributeError(f"{type(self).__name__} has no cached_buffers")
        return self.buffers[1:]

    @property
    def cached_buffer_num(self) -> int:
        """Number of cache lanes (cached buffers only)."""
        if not self.config.cached:
            raise AttributeError(f"{type(self).__name__} has no cached_buffer_num")
        return self._lanes.num - 1


def make_writer(
    config: BufferConfig, ctx: SamplerContext, sampler: Sampler, transforms: Sequence[Transform]
) -> LaneWriter:
    """The add path of a buffer of ``config`` whose sampler is ``sampler``."""
    checks: list[Callable[[Mapping[str, Any]], None]] = [
        t.check_add for t in transforms if type(t).check_add is not Transform.check_add
    ]
    # The tree new slots enter in the commit, and whoever else hears about writes.
    hook = sampler.write_hook()
    reserved = frozenset(sampler.batch_keys)
    if config.cached:
        return EpisodeCacheWriter(
            config, ctx.storage, ctx.lanes, hook, checks, sampler.on_remove, reserved
        )
    return LaneWriter(config, ctx.storage, ctx.lanes, hook, checks, reserved)


def api_of(sampler: Sampler, transforms: Sequence[Transform]) -> dict[str, Sampler | Transform]:
    """Who serves each name of the buffer API that samplers and transforms add."""
    api: dict[str, Sampler | Transform] = {name: sampler for name in sampler.api}
    for transform in transforms:
        api.update((name, transform) for name in transform.api)
    return api


def _batch_size(batch_size: Any) -> int | None:
    if type(batch_size) is int:
        return batch_size
    if batch_size is not None and (
        isinstance(batch_size, bool) or not isinstance(batch_size, int | np.integer)
    ):
        raise TypeError(f"batch_size must be an int or None, got {type(batch_size).__name__}")
    return None if batch_size is None else int(batch_size)


class LaneView(ComposedReplayBuffer):
    """One lane of a buffer, read as a plain one-lane buffer (see ``buffers``).

    It shares the owner's arrays and lock, and samples uniformly with the
    lane's own generator. Writes must go through the owner, which keeps what
    a view cannot (priorities, availability, cache commits), so a view
    refuses them.
    """

    def __init__(self, owner: ComposedReplayBuffer, lane: int) -> None:
        octx = owner._ctx
        lo, hi = int(octx.lanes.edges[lane]), int(octx.lanes.edges[lane + 1])
        ctx = SamplerContext(
            octx.backing,
            octx.lanes.view(lane),
            octx.storage.rows(lo, hi),
            octx.streams.view(stream=lane + 1 if octx.lanes.num > 1 else 0),
            octx.stack_num,
            octx.save_obs_next,
            octx.lock,
            live=True,
        )
        config = owner.config.replace(
            capacities=(hi - lo,),
            sampler=Uniform(),
            transforms=(),
            rows_per_lane=False,
            cached=False,
        )
        self._assemble(config, ctx)
        owner._views.add(self)

    @property
    def stack_num(self) -> int:
        """The owner's ``stack_num`` (set it there: a view follows)."""
        return self.config.stack_num

    @stack_num.setter
    def stack_num(self, value: int) -> None:
        n = positive_int(value, "stack_num")
        if n != self.config.stack_num:
            raise ValueError(
                f"a lane view reads with the stack_num of the buffer that owns its lane "
                f"({self.config.stack_num}); set stack_num on that buffer instead"
            )

    def _refuse(self, *args: Any, **kwargs: Any) -> Any:
        raise TypeError("a lane view is read-only: add through the buffer that owns the lane")

    add = _refuse
    update = _refuse
    set_batch = _refuse
    reset = _refuse
    load_state_dict = _refuse
