"""``ReplayBuffer``: circular storage of transitions with episode bookkeeping.

The class is the core every other buffer configures: a :class:`ColumnStorage`
(columns), a :class:`LaneState` (one or more circular lanes over that
storage) and a sampler. A plain ``ReplayBuffer`` is one lane;
``ReplayBufferManager`` and ``VectorReplayBuffer`` are the same class with N
lanes, so nothing here loops over lanes in Python on the add path.

Invariants (besides those of the lanes and the storage):

- the storage has ``maxsize`` rows; a slot holds a transition iff its lane
  says it is stored; ``done[s] == terminated[s] | truncated[s]`` for every
  stored slot ``s``.
- every public mutating method validates its whole input first; if it
  raises, the buffer is exactly as before.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from replaybuf._avail import StackAvailability
from replaybuf._lanes import LaneState
from replaybuf._lazy import kernels
from replaybuf._rng import Streams
from replaybuf._storage import ColumnStorage, as_leaf
from replaybuf.batch import Batch
from replaybuf.buffer import _indexing, _reading, _whole
from replaybuf.buffer._inputs import (
    _BOOL,
    flag,
    flags,
    last_frame,
    leading_dim,
    positive_int,
)

IndexLike = int | slice | np.ndarray | Sequence[int]
AddResult = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
_INT64 = np.dtype(np.int64)
# Written by the many-lane step kernel itself; "done" is derived there.
_FLAG_AND_REWARD = ("terminated", "truncated", "done", "rew")
_FLAG_DTYPES = [_BOOL] * 3
_FLAG_AND_REWARD_SET = frozenset(_FLAG_AND_REWARD)


class ReplayBuffer:
    """A circular buffer of transitions that tracks episodes.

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
        Seed of the sampling generator (NumPy's ``RandomState``, for streams
        that match the reference's).

    Examples
    --------
    >>> buf = ReplayBuffer(size=3)
    >>> for i in range(4):
    ...     _ = buf.add(Batch(obs=i, act=0, rew=1.0, terminated=i == 3,
    ...                       truncated=False, obs_next=i + 1, info={}))
    >>> buf.obs[: len(buf)]
    array([3, 1, 2])
    """

    _reserved_keys: ClassVar[tuple[str, ...]] = (
        "obs",
        "act",
        "rew",
        "terminated",
        "truncated",
        "done",
        "obs_next",
        "info",
        "policy",
    )
    _required_keys_for_add: ClassVar[set[str]] = {
        "obs",
        "act",
        "rew",
        "terminated",
        "truncated",
        "done",
    }
    # Whether add() takes one row per lane (many-lane faces) rather than one transition.
    _rows_per_lane: ClassVar[bool] = False
    # What add() needs from the caller: done is always computed.
    _input_required: ClassVar[frozenset[str]] = frozenset(
        {"obs", "act", "rew", "terminated", "truncated"}
    )

    def __init__(
        self,
        size: int,
        stack_num: int = 1,
        ignore_obs_next: bool = False,
        save_only_last_obs: bool = False,
        sample_avail: bool = False,
        random_seed: int = 42,
    ) -> None:
        size = positive_int(size, "size")
        self._configure(
            np.array([size], dtype=np.int64),
            stack_num,
            ignore_obs_next,
            save_only_last_obs,
            sample_avail,
            random_seed,
        )

    def _configure(
        self,
        capacities: np.ndarray,
        stack_num: int,
        ignore_obs_next: bool,
        save_only_last_obs: bool,
        sample_avail: bool,
        random_seed: int,
    ) -> None:
        stack_num = positive_int(stack_num, "stack_num")
        for name, setting in (
            ("ignore_obs_next", ignore_obs_next),
            ("save_only_last_obs", save_only_last_obs),
            ("sample_avail", sample_avail),
        ):
            if not isinstance(setting, bool | np.bool_):
                raise TypeError(f"{name} must be a bool, got {type(setting).__name__}")
        if isinstance(random_seed, bool) or not isinstance(random_seed, int | np.integer):
            raise TypeError(f"random_seed must be an int, got {type(random_seed).__name__}")
        if random_seed < 0:
            raise ValueError(f"random_seed must be non-negative, got {random_seed}")
        self.options: dict[str, Any] = {
            "stack_num": stack_num,
            "ignore_obs_next": bool(ignore_obs_next),
            "save_only_last_obs": bool(save_only_last_obs),
            "sample_avail": bool(sample_avail),
        }
        self.stack_num = stack_num
        self._save_obs_next = not ignore_obs_next
        self._save_only_last_obs = bool(save_only_last_obs)
        self._sample_avail = bool(sample_avail)
        self._random_seed = int(random_seed)
        self._lanes = LaneState(capacities)
        self._storage = ColumnStorage(self._lanes.total)
        self.maxsize = self._lanes.total
        # One generator for the buffer, plus one per lane when there are several:
        # the reference's streams (see replaybuf._rng).
        lanes = self._lanes.num
        self._streams = Streams(self._random_seed, 1 if lanes == 1 else lanes + 1)
        self._avail = (
            StackAvailability(self.maxsize, stack_num) if sample_avail and stack_num > 1 else None
        )
        self._trims = self._save_only_last_obs or not self._save_obs_next
        # (schema, [terminated, truncated, done, rew] columns) for the many-lane step kernel.
        self._flag_columns: tuple[Any, list[Any]] | None = None
        self._all_lanes = np.arange(self._lanes.num, dtype=np.int64)
        self._all_lanes.flags.writeable = False
        # Whether _after_write does anything (saves a call per add on plain buffers).
        self._hooks_after_write = (
            type(self)._after_write is not ReplayBuffer._after_write or self._avail is not None
        )

    def _settings(self) -> tuple[int, bool, bool, bool, int]:
        """The constructor settings after ``size``, in :meth:`_configure` order."""
        return (
            self.stack_num,
            not self._save_obs_next,
            self._save_only_last_obs,
            self._sample_avail,
            self._random_seed,
        )

    # -- plain facts --------------------------------------------------------------------------

    def __len__(self) -> int:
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
        return self._lanes.newest()

    def __repr__(self) -> str:
        if not self._storage.tree:
            return f"{type(self).__name__}()"
        body = repr(Batch._from_dict({k: self._storage.column(k) for k in self._storage.keys()}))
        return type(self).__name__ + body[len("Batch") :]

    def __getattr__(self, key: str) -> Any:
        # Only reached when normal lookup fails: stored columns read as attributes.
        if key.startswith("_"):
            raise AttributeError(key)
        storage = self.__dict__.get("_storage")
        if storage is not None and key in storage:
            return storage.column(key)
        raise AttributeError(f"{type(self).__name__} has no attribute or stored key '{key}'")

    def __setattr__(self, key: str, value: Any) -> None:
        if key in self._reserved_keys:
            raise AttributeError(f"'{key}' is stored data; write it with add()")
        object.__setattr__(self, key, value)

    @property
    def nbytes(self) -> int:
        """Bytes held by the stored columns (the buffer's data memory)."""
        return self._storage.nbytes

    # -- adding -------------------------------------------------------------------------------

    def add(self, batch: Batch | Mapping[str, Any], buffer_ids: Any = None) -> AddResult:
        """Add one transition, or one per lane with ``buffer_ids``.

        Parameters
        ----------
        batch:
            A Batch or dict with ``obs``, ``act``, ``rew``, ``terminated`` and
            ``truncated`` (``done`` is computed as their OR), optionally
            ``obs_next``, ``info``, ``policy``.
        buffer_ids:
            For a plain buffer, None (one transition) or ``[0]`` (a batch with a
            leading dimension of 1). For a multi-lane buffer, the lane of each
            row (default: every lane in order).

        Returns
        -------
        (index, ep_rew, ep_len, ep_start):
            Arrays with one entry per added transition: where it was stored,
            and the return, length and start slot of the episode it ends
            (return and length are 0 while the episode goes on).
        """
        data = self._input_mapping(batch)
        if buffer_ids is None and not self._rows_per_lane:
            return self._add_one(data)
        if self._rows_per_lane:
            fast = self._add_rows_fast(data, buffer_ids)
            if fast is not None:
                return fast
        lanes = self._check_buffer_ids(buffer_ids, data)
        rows = len(lanes)
        prepared, rew, done = self._prepare_rows(data, rows)
        storage = self._storage
        assign = storage.plan_row(prepared, rows)
        plan = storage.plan(prepared, rows) if assign is None else None
        if rew.ndim > 1:
            self._lanes.widen_return(rew.shape[1:])
        slots, ep_rew, ep_len, ep_start = self._lanes.advance(lanes, rew, done)
        if assign is None:
            storage.write(plan, slots)  # type: ignore[arg-type]
        else:
            for column, value in assign:
                column[slots] = value
        if self._hooks_after_write:
            self._after_write(slots)
        return slots, ep_rew, ep_len, ep_start

    def _add_rows_fast(self, data: Mapping[str, Any], buffer_ids: Any) -> AddResult | None:
        """The per-step path of a many-lane add, or None to take the general one.

        Taken when flags and rewards arrive as bool/float arrays of one row
        per lane and their columns have those dtypes: then the id check, the
        bookkeeping and those four columns are one kernel call (the reward
        array's float dtype must be the reward column's).
        """
        lanes = self._all_lanes if buffer_ids is None else buffer_ids
        term, trunc, rew = data["terminated"], data["truncated"], data["rew"]
        tree = self._storage.tree
        if (
            type(lanes) is not np.ndarray
            or lanes.dtype is not _INT64
            or lanes.ndim != 1
            or self._trims
            or self._lanes.ep_return.ndim != 1
            or "done" in data
            or type(term) is not np.ndarray
            or type(trunc) is not np.ndarray
            or type(rew) is not np.ndarray
            or term.dtype is not _BOOL
            or trunc.dtype is not _BOOL
            or rew.dtype.kind != "f"
        ):
            return None
        rows = lanes.shape[0]
        if rows == 0 or term.shape != (rows,) or trunc.shape != (rows,) or rew.shape != (rows,):
            return None
        cached = self._flag_columns
        if cached is None or cached[0] is not self._storage._schema:
            columns = [tree.get(k) for k in _FLAG_AND_REWARD]
            if (
                any(type(c) is not np.ndarray or c.ndim != 1 for c in columns)
                or [c.dtype for c in columns[:3]] != _FLAG_DTYPES  # type: ignore[union-attr]
            ):
                return None
            cached = self._flag_columns = (self._storage._schema, columns)
        columns = cached[1]
        if columns[3].dtype is not rew.dtype:  # type: ignore[union-attr]
            return None
        assign = self._storage.plan_row(data, rows, skip=_FLAG_AND_REWARD_SET)
        if assign is None:
            return None
        out = np.empty((3, rows), dtype=np.int64)
        ret = np.empty(rows, dtype=np.float64)
        lane_state = self._lanes
        status = kernels().vector_step(
            lanes,
            term,
            trunc,
            rew,
            lane_state.edges,
            lane_state.table,
            lane_state.ep_return,
            *columns,
            out,
            ret,
        )
        if status != 0:
            return None  # the general path raises the precise error
        slots = out[0]
        for column, value in assign:
            column[slots] = value
        if self._hooks_after_write:
            self._after_write(slots)
        return slots, ret, out[1], out[2]

    def _add_one(self, data: Mapping[str, Any]) -> AddResult:
        # The per-step path: one function, few calls. Anything unusual (first
        # add, a new key, a conversion, an error to report) goes the general way.
        prepared = dict(data)
        term = flag(prepared["terminated"], "terminated")
        trunc = flag(prepared["truncated"], "truncated")
        prepared["terminated"] = term
        prepared["truncated"] = trunc
        done = term or trunc
        prepared["done"] = done
        if self._trims:
            self._trim_obs(prepared, stacked=False)
        rew = prepared["rew"]
        lanes = self._lanes
        assign = self._storage.plan_row(prepared)
        if (
            assign is None
            or lanes.ep_return.ndim != 1
            or not (type(rew) is float or (type(rew) is np.ndarray and rew.shape == ()))
        ):
            return self._add_one_general(prepared, done)
        # lanes.advance_one, inlined
        row = lanes.table[0]
        slot, length, _, count, start = row.tolist()
        cur = slot + 1
        if cur == lanes.total:
            cur = 0
        if length < lanes.total:
            length += 1
        for column, value in assign:
            column[slot] = value
        idx = np.empty(1, dtype=np.int64)
        idx[0] = slot
        ep_start = np.empty(1, dtype=np.int64)
        ep_start[0] = start
        if done:
            total = lanes.ep_return.item(0) + float(rew)
            row[:] = (cur, length, slot, 0, cur)
            lanes.ep_return[0] = 0.0
            result = (idx, np.array([total]), np.array([count + 1]), ep_start)
        else:
            row[:] = (cur, length, slot, count + 1, start)
            lanes.ep_return[0] = lanes.ep_return.item(0) + float(rew)
            result = (idx, _ZERO_F, _ZERO_I, ep_start)
        if self._hooks_after_write:
            self._after_write(idx)
        return result

    def _add_one_general(self, prepared: dict[str, Any], done: bool) -> AddResult:
        rew = prepared["rew"]
        if type(rew) is not float:
            rew = prepared["rew"] = as_leaf(rew, "rew")
            if rew.dtype.kind not in "biuf":
                raise TypeError(f"key 'rew' must be numeric, got dtype {rew.dtype}")
        storage = self._storage
        plan = storage.plan(prepared, None)
        lanes = self._lanes
        rew_rows = np.asarray(rew, dtype=np.float64)[None]
        if rew_rows.ndim > 1:
            lanes.widen_return(rew_rows.shape[1:])
        result = lanes.advance(np.zeros(1, dtype=np.int64), rew_rows, np.array([done]))
        storage.write(plan, int(result[0][0]))
        if self._hooks_after_write:
            self._after_write(result[0])
        if not done:
            result = (result[0], _ZERO_F, _ZERO_I, result[3]) if rew_rows.ndim == 1 else result
        return result

    def _input_mapping(self, batch: Any) -> Mapping[str, Any]:
        if isinstance(batch, Batch):
            data: Mapping[str, Any] = batch.__dict__
        elif isinstance(batch, Mapping):
            data = batch
        else:
            raise TypeError(f"add() takes a Batch or a dict, got {type(batch).__name__}")
        if self._input_required <= data.keys():
            return data
        missing = self._input_required.difference(data.keys())
        if missing:
            raise ValueError(
                f"add() input lacks the required keys {sorted(missing)} "
                f"(needs {sorted(self._input_required)}; 'done' is computed)"
            )
        return data

    def _check_buffer_ids(self, buffer_ids: Any, data: Mapping[str, Any]) -> np.ndarray:
        num = self._lanes.num
        if buffer_ids is None:
            lanes = self._all_lanes
        else:
            lanes = buffer_ids if type(buffer_ids) is np.ndarray else np.asarray(buffer_ids)
            if lanes.ndim != 1 or (lanes.size and lanes.dtype.kind not in "iu"):
                raise ValueError(f"buffer_ids must be a 1-d sequence of ints, got {buffer_ids!r}")
            if lanes.dtype != np.int64:
                lanes = lanes.astype(np.int64)
            if lanes.size == 0:
                raise ValueError("buffer_ids is empty: nothing to add")
            if num == 1 and not (lanes.size == 1 and lanes[0] == 0):
                raise ValueError(
                    f"a {type(self).__name__} has one lane: buffer_ids must be None or [0], "
                    f"got {buffer_ids!r}"
                )
            status = kernels().check_lane_ids(lanes, num)
            if status == 1:
                raise ValueError(f"buffer_ids {lanes.tolist()} out of range [0, {num})")
            if status == 2:
                raise ValueError(f"buffer_ids {lanes.tolist()} name a lane more than once")
        rew = data["rew"]
        rows = rew.shape[0] if type(rew) is np.ndarray and rew.ndim else leading_dim(rew, "rew")
        if rows != lanes.size:
            raise IndexError(
                f"batch has {rows} rows but buffer_ids names {lanes.size} lanes; "
                "they must match one to one"
            )
        return lanes

    def _prepare_rows(
        self, data: Mapping[str, Any], rows: int
    ) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
        prepared = dict(data)
        term = flags(prepared["terminated"], "terminated", rows)
        trunc = flags(prepared["truncated"], "truncated", rows)
        done = term | trunc
        prepared["terminated"], prepared["truncated"], prepared["done"] = term, trunc, done
        if self._trims:
            self._trim_obs(prepared, stacked=True)
        rew = as_leaf(prepared["rew"], "rew")
        if rew.dtype.kind not in "biuf":
            raise TypeError(f"key 'rew' must be numeric, got dtype {rew.dtype}")
        if rew.shape[:1] != (rows,):
            raise ValueError(f"key 'rew' must have {rows} rows, got shape {rew.shape}")
        prepared["rew"] = rew
        return prepared, rew, done

    def _trim_obs(self, prepared: dict[str, Any], stacked: bool) -> None:
        if self._save_only_last_obs:
            for key in ("obs", "obs_next"):
                if key in prepared and (key == "obs" or self._save_obs_next):
                    prepared[key] = last_frame(prepared[key], key, stacked)
        if not self._save_obs_next:
            prepared.pop("obs_next", None)

    def _after_write(self, slots: np.ndarray) -> None:
        """Called with the slots just written (samplers hook in here; call super first)."""
        if self._avail is not None:
            self._mark_available(np.atleast_1d(np.asarray(slots, dtype=np.int64)))

    def _mark_available(self, slots: np.ndarray) -> None:
        assert self._avail is not None
        ok = kernels().stack_available(slots, self.stack_num, *self._nav_args())
        self._avail.mark(slots, ok)

    # -- navigating ---------------------------------------------------------------------------

    def _nav_args(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        lanes = self._lanes
        done = self._storage.tree.get("done")
        if not isinstance(done, np.ndarray):
            done = np.zeros(self.maxsize, dtype=bool)
        return lanes.edges, lanes.table, done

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
        out = kernel(flat, *self._nav_args())
        if arr.ndim == 0:
            return out[0]
        return out.reshape(arr.shape)

    def unfinished_index(self) -> np.ndarray:
        """Slots of the newest transition of every lane whose episode has not ended."""
        lanes = self._lanes
        if "done" not in self._storage:
            return np.zeros(0, dtype=np.int64)
        last = lanes.newest()[lanes.lengths > 0]
        done = self._storage.tree["done"]
        assert isinstance(done, np.ndarray)
        return last[~done[last]]

    def get_buffer_indices(self, start: int, stop: int) -> np.ndarray:
        """Slots from ``start`` up to ``stop`` (exclusive) within one lane, wrapping around.

        ``stop`` may be smaller than ``start`` when the range wraps past the
        lane's end. Raises ValueError when the range leaves its lane, touches
        slots that hold no transition, or contains an episode end before its
        last slot (it is not one episode's range).
        """
        return _indexing.episode_range(self, start, stop)

    # -- reading ------------------------------------------------------------------------------

    def _resolve_index(self, index: Any) -> Any:
        """Validated slots for ``self[index]``/``get``: an int, or an int64 array."""
        return _indexing.resolve(self, index)

    def __getitem__(self, index: str | IndexLike) -> Any:
        """Transitions at ``index`` as a Batch (stacked obs when ``stack_num > 1``).

        A plain buffer reads like a Batch of its ``len(buf)`` rows in storage
        order; a multi-lane buffer is indexed by slot. ``buf[:]`` is every
        stored transition in insertion order; a string gives that column.
        """
        if isinstance(index, str):
            return self._storage.column(index)
        return self._batch_at(self._resolve_index(index))

    def _batch_at(self, slots: Any) -> Batch:
        """The Batch of transitions at already-validated ``slots`` (subclasses add keys)."""
        return _reading.batch_at(self, slots)

    def _stack_slots(self, slots: Any, stack_num: int | None = None) -> np.ndarray:
        """Slots of the frames stacked at ``slots``: shape ``slots.shape + (stack_num,)``."""
        return _reading.stack_slots(self, slots, self.stack_num if stack_num is None else stack_num)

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
        if key not in self._storage:
            if default_value is not None:
                return default_value
            raise KeyError(f"'{key}' is not stored in this buffer")
        n = self.stack_num if stack_num is None else positive_int(stack_num, "stack_num")
        slots = self._resolve_index(np.asarray(index) if isinstance(index, list) else index)
        if n == 1:
            return self._storage.gather(key, slots)
        return self._storage.gather(key, self._stack_slots(slots, n))

    # -- sampling -----------------------------------------------------------------------------

    def sample_indices(self, batch_size: int | None) -> np.ndarray:
        """Slots to sample.

        ``batch_size > 0``: that many, uniformly with replacement; ``None``: every
        stored (sampleable) transition exactly once, in random order; ``0``: all
        of them in insertion order; ``< 0``: none. Empty when nothing can be sampled.
        """
        if batch_size is not None and (
            isinstance(batch_size, bool) or not isinstance(batch_size, int | np.integer)
        ):
            raise TypeError(f"batch_size must be an int or None, got {type(batch_size).__name__}")
        if batch_size is not None and batch_size < 0:
            return np.zeros(0, dtype=np.int64)
        if self._avail is not None:
            if batch_size == 0:
                return self._avail.in_order(self._lanes)
            if batch_size is None:
                return self._permutation(self._avail.in_order(self._lanes))
            return self._avail.draw(self._lanes, self._streams, int(batch_size))
        if batch_size == 0:
            return self._lanes.stored_in_order()
        if batch_size is None:
            return self._permutation(self._lanes.stored_in_order())
        return self._uniform(int(batch_size))

    def _uniform(self, batch_size: int) -> np.ndarray:
        lanes = self._lanes
        if lanes.num == 1:
            n = int(lanes.lengths[0])
            if n == 0:
                return np.zeros(0, dtype=np.int64)
            return self._streams.integers(0, n, batch_size)
        if not lanes.lengths.any():
            return np.zeros(0, dtype=np.int64)
        return self._streams.lanes_then_slots(lanes.lengths, lanes.offset, batch_size)

    def _permutation(self, slots: np.ndarray) -> np.ndarray:
        with self._streams.borrowed(0) as rs:
            return rs.permutation(slots)

    def sample(self, batch_size: int | None) -> tuple[Batch, np.ndarray]:
        """``(batch, indices)``: a sample of transitions and the slots they came from."""
        indices = self.sample_indices(batch_size)
        return self._batch_at(indices), indices

    # -- whole-buffer operations ----------------------------------------------------------------

    def reset(self, keep_statistics: bool = False) -> None:
        """Forget every transition (the columns stay allocated).

        With ``keep_statistics`` the running episode return and length carry on.
        """
        self._lanes.reset(keep_statistics)
        if self._avail is not None:
            self._avail = StackAvailability(self.maxsize, self.stack_num)

    def update(self, buffer: ReplayBuffer) -> np.ndarray:
        """Append every transition of ``buffer`` (in insertion order); return their slots.

        Episode statistics are left as they are. When ``buffer`` holds more
        than ``maxsize`` transitions only the newest ``maxsize`` are kept.
        """
        return _whole.update_from(self, buffer)

    def set_batch(self, batch: Batch) -> None:
        """Make ``batch`` (``maxsize`` rows of reserved keys) the buffer's columns.

        The lane state (pointers, lengths) is not changed; ``done`` is recomputed
        as ``terminated | truncated``.
        """
        _whole.adopt_columns(self, batch)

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
        n, columns = _whole.columns_from_data(
            obs=obs,
            act=act,
            rew=rew,
            terminated=terminated,
            truncated=truncated,
            obs_next=obs_next,
        )
        buf = cls(n, **buffer_kwargs)
        order = ("obs", "act", "rew", "terminated", "truncated", "done", "obs_next")
        buf._storage.replace_tree({k: columns[k] for k in order if k in columns})
        _whole.fill_lane_state(buf, n)
        buf._after_write(np.arange(n))
        return buf

    # -- persistence ----------------------------------------------------------------------------

    def save_hdf5(self, path: str, compression: str | None = None) -> None:
        """Save data, lane pointers, episode statistics and sampler state to an HDF5 file.

        The file is replaced atomically and contains no pickled objects.
        ``compression`` is None, ``"gzip"`` or ``"lzf"``.
        """
        from replaybuf import _hdf5  # h5py is imported on first use

        _hdf5.save(self, path, compression)

    @classmethod
    def load_hdf5(cls, path: str, device: str | None = None) -> Any:
        """Load a buffer saved by :meth:`save_hdf5`; adding continues where it stopped.

        Raises :class:`~replaybuf.BufferFileError` for a missing, damaged or
        foreign file. ``device`` is accepted for compatibility and ignored
        (buffers hold numpy arrays).
        """
        from replaybuf import _hdf5

        return _hdf5.load(cls, path)

    def _persist_config(self) -> dict[str, Any]:
        return {
            "stack_num": self.stack_num,
            "ignore_obs_next": not self._save_obs_next,
            "save_only_last_obs": self._save_only_last_obs,
            "sample_avail": self._sample_avail,
            "random_seed": self._random_seed,
        }

    def _persist_extra(self) -> dict[str, np.ndarray]:
        return {}

    @classmethod
    def _restore(
        cls,
        capacities: np.ndarray,
        config: dict[str, Any],
        lanes: dict[str, np.ndarray],
        tree: dict[str, Any],
        rngs: dict[str, np.ndarray],
        extra: dict[str, np.ndarray],
    ) -> ReplayBuffer:
        """Rebuild a buffer from checked file contents (raises ValueError/KeyError/TypeError)."""
        buf = cls.__new__(cls)
        _whole.restore_into(buf, capacities, config, lanes, tree, rngs, extra)
        return buf

    def _restore_extra(self, config: dict[str, Any], extra: dict[str, np.ndarray]) -> None:
        """Subclass settings and state from a file (nothing for a plain buffer)."""


_ZERO_F = np.zeros(1)
_ZERO_I = np.zeros(1, dtype=np.int64)
_ZERO_F.flags.writeable = False
_ZERO_I.flags.writeable = False
