"""The add path: check the input, plan the column writes, commit, tell the sampler.

Every write of a buffer goes through one compiled commit step
(:func:`replaybuf.core.kernels.commit_rows`, or its one-row entry
``commit_one``): it claims the slots, books the episode statistics, moves
the slots' generations on and, on the per-step paths, writes the flag and
reward columns. Before it, the whole input is checked (``plan``), so a
refused add changes nothing; after it, the planned column assignments run
and the sampler hears about the new slots.

The *fast path* is ``ColumnStorage.row_plan``: for an input layout seen
before it returns the same assignments as the full plan, or None, never
accepting what the plan refuses (a property test holds it to that, with
:attr:`LaneWriter.fast` switched off as the reference). The benchmarks show
it pays on every environment step.

:class:`EpisodeCacheWriter` adds the cached buffer's rule: rows go to cache
lanes, and an episode that ends is copied whole into lane 0.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from replaybuf.batch import Batch
from replaybuf.buffer.config import BufferConfig
from replaybuf.core.journal import Journal
from replaybuf.core.lanes import LaneState
from replaybuf.core.lazy import kernels
from replaybuf.core.rowplan import Plan
from replaybuf.core.storage import ColumnStorage, as_leaf

AddResult = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]

_INT64 = np.dtype(np.int64)
_F64 = np.dtype(np.float64)
_BOOL = np.dtype(bool)
_FLAG_KINDS = frozenset("biu")
# Dtypes the compiled row scatter takes (numba has no float16, strings or objects).
_SCATTER_DTYPES = frozenset(
    np.dtype(t)
    for t in (
        *(bool, np.int8, np.int16, np.int32, np.int64),
        *(np.uint8, np.uint16, np.uint32, np.uint64),
        *(np.float32, np.float64, np.complex64, np.complex128),
    )
)
_FLOAT_SCALARS = frozenset({np.float64, np.float32})
_REQUIRED = frozenset({"obs", "act", "rew", "terminated", "truncated"})
# Reward columns the commit kernels write (numba has no float16 or longdouble arrays).
_KERNEL_REWARDS = frozenset({np.dtype(np.float32), np.dtype(np.float64)})
# A float64 below this in magnitude stays finite in float32 (rounded to nearest);
# from it on it rounds to inf, which the full plan refuses.
_F32_OVERFLOW = float((2 - 2.0**-24) * 2.0**127)
# Written by the commit step itself; "done" is derived there.
_STEP_COLUMNS = ("terminated", "truncated", "done", "rew")
_STEP_SET = frozenset(_STEP_COLUMNS)
_UNKNOWN: Any = object()  # a layout not compiled yet
_NO_BOOL = np.zeros(0, dtype=bool)
_NO_FLOAT = np.zeros(0, dtype=np.float64)
_LANE_0 = np.zeros(1, dtype=np.int64)
_LANE_0.flags.writeable = False
_ZERO_F = np.zeros(1)
_ZERO_I = np.zeros(1, dtype=np.int64)
_ZERO_F.flags.writeable = False
_ZERO_I.flags.writeable = False

Notify = Callable[[np.ndarray], None]


def flag(value: Any, key: str) -> bool:
    """One transition's flag as a bool, or a TypeError/ValueError naming ``key``."""
    kind = type(value)
    if kind is bool:
        return bool(value)
    if kind is np.ndarray and value.dtype is _BOOL and value.shape == ():
        return bool(value)
    arr = as_leaf(value, key)
    if arr.shape != ():
        raise ValueError(f"key '{key}' must be one flag per transition, got shape {arr.shape}")
    if arr.dtype.kind not in _FLAG_KINDS:
        raise TypeError(f"key '{key}' must be a bool, got dtype {arr.dtype}")
    return bool(arr)


def flags(value: Any, key: str, rows: int) -> np.ndarray:
    """``rows`` flags as a bool array, or a TypeError/ValueError naming ``key``."""
    if type(value) is np.ndarray and value.dtype is _BOOL and value.shape == (rows,):
        return value
    arr = as_leaf(value, key)
    if arr.shape != (rows,):
        raise ValueError(f"key '{key}' must have shape ({rows},), got {arr.shape}")
    if arr.dtype.kind not in _FLAG_KINDS:
        raise TypeError(f"key '{key}' must hold bools, got dtype {arr.dtype}")
    return arr.astype(bool, copy=False)


def last_frame(value: Any, key: str, stacked: bool) -> Any:
    """The newest frame of stacked observations (``save_only_last_obs``)."""
    if isinstance(value, Batch | dict):
        items = value.__dict__ if isinstance(value, Batch) else value
        return {k: last_frame(v, f"{key}/{k}", stacked) for k, v in items.items()}
    arr = as_leaf(value, key)
    need = 2 if stacked else 1
    if arr.ndim < need:
        raise ValueError(
            f"key '{key}': save_only_last_obs needs stacked frames, got shape {arr.shape}"
        )
    return arr[:, -1] if stacked else arr[-1]


def _leading_dim(value: Any, key: str) -> int:
    shape = np.shape(value) if not isinstance(value, Batch) else (len(value),)
    if len(shape) == 0:
        raise ValueError(f"key '{key}' needs a leading batch dimension when buffer_ids is given")
    return int(shape[0])


def _one_row(data: Mapping[str, Any]) -> bool:
    """Whether ``data`` is one stacked row: flags of shape ``(1,)``."""
    term = data.get("terminated")
    return term is not None and not isinstance(term, Mapping | Batch) and np.shape(term) == (1,)


def _require(data: Mapping[str, Any]) -> None:
    """ValueError unless ``data`` has the keys every transition needs."""
    if not _REQUIRED <= data.keys():
        missing = sorted(_REQUIRED.difference(data.keys()))
        raise ValueError(
            f"add() input lacks the required keys {missing} "
            f"(needs {sorted(_REQUIRED)}; 'done' is computed)"
        )


def _numeric_reward(value: Any) -> np.ndarray:
    rew = as_leaf(value, "rew")
    if rew.dtype.kind not in "biuf":
        raise TypeError(f"key 'rew' must be numeric, got dtype {rew.dtype}")
    return rew


def _reward_steps(rew: np.ndarray) -> np.ndarray:
    """``rew`` as flat float64, what the episode returns add up; TypeError if it overflows.

    Only a longdouble reward beyond float64 can; the cast ignores ``np.errstate``.
    """
    if rew.dtype == _F64:
        return np.ascontiguousarray(rew).reshape(-1)
    with np.errstate(all="ignore"):
        steps = np.ascontiguousarray(rew, dtype=np.float64).reshape(-1)
    if rew.dtype.kind == "f" and np.isinf(steps).any():
        bad = np.isinf(steps) & np.isfinite(rew.reshape(-1))
        if bad.any():
            raise TypeError(
                f"key 'rew': value {rew.reshape(-1)[np.argmax(bad)].item()!r} overflows float64, "
                "in which episode returns are kept"
            )
    return steps


class LaneWriter:
    """Adds transitions to the lanes of one buffer (see the module docstring).

    Parameters
    ----------
    config:
        The buffer's configuration.
    storage, lanes:
        Its columns and lane state.
    notify:
        Called with the slots of every committed write (the sampler's ``on_write``),
        or None when the sampler does not listen.
    checks:
        Called with every add's input before anything else (transforms' ``check_add``).
    reserved:
        Keys the sampler adds to sampled batches, which an add may not store.
    """

    def __init__(
        self,
        config: BufferConfig,
        storage: ColumnStorage,
        lanes: LaneState,
        notify: Notify | None,
        checks: list[Callable[[Mapping[str, Any]], None]],
        reserved: frozenset[str] = frozenset(),
    ) -> None:
        self.storage = storage
        self.reserved = reserved
        self.lanes = lanes
        self.notify = notify
        self.checks = checks
        self.rows_per_lane = config.rows_per_lane
        self.save_obs_next = not config.ignore_obs_next
        self.save_only_last_obs = config.save_only_last_obs
        self.trims = config.save_only_last_obs or config.ignore_obs_next
        self.all_lanes = np.arange(lanes.num, dtype=np.int64)
        self.all_lanes.flags.writeable = False
        # The fast path (row_plan, step columns written by the commit kernel); the
        # property tests switch it off to compare against the general plan.
        self.fast = True
        # As of the storage version _version: the [terminated, truncated, done, rew]
        # columns (None: not in the kernel's layout) and the compiled fast checks by
        # input layout (None: never fast).
        self._version = -1
        self._step_columns: list[np.ndarray] | None = None
        # |rew| a one-transition fast add may write into a float32 reward column (None: float64).
        self._rew_limit: float | None = None
        self._plans: dict[Any, Plan | None] = {}
        # The kernels, once loaded.
        self._commit_one: Callable[..., float] | None = None
        self._scatter: Callable[..., None] | None = None
        # The undo journal of a buffer whose arrays outlive its process (None in RAM):
        # told the slots before every write to them.
        self.journal: Journal | None = None

    # -- entry --------------------------------------------------------------------------------

    def add(self, data: Mapping[str, Any], buffer_ids: Any) -> AddResult:
        """Add one transition (``buffer_ids`` None, one-transition layout) or one row per lane."""
        if not self.lanes.total:
            raise ValueError("this buffer has size 0: it cannot hold a transition")
        if self.checks:
            for check in self.checks:
                check(data)
        if buffer_ids is None and not self.rows_per_lane:
            if self.fast:
                result = self._add_one_fast(data)
                if result is not None:
                    return result
            if _one_row(data):
                # A batch of one stacked row (flags of shape (1,)) without buffer_ids:
                # the reference stores it, so take it as buffer_ids=[0] does.
                _require(data)
                return self._add_rows(data, self.check_ids(_LANE_0, data))
            return self.add_one(data)
        if self.fast:
            result = self._add_rows_fast(data, buffer_ids)
            if result is not None:
                return result
        _require(data)
        return self._add_rows(data, self.check_ids(buffer_ids, data))

    # -- one transition -----------------------------------------------------------------------

    def _add_one_fast(self, data: Mapping[str, Any]) -> AddResult | None:
        """The per-step path of a one-transition add, or None to take the general one.

        Taken for bool flags and a float reward when every other value fits its
        column as it is (``row_plan``); the step columns are written by the
        commit kernel.
        """
        term, trunc, rew = data.get("terminated"), data.get("truncated"), data.get("rew")
        if type(term) is not bool:
            if type(term) is not np.bool_ and (
                type(term) is not np.ndarray or term.dtype is not _BOOL or term.shape
            ):
                return None
            term = bool(term)
        if type(trunc) is not bool:
            if type(trunc) is not np.bool_ and (
                type(trunc) is not np.ndarray or trunc.dtype is not _BOOL or trunc.shape
            ):
                return None
            trunc = bool(trunc)
        if type(rew) is not float:
            if isinstance(rew, np.floating) and type(rew) in _FLOAT_SCALARS:
                rew = float(rew)  # NumPy's float64/float32 scalars (what env.step often gives)
            elif (
                type(rew) is not np.ndarray
                or rew.shape
                or rew.dtype.kind != "f"
                or rew.dtype.itemsize > 8
            ):
                return None
            else:
                rew = float(rew)
        if self.trims:
            if self.save_only_last_obs:
                return None
            data = _without_obs_next(data)  # ignore_obs_next: all there is to trim
        if self._version != self.storage.version:
            self._refresh()
        step = self._step_columns
        if step is None:
            return None
        limit = self._rew_limit
        if limit is not None and not -limit < rew < limit:
            return None  # overflows the float32 column (refused), or NaN: the full plan
        keys = tuple(data)
        plan = self._plans.get(keys, _UNKNOWN)
        if plan is _UNKNOWN:
            plan = self._compile(keys, keys, None)
        assign = None if plan is None else plan(data)
        if assign is None:
            return None
        commit = self._commit_one
        if commit is None:
            commit = self._commit_one = kernels().commit_one
        lanes = self.lanes
        if self.journal is not None:
            self.journal.touch(self.journal.next_slots(_LANE_0), 1)
        out = np.empty((3, 1), dtype=np.int64)
        ret = commit(
            0, term, trunc, rew, lanes.edges, lanes.table, lanes.returns, lanes.clocked,
            *step, out,
        )  # fmt: skip
        slots = out[0]
        slot = out.item(0)
        for column, value in assign:
            column[slot] = value
        if self.notify is not None:
            self.notify(slots)
        if term or trunc:
            return slots, np.array([ret]), out[1], out[2]
        return slots, _ZERO_F, _ZERO_I, out[2]

    def add_one(self, data: Mapping[str, Any]) -> AddResult:
        """One unstacked transition into lane 0 (the general path)."""
        _require(data)
        term = flag(data["terminated"], "terminated")
        trunc = flag(data["truncated"], "truncated")
        prepared = dict(data)
        prepared["terminated"], prepared["truncated"] = term, trunc
        prepared["done"] = done = term or trunc
        if self.trims:
            self._trim(prepared, stacked=False)
        rew_arr = prepared["rew"] = _numeric_reward(prepared["rew"])
        steps = _reward_steps(rew_arr)
        self._check_reserved(prepared)
        plan = self.storage.plan(prepared, None)
        self.lanes.set_reward_shape(rew_arr.shape)
        slots, ret, ep_len, ep_start = self.commit(
            _LANE_0, np.array([term]), np.array([trunc]), steps, book=True
        )
        self.storage.write(plan, int(slots[0]))
        if self.notify is not None:
            self.notify(slots)
        if not done and not self.lanes.rew_shape:
            return slots, _ZERO_F, _ZERO_I, ep_start
        return slots, ret, ep_len, ep_start

    # -- rows ---------------------------------------------------------------------------------

    def end_episodes(self, buffer_ids: Any) -> np.ndarray:
        """End each lane's running episode as truncated; the slot marked, or -1, per lane.

        The newest stored transition of a lane whose episode goes on gets
        ``truncated = done = True`` and the lane's running episode is closed,
        so the next add starts a new one.
        """
        lanes = self.all_lanes if buffer_ids is None else self._ids(buffer_ids, "a lane")
        return self._end(lanes)

    def _ids(self, buffer_ids: Any, what: str, num: int | None = None) -> np.ndarray:
        """``buffer_ids`` as distinct ints in ``[0, num)`` (default: the lanes)."""
        num = self.lanes.num if num is None else num
        given = np.asarray(buffer_ids)
        if given.ndim != 1 or (given.size and given.dtype.kind not in "iu"):
            raise ValueError(f"buffer_ids must be a 1-d sequence of ints, got {buffer_ids!r}")
        ids = given.astype(np.int64)
        status = kernels().check_lane_ids(ids, num) if ids.size else 0
        if status == 1:
            raise ValueError(f"buffer_ids {given.tolist()} out of range [0, {num})")
        if status == 2:
            raise ValueError(f"buffer_ids {given.tolist()} name {what} more than once")
        return ids

    def _end(self, lanes: np.ndarray) -> np.ndarray:
        state = self.lanes
        tree = self.storage.tree
        done, trunc = tree.get("done"), tree.get("truncated")
        marked = np.full(lanes.size, -1, dtype=np.int64)
        if self.journal is not None:
            stored = lanes[state.lengths[lanes] > 0]
            self.journal.touch(state.offset[stored] + state.last[stored], 0)
        for k, j in enumerate(lanes.tolist()):
            if state.lengths[j] and isinstance(done, np.ndarray):
                slot = int(state.offset[j] + state.last[j])
                if not done[slot]:
                    done[slot] = True
                    trunc[slot] = True  # type: ignore[index,assignment]
                    marked[k] = slot
            state.ep_len[j] = 0
            state.returns[j] = 0.0
            state.ep_start[j] = state.cursor[j]
        return marked

    def check_ids(self, buffer_ids: Any, data: Mapping[str, Any]) -> np.ndarray:
        """``buffer_ids`` as distinct lane ids in range, one per row of ``data``."""
        num = self.lanes.num
        if buffer_ids is None:
            lanes = self.all_lanes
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
                    f"a buffer with one lane takes buffer_ids None or [0], got {buffer_ids!r}"
                )
            status = kernels().check_lane_ids(lanes, num)
            if status == 1:
                raise ValueError(f"buffer_ids {lanes.tolist()} out of range [0, {num})")
            if status == 2:
                raise ValueError(f"buffer_ids {lanes.tolist()} name a lane more than once")
        rew = data["rew"]
        rows = rew.shape[0] if type(rew) is np.ndarray and rew.ndim else _leading_dim(rew, "rew")
        if rows != lanes.size:
            raise IndexError(
                f"batch has {rows} rows but buffer_ids names {lanes.size} lanes; "
                "they must match one to one"
            )
        return lanes

    def _add_rows_fast(self, data: Mapping[str, Any], buffer_ids: Any) -> AddResult | None:
        """The per-step path of a many-row add, or None to take the general one.

        Taken when flags and rewards arrive as bool/float arrays of one row per
        lane in the step columns' dtypes: the id check, the bookkeeping and those
        columns are then one kernel call.
        """
        lanes = self.all_lanes if buffer_ids is None else buffer_ids
        term, trunc, rew = data.get("terminated"), data.get("truncated"), data.get("rew")
        if (
            type(lanes) is not np.ndarray
            or lanes.dtype is not _INT64
            or lanes.ndim != 1
            or self.save_only_last_obs
            or type(term) is not np.ndarray
            or type(trunc) is not np.ndarray
            or type(rew) is not np.ndarray
            or term.dtype is not _BOOL
            or trunc.dtype is not _BOOL
        ):
            return None
        rows = lanes.shape[0]
        if rows == 0 or term.shape != (rows,) or trunc.shape != (rows,) or rew.shape != (rows,):
            return None
        if self.trims:
            data = _without_obs_next(data)  # ignore_obs_next: all there is to trim
        if self._version != self.storage.version:
            self._refresh()
        step = self._step_columns
        if step is None or step[3].dtype is not rew.dtype:
            return None
        layout = (tuple(data), rows)
        plan = self._plans.get(layout, _UNKNOWN)
        if plan is _UNKNOWN:
            plan = self._compile(layout, layout[0], rows)
        assign = None if plan is None else plan(data)
        if assign is None:
            return None
        state = self.lanes
        if self.journal is not None:
            self.journal.touch(self.journal.next_slots(lanes), rows)
        out = np.empty((3, rows), dtype=np.int64)
        ret = np.empty(rows, dtype=np.float64)
        status = kernels().commit_rows(
            lanes, term, trunc, rew, True, True, state.edges, state.table, state.returns,
            state.clocked, *step, out, ret,
        )  # fmt: skip
        if status != 0:
            return None  # the general path raises the precise error
        slots = out[0]
        scatter = self._scatter
        if scatter is None:
            scatter = self._scatter = kernels().scatter_rows
        for column, value in assign:
            if (
                column.ndim > 1
                and value.dtype is column.dtype
                and type(value) is np.ndarray
                and column.dtype in _SCATTER_DTYPES
            ):
                scatter(column, slots, value)
            else:
                column[slots] = value
        if self.notify is not None:
            self.notify(slots)
        return slots, ret, out[1], out[2]

    def _add_rows(self, data: Mapping[str, Any], lanes: np.ndarray) -> AddResult:
        rows = lanes.shape[0]
        prepared = dict(data)
        term = flags(prepared["terminated"], "terminated", rows)
        trunc = flags(prepared["truncated"], "truncated", rows)
        prepared["terminated"], prepared["truncated"] = term, trunc
        prepared["done"] = term | trunc
        if self.trims:
            self._trim(prepared, stacked=True)
        rew = prepared["rew"] = _numeric_reward(prepared["rew"])
        if rew.shape[:1] != (rows,):
            raise ValueError(f"key 'rew' must have {rows} rows, got shape {rew.shape}")
        steps = _reward_steps(rew)
        self._check_reserved(prepared)
        plan = self.storage.plan(prepared, rows)
        self.lanes.set_reward_shape(rew.shape[1:])
        slots, ret, ep_len, ep_start = self.commit(lanes, term, trunc, steps, True)
        self.storage.write(plan, slots)
        if self.notify is not None:
            self.notify(slots)
        return slots, ret, ep_len, ep_start

    # -- the commit step ------------------------------------------------------------------------

    def commit(
        self,
        lanes: np.ndarray,
        term: np.ndarray,
        trunc: np.ndarray,
        rew: np.ndarray,
        book: bool,
    ) -> AddResult:
        """Claim a slot in ``lanes[r]`` for each row (ids already checked); see commit_rows."""
        state = self.lanes
        rows = lanes.shape[0]
        if self.journal is not None:
            self.journal.touch(self.journal.next_slots(lanes), rows if book else 0)
        out = np.empty((3, rows), dtype=np.int64)
        k = state.returns.shape[1]
        ret = np.empty(rows * k, dtype=np.float64)
        kernels().commit_rows(
            lanes, term, trunc, rew, False, book, state.edges, state.table, state.returns,
            state.clocked, _NO_BOOL, _NO_BOOL, _NO_BOOL, _NO_FLOAT, out, ret,
        )  # fmt: skip
        shape = state.rew_shape
        return out[0], ret.reshape((rows, *shape)) if shape else ret, out[1], out[2]

    def append(self, lane: int, prepared: Mapping[str, Any], count: int) -> np.ndarray:
        """Write ``count`` stacked rows (all of ``prepared``) to the end of ``lane``, in order,
        without booking episode statistics (``update``, cache commits); return their slots."""
        plan = self.storage.plan(prepared, count)
        lanes = np.full(count, lane, dtype=np.int64)
        slots = self.commit(lanes, _NO_BOOL, _NO_BOOL, _NO_FLOAT, book=False)[0]
        self.storage.write(plan, slots)
        if self.notify is not None:
            self.notify(slots)
        return slots

    def _compile(self, layout: Any, keys: tuple[str, ...], rows: int | None) -> Plan | None:
        if len(self._plans) > 64:  # inputs of ever new layouts: keep the cache small
            self._plans.clear()
        plan = self._plans[layout] = self.storage.row_plan(keys, rows, _STEP_SET)
        return plan

    def _refresh(self) -> None:
        """The columns changed: find the step columns again and forget the compiled checks."""
        storage = self.storage
        columns = [storage.tree.get(k) for k in _STEP_COLUMNS]
        ok = (
            all(type(c) is np.ndarray and c.ndim == 1 for c in columns)
            and all(c.dtype is _BOOL for c in columns[:3])  # type: ignore[union-attr]
            and columns[3].dtype in _KERNEL_REWARDS  # type: ignore[union-attr]
        )
        self._step_columns = columns if ok else None  # type: ignore[assignment]
        rew_column = columns[3]
        narrow = ok and rew_column.dtype != _F64  # type: ignore[union-attr]
        self._rew_limit = _F32_OVERFLOW if narrow else None
        self._plans.clear()
        self._version = storage.version

    def _check_reserved(self, prepared: Mapping[str, Any]) -> None:
        taken = self.reserved.intersection(prepared)
        if taken:
            raise ValueError(
                f"keys {sorted(taken)} are reserved: this buffer's sampler puts them in every "
                "sampled batch (a prioritized buffer's importance weights); store it under "
                "another name"
            )

    def _trim(self, prepared: dict[str, Any], stacked: bool) -> None:
        if self.save_only_last_obs:
            for key in ("obs", "obs_next"):
                if key in prepared and (key == "obs" or self.save_obs_next):
                    prepared[key] = last_frame(prepared[key], key, stacked)
        if not self.save_obs_next:
            prepared.pop("obs_next", None)


def _without_obs_next(data: Mapping[str, Any]) -> Mapping[str, Any]:
    """``data`` without ``obs_next`` (a buffer that ignores it stores none, as ``_trim``)."""
    if "obs_next" not in data:
        return data
    return {k: v for k, v in data.items() if k != "obs_next"}


class EpisodeCacheWriter(LaneWriter):
    """Rows go to cache lanes ``1 ..``; an ended episode is copied whole into lane 0.

    ``add`` takes cache ids ``0 .. n-1``. For a row that ends an episode the
    returned slot and start are those of the committed copy in lane 0 (``-1``
    if nothing was committed).
    """

    def __init__(
        self,
        config: BufferConfig,
        storage: ColumnStorage,
        lanes: LaneState,
        notify: Notify | None,
        checks: list[Callable[[Mapping[str, Any]], None]],
        remove: Notify,
        reserved: frozenset[str] = frozenset(),
    ) -> None:
        super().__init__(config, storage, lanes, notify, checks, reserved)
        self.remove = remove
        self.caches = self.lanes.num - 1

    def add(self, data: Mapping[str, Any], buffer_ids: Any) -> AddResult:
        # Every check of the ids happens here, on the caller's cache ids 0 .. n-1:
        # the lanes they map to (1 .. n) never show in an error.
        num = self.caches
        if buffer_ids is None:
            caches = np.arange(num, dtype=np.int64)
        else:
            given = np.asarray(buffer_ids)
            if given.ndim != 1 or given.size == 0 or given.dtype.kind not in "iu":
                raise ValueError(
                    f"buffer_ids must be a non-empty 1-d sequence of ints: {buffer_ids!r}"
                )
            if given.min() < 0 or given.max() >= num:
                raise ValueError(f"buffer_ids {given.tolist()} out of range [0, {num})")
            caches = given.astype(np.int64)
            if kernels().check_lane_ids(caches, num) != 0:
                raise ValueError(f"buffer_ids {given.tolist()} name a cache more than once")
        if "rew" in data:
            rew = data["rew"]
            rows = rew.shape[0] if type(rew) is np.ndarray and rew.ndim else None
            if rows is None:
                rows = _leading_dim(rew, "rew")
            if rows != caches.size:
                raise IndexError(
                    f"batch has {rows} rows but buffer_ids {caches.tolist()} names "
                    f"{caches.size} caches; they must match one to one"
                )
        idx, ep_rew, ep_len, ep_start = super().add(data, caches + 1)
        done = self.storage.tree["done"]
        assert isinstance(done, np.ndarray)
        for row in np.flatnonzero(done[idx]):
            moved = self._commit_episode(int(caches[row]) + 1)
            idx[row] = moved[-1] if moved.size else -1
            ep_start[row] = moved[0] if moved.size else -1
        return idx, ep_rew, ep_len, ep_start

    def end_episodes(self, buffer_ids: Any) -> np.ndarray:
        """As for any lanes, on cache ids; an ended cache episode is committed to lane 0.

        Returns, per cache, the slot of the committed episode's last transition
        in lane 0, or -1.
        """
        if buffer_ids is None:
            caches = np.arange(self.caches, dtype=np.int64)
        else:
            caches = self._ids(buffer_ids, "a cache", self.caches)
        marked = self._end(caches + 1)
        for k in np.flatnonzero(marked >= 0):
            moved = self._commit_episode(int(caches[k]) + 1)
            marked[k] = moved[-1] if moved.size else -1
        return marked

    def _commit_episode(self, lane: int) -> np.ndarray:
        """Copy cache ``lane``'s transitions to the end of lane 0; empty the cache."""
        lanes = self.lanes
        order = lanes.lane_order(lane)[-int(lanes.capacity[0]) :]
        rows = {key: self.storage.gather(key, order) for key in self.storage.keys()}
        dest = self.append(0, rows, order.size)
        cache = lanes.lane_order(lane)
        if self.journal is not None:
            self.journal.touch(cache, 0)
        lanes.table[lane] = 0
        lanes.returns[lane] = 0.0
        lanes.bump(cache)
        self.storage.clear_rows(int(lanes.edges[lane]), int(lanes.edges[lane + 1]))
        self.remove(cache)
        return dest
