"""The add path: check the input, commit it in one compiled call, tell the sampler.

Every write of a buffer goes through the compiled commit
(:mod:`replaybuf.core.commit_kernels`): it journals what it overwrites
(file backings), claims the slots, books the episode statistics, stamps the
slots' generations and enters the new slots into the sampler's tree, in
one call.

An add takes one of two paths:

- the *compiled path*, for an input whose layout (:mod:`replaybuf.buffer.layouts`)
  was planned before: a generated extractor checks the values' types
  and hands them to a commit specialised for them, which checks shapes and
  ranges, writes every column and returns; it never accepts what the
  planning path refuses (a property test holds it to that, with
  :attr:`LaneWriter.fast` switched off as the reference);
- the *planning path*, for everything else (the first adds of a layout, a
  new key, a dtype to convert, an error to explain): the whole input is
  checked (``ColumnStorage.plan``), so a refused add changes nothing, then
  the commit claims the slots and the planned column assignments run.

:class:`EpisodeCacheWriter` adds the cached buffer's rule: rows go to cache
lanes, and an episode that ends is copied whole into lane 0.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from types import ModuleType
from typing import Any

import numpy as np

from replaybuf.batch import Batch
from replaybuf.buffer.config import BufferConfig
from replaybuf.buffer.layouts import Layout, learn
from replaybuf.core import commit
from replaybuf.core.commit import Descriptor, LockFields, TreeHook, describe
from replaybuf.core.compressed import CompressedColumn
from replaybuf.core.journal import Journal
from replaybuf.core.lanes import LaneState
from replaybuf.core.lazy import kernels
from replaybuf.core.storage import ColumnStorage, NewColumn, WritePlan, as_leaf

AddResult = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]

_INT64 = np.dtype(np.int64)
_F64 = np.dtype(np.float64)
_BOOL = np.dtype(bool)
_FLAG_KINDS = frozenset("biu")
_REQUIRED = frozenset({"obs", "act", "rew", "terminated", "truncated"})
# Written by the commit itself; "done" is derived there.
_STEP_COLUMNS = ("terminated", "truncated", "done", "rew")
# Statuses of the commit kernels (replaybuf.core.commit_kernels).
GROW, BAD_LEAF = 2, 3
_NO_BOOL = np.zeros(0, dtype=bool)
_NO_FLOAT = np.zeros(0, dtype=np.float64)
_LANE_0 = np.zeros(1, dtype=np.int64)
_LANE_0.flags.writeable = False
_ZERO_F = np.zeros(1)
_ZERO_I = np.zeros(1, dtype=np.int64)
_ZERO_F.flags.writeable = False
_ZERO_I.flags.writeable = False
_ONE = (3, 1)
_empty = np.empty


def commit_kernels() -> ModuleType:
    """:mod:`replaybuf.core.commit_kernels` (imported on first use)."""
    return commit.kernels()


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
    """``rows`` flags as a bool array, or a TypeError/ValueError naming ``key``.

    Flags of shape ``(rows, 1, ..., 1)`` (a stacked row whose flags were
    ``(1,)``) are one flag per row, as the reference stores them.
    """
    if type(value) is np.ndarray and value.dtype is _BOOL and value.shape == (rows,):
        return value
    arr = as_leaf(value, key)
    if arr.ndim > 1 and arr.shape[:1] == (rows,) and all(n == 1 for n in arr.shape[1:]):
        arr = arr.reshape(rows)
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
        raise ValueError(
            f"key '{key}' holds one value, but this call takes rows (one per lane named by "
            "buffer_ids, every lane when there are none, or one per step for extend): give "
            f"'{key}' and every other key a leading dimension"
        )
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
    hook:
        The sampler's :meth:`~replaybuf.sampling.base.Sampler.write_hook`: the
        tree new slots enter (in the commit) and what else hears of written
        slots (called after it), either None.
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
        hook: tuple[TreeHook | None, Notify | None],
        checks: list[Callable[[Mapping[str, Any]], None]],
        reserved: frozenset[str] = frozenset(),
    ) -> None:
        self.storage = storage
        # None for a read-only lane view (which never writes).
        self.backing: Any = getattr(storage, "backing", None)
        self.reserved = reserved
        self.lanes = lanes
        self.tree, self.notify = hook
        self.checks = checks
        self.rows_per_lane = config.rows_per_lane
        self.save_obs_next = not config.ignore_obs_next
        self.save_only_last_obs = config.save_only_last_obs
        self.trims = config.save_only_last_obs or config.ignore_obs_next
        self._skip = frozenset() if self.save_obs_next else frozenset({"obs_next"})
        self.all_lanes = np.arange(lanes.num, dtype=np.int64)
        self.all_lanes.flags.writeable = False
        # The compiled path; the property tests switch it off (the fast property) to
        # compare against the planning path.
        self._fast = True
        # Layouts by input keys, one table per lane mode (one transition / rows), as of
        # the storage version _version.
        self._one: dict[Any, Any] = {}
        self._rows: dict[Any, Any] = {}
        self._version = -1
        self._base: Descriptor | None = None
        # Output arrays add_arranged reuses, by row count.
        self._scratch: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        # The undo journal of a buffer whose arrays outlive its process (None in RAM).
        self.journal: Journal | None = None

    @property
    def fast(self) -> bool:
        """Whether adds may take the compiled path (False: the planning path only)."""
        return self._fast

    @fast.setter
    def fast(self, value: bool) -> None:
        self._fast = bool(value)
        if not value:
            self._forget_layouts()  # layouts learned so far would still be taken

    # -- entry --------------------------------------------------------------------------------

    def add(self, data: Mapping[str, Any], buffer_ids: Any) -> AddResult:
        """Add one transition (``buffer_ids`` None, one-transition layout) or one row per lane."""
        if self.checks:
            for check in self.checks:
                check(data)
        if self._version != self.storage.version:
            self._forget_layouts()
        if buffer_ids is None and not self.rows_per_lane:
            layout = self._one.get(tuple(data))
            if layout is not None and layout.ready:
                # The compiled path, inline: it runs on every environment step.
                args = layout.extract(data)
                if args is not None:
                    desc = layout.desc
                    if desc is None or desc.epoch != self.backing.array_epoch:
                        desc = self._describe(layout)
                    out = _empty(_ONE, _INT64)
                    try:
                        ret = layout.entry(desc.array, out, *args)
                    except (TypeError, OverflowError):  # types not compiled (or a huge int)
                        ret = None
                    if ret is not None:
                        if out.item(0) >= 0:
                            slots = out[0]
                            if self.notify is not None:
                                self.notify(slots)
                            if ret != 0.0 or out.item(1):
                                return slots, np.array([ret]), out[1], out[2]
                            return slots, _ZERO_F, _ZERO_I, out[2]
                        if out.item(0) == -GROW:
                            self._grow(1)
                            return self.add(data, buffer_ids)
            if not self.lanes.total:
                raise ValueError("this buffer has size 0: it cannot hold a transition")
            if _one_row(data):
                # A batch of one stacked row (flags of shape (1,)) without buffer_ids:
                # the reference stores it, so take it as buffer_ids=[0] does.
                _require(data)
                return self._add_rows(data, self.check_ids(_LANE_0, data))
            return self.add_one(data)
        layout = self._rows.get(tuple(data))
        if layout is not None and layout.ready:
            result = self._add_rows_compiled(layout, data, buffer_ids)
            if result is not None:
                return result
        if not self.lanes.total:
            raise ValueError("this buffer has size 0: it cannot hold a transition")
        _require(data)
        return self._add_rows(data, self.check_ids(buffer_ids, data))

    # -- the compiled path ----------------------------------------------------------------------

    def _add_rows_compiled(
        self, layout: Layout, data: Mapping[str, Any], buffer_ids: Any
    ) -> AddResult | None:
        """One row per lane through the compiled commit, or None for the planning path."""
        if buffer_ids is None:
            lanes = self.all_lanes
        elif type(buffer_ids) is np.ndarray and buffer_ids.dtype is _INT64:
            lanes = buffer_ids
        else:
            lanes = np.asarray(buffer_ids)
            if lanes.dtype is not _INT64:
                return None
        args = layout.extract(data)
        if args is None:
            return None
        desc = layout.desc
        if desc is None or desc.epoch != self.backing.array_epoch:
            desc = self._describe(layout)
        rows = lanes.shape[0] if lanes.ndim == 1 else 0
        out = _empty((3, rows), _INT64)
        ret = _empty(rows, _F64)
        try:
            status = layout.entry(desc.array, out, ret, lanes, *args)
        except (TypeError, OverflowError):
            return None
        if status != 0:
            if status != GROW:
                return None
            self._grow(rows)
            return self._add_rows_compiled(layout, data, buffer_ids)
        slots = out[0]
        if self.notify is not None:
            self.notify(slots)
        return slots, ret, out[1], out[2]

    def add_arranged(
        self, keys: tuple[str, ...], lanes: np.ndarray, args: tuple[Any, ...]
    ) -> np.ndarray:
        """One row per lane ``lanes[r]``, its values already in the compiled commit's order;
        the slots written (an array this writer reuses: read it before the next call).

        For callers that build the same arrays every step (the SB3 adapter):
        ``args`` is ``(terminated, truncated, rew, *values)``, the values being
        those of ``keys`` (the input's keys, in order) but the step keys. The
        compiled commit takes them as they are once the layout of ``keys`` is
        compiled; until then, and whenever it refuses them, they go to
        :meth:`add` as the dict they stand for, which checks and explains.
        """
        layout = self._rows.get(keys) if self._version == self.storage.version else None
        if layout is not None and layout.ready and not self.checks:
            desc = layout.desc
            if desc is None or desc.epoch != self.backing.array_epoch:
                desc = self._describe(layout)
            rows = lanes.shape[0]
            scratch = self._scratch.get(rows)
            if scratch is None:
                scratch = self._scratch[rows] = (_empty((3, rows), _INT64), _empty(rows, _F64))
            out, ret = scratch
            try:
                status = layout.entry(desc.array, out, ret, lanes, *args)
            except (TypeError, OverflowError):
                status = -1
            if status == 0:
                slots = out[0]
                if self.notify is not None:
                    self.notify(slots.copy())
                return slots
            if status == GROW:
                self._grow(rows)
                return self.add_arranged(keys, lanes, args)
        values = iter(args[3:])
        steps = {"terminated": args[0], "truncated": args[1], "rew": args[2]}
        data = {k: steps[k] if k in steps else next(values) for k in keys}
        return self.add(data, lanes)[0]

    def _describe(self, layout: Layout, lock: LockFields | None = None) -> Descriptor:
        step = [self.storage.tree[k] for k in _STEP_COLUMNS]
        journal = None if self.journal is None else self.journal.arrays()
        epoch = self.backing.array_epoch  # after the journal made what it needed
        desc = describe(self.lanes, step, layout.columns, journal, self.tree, epoch, lock)  # type: ignore[arg-type]
        if lock is None:
            layout.desc = desc
        else:
            layout.desc_locking = desc
        return desc

    def add_locking(self, data: Mapping[str, Any], buffer_ids: Any, lock: LockFields) -> Any:
        """The compiled path of :meth:`add`, the commit taking the cross-process lock itself
        (``lock``; the caller holds the buffer's thread lock only); None when it cannot
        (a layout not compiled, a value it refuses, another process's changes to sync):
        the caller then takes the lock and :meth:`add`."""
        if self.checks or self.notify is not None or self._version != self.storage.version:
            return None
        if buffer_ids is None and not self.rows_per_lane:
            layout = self._one.get(tuple(data))
            one = True
        else:
            layout = self._rows.get(tuple(data))
            one = False
        if layout is None or not layout.ready:
            return None
        args = layout.extract(data)
        if args is None:
            return None
        desc = layout.desc_locking
        if (
            desc is None
            or desc.epoch != self.backing.array_epoch
            or desc.lock_fd != lock.fd
            or desc.lock_epoch != lock.epoch
        ):
            desc = self._describe(layout, lock)
            desc.lock_fd, desc.lock_epoch = lock.fd, lock.epoch
        if one:
            out = _empty(_ONE, _INT64)
            try:
                ret = layout.entry(desc.array, out, *args)
            except (TypeError, OverflowError):
                return None
            if out.item(0) < 0:
                return None
            if ret != 0.0 or out.item(1):
                return out[0], np.array([ret]), out[1], out[2]
            return out[0], _ZERO_F, _ZERO_I, out[2]
        if buffer_ids is None:
            lanes = self.all_lanes
        elif type(buffer_ids) is np.ndarray and buffer_ids.dtype is _INT64:
            lanes = buffer_ids
        else:
            lanes = np.asarray(buffer_ids)
            if lanes.dtype is not _INT64 or lanes.ndim != 1:
                return None
        rows = lanes.shape[0]
        out = _empty((3, rows), _INT64)
        ret_rows = _empty(rows, _F64)
        try:
            status = layout.entry(desc.array, out, ret_rows, lanes, *args)
        except (TypeError, OverflowError):
            return None
        if status != 0:
            return None
        return out[0], ret_rows, out[1], out[2]

    def _forget_layouts(self) -> None:
        self._one.clear()
        self._rows.clear()
        self._version = self.storage.version

    def _learn(self, table: dict[Any, Any], data: Mapping[str, Any], head: tuple[Any, ...]) -> None:
        """A planning-path add of ``data`` went in: count its layout, compile when due."""
        if not self._fast or self.save_only_last_obs:
            return
        if self._version != self.storage.version:
            self._forget_layouts()
        learn(
            table,
            tuple(data),
            data,
            self.storage.tree,
            self.storage.leaf_count,
            table is self._one,
            self._skip,
            head,
        )

    # -- one transition -----------------------------------------------------------------------

    def add_one(self, data: Mapping[str, Any]) -> AddResult:
        """One unstacked transition into lane 0 (the planning path)."""
        _require(data)
        term = flag(data["terminated"], "terminated")
        trunc = flag(data["truncated"], "truncated")
        prepared = _nested_rows(data)
        prepared["terminated"], prepared["truncated"] = term, trunc
        prepared["done"] = done = term or trunc
        if self.trims:
            self._trim(prepared, stacked=False)
        rew_arr = prepared["rew"] = _numeric_reward(prepared["rew"])
        steps = _reward_steps(rew_arr)
        self._check_reserved(prepared)
        plan = self.storage.plan(prepared, None)
        self._place(plan, _LANE_0)
        self.lanes.set_reward_shape(rew_arr.shape)
        slots, ret, ep_len, ep_start = self.commit(
            _LANE_0, np.array([term]), np.array([trunc]), steps, book=True
        )
        self.storage.write(plan, int(slots[0]))
        if self.notify is not None:
            self.notify(slots)
        self._learn(self._one, data, ())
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
            raise IndexError(f"buffer_ids {given.tolist()} out of range [0, {num})")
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
            self.keep(state.offset[stored] + state.last[stored], 0)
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
            if num == 1 and lanes.size == 1 and lanes[0] != 0:
                raise IndexError(
                    f"a buffer with one lane takes buffer_ids None or [0], got {buffer_ids!r}"
                )
            if num == 1 and lanes.size != 1:
                raise ValueError(
                    f"a buffer with one lane takes buffer_ids None or [0], got {buffer_ids!r}"
                )
            status = kernels().check_lane_ids(lanes, num)
            if status == 1:
                raise IndexError(f"buffer_ids {lanes.tolist()} out of range [0, {num})")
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

    def _prepare_rows(self, data: Mapping[str, Any], rows: int) -> _Rows:
        """Check ``rows`` stacked steps whole (the planning path): nothing changes here."""
        prepared = _nested_rows(data)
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
        return _Rows(prepared, term, trunc, rew.shape[1:], steps, plan)

    def _add_rows(self, data: Mapping[str, Any], lanes: np.ndarray) -> AddResult:
        p = self._prepare_rows(data, lanes.shape[0])
        term, trunc, steps, plan = p.term, p.trunc, p.steps, p.plan
        self._place(plan, lanes)
        self.lanes.set_reward_shape(p.rew_shape)
        slots, ret, ep_len, ep_start = self.commit(lanes, term, trunc, steps, True)
        self.storage.write(plan, slots)
        if self.notify is not None:
            self.notify(slots)
        self._learn(self._rows, data, (lanes,))
        return slots, ret, ep_len, ep_start

    # -- many steps of one lane -----------------------------------------------------------------

    def extend(self, data: Mapping[str, Any], lane: Any) -> AddResult:
        """Consecutive steps of lane ``lane``: row ``r`` of every value is step ``r``.

        Episode ends inside are honoured (each row is booked as ``add`` books
        it) and the results are ``add``'s, one entry per row. The rows are
        checked whole first; then each column is written in one copy per
        contiguous run of slots (one run, or two when the lane wraps round).
        """
        if not self.lanes.total:
            raise ValueError("this buffer has size 0: it cannot hold a transition")
        if self.checks:
            for check in self.checks:
                check(data)
        j = self._lane(lane, self.lanes.num)
        rows = _step_count(data)
        if rows == 0:
            return _nothing()
        p = self._prepare_rows(data, rows)
        return self._extend(p, j, rows)

    def _extend(self, p: _Rows, j: int, rows: int) -> AddResult:
        """Write checked rows ``p`` to the end of lane ``j`` (see :meth:`extend`)."""
        plan = p.plan
        cap = int(self.lanes.capacity[j])
        lanes = np.full(rows, j, dtype=np.int64)
        # Rows beyond the lane's capacity are overwritten by later ones: write the last cap.
        first = max(rows - cap, 0)
        self._place(plan, lanes, first)
        self.lanes.set_reward_shape(p.rew_shape)
        slots, ret, ep_len, ep_start = self.commit(lanes, p.term, p.trunc, p.steps, True)
        runs = [(a, b, row + first) for a, b, row in _runs(slots[first:])]
        self.storage.write_runs(plan, runs)
        if self.notify is not None:
            self.notify(slots[first:])
        return slots, ret, ep_len, ep_start

    @staticmethod
    def _lane(lane: Any, num: int) -> int:
        """``lane`` as an id in ``[0, num)``, or a TypeError/ValueError saying what it was."""
        if isinstance(lane, bool) or not isinstance(lane, int | np.integer):
            raise TypeError(f"buffer_id must be an int, got {type(lane).__name__}")
        j = int(lane)
        if not 0 <= j < num:
            raise IndexError(f"buffer_id {j} out of range [0, {num})")
        return j

    # -- the commit step ------------------------------------------------------------------------

    def _base_desc(self) -> Descriptor:
        """The descriptor of the lanes, journal and tree (no step columns, no values)."""
        desc = self._base
        if desc is None or desc.epoch != self.backing.array_epoch:
            journal = None if self.journal is None else self.journal.arrays()
            epoch = self.backing.array_epoch
            desc = self._base = describe(self.lanes, None, [], journal, self.tree, epoch)
        return desc

    def _grow(self, rows: int) -> None:
        assert self.journal is not None
        self.journal.grow(self.journal.count + rows)

    def keep(self, slots: np.ndarray, added: int) -> None:
        """Journal the rows at ``slots`` before they are written (file backings only)."""
        slots = np.ascontiguousarray(slots, dtype=np.int64)
        lanes = np.searchsorted(self.lanes.edges, slots, side="right") - 1
        kernels = commit_kernels()
        while kernels.journal_keep(self._base_desc().array, lanes, slots, added) == GROW:
            self._grow(slots.shape[0])

    def commit(
        self,
        lanes: np.ndarray,
        term: np.ndarray,
        trunc: np.ndarray,
        rew: np.ndarray,
        book: bool,
    ) -> AddResult:
        """Claim a slot in ``lanes[r]`` for each row (ids already checked); journal first.

        With ``book`` each row is a step of its lane's episode (``rew`` flat,
        ``k`` components a row); new slots enter the sampler's tree.
        """
        state = self.lanes
        rows = lanes.shape[0]
        out = np.empty((3, rows), dtype=np.int64)
        k = state.returns.shape[1]
        ret = np.empty(rows * k, dtype=np.float64)
        claim = commit_kernels().claim_rows
        if not book:
            term = trunc = _NO_BOOL
            rew = _NO_FLOAT
        added = rows if book else 0
        while True:
            status = claim(self._base_desc().array, lanes, term, trunc, rew, book, added, out, ret)
            if status != GROW:
                break
            self._grow(rows)
        if status == BAD_LEAF:
            raise ValueError(
                "the priority new transitions get (max_prio ** alpha) is not a positive "
                "finite number: the sampler's max_prio is damaged"
            )
        shape = state.rew_shape
        return out[0], ret.reshape((rows, *shape)) if shape else ret, out[1], out[2]

    def append(self, lane: int, prepared: Mapping[str, Any], count: int) -> np.ndarray:
        """Write ``count`` stacked rows (all of ``prepared``) to the end of ``lane``, in order,
        without booking episode statistics (``update``, cache commits); return their slots."""
        plan = self.storage.plan(prepared, count)
        lanes = np.full(count, lane, dtype=np.int64)
        self._place(plan, lanes)
        slots = self.commit(lanes, _NO_BOOL, _NO_BOOL, _NO_FLOAT, book=False)[0]
        self.storage.write(plan, slots)
        if self.notify is not None:
            self.notify(slots)
        return slots

    def _place(self, plan: WritePlan, lanes: np.ndarray, first: int = 0) -> None:
        """Encode the plan's compressed values into free arena bytes, for the slots the
        commit is about to claim for ``lanes`` (rows before ``first`` are not written):
        what may fail (allocating a larger arena) happens before anything is claimed,
        and the write after the commit only sets index rows."""
        if not self.storage.compress:
            return
        rows = lanes.shape[0]
        for i, (target, value) in enumerate(plan.assign):
            column = target.array if type(target) is NewColumn else target
            if type(column) is CompressedColumn:
                values = np.asarray(value).reshape(rows, *column.row_shape)
                plan.assign[i] = (target, column.place(values, lanes, first=first)[0])
        if plan.untouched:
            kept = []
            for column in plan.untouched:
                if type(column) is CompressedColumn:  # a key the write leaves out: zeros
                    zeros = np.zeros((rows, *column.row_shape), dtype=column.dtype)
                    plan.assign.append((column, column.place(zeros, lanes, first=first)[0]))
                else:
                    kept.append(column)
            plan.untouched = kept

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


class _Rows:
    """Stacked steps checked by the planning path, ready to commit and write."""

    __slots__ = ("plan", "prepared", "rew_shape", "steps", "term", "trunc")

    def __init__(
        self,
        prepared: dict[str, Any],
        term: np.ndarray,
        trunc: np.ndarray,
        rew_shape: tuple[int, ...],
        steps: np.ndarray,
        plan: WritePlan,
    ) -> None:
        self.prepared, self.term, self.trunc = prepared, term, trunc
        self.rew_shape, self.steps, self.plan = rew_shape, steps, plan


def _step_count(data: Mapping[str, Any]) -> int:
    """The number of stacked steps in ``data`` (its rewards' leading dimension)."""
    _require(data)
    rew = data["rew"]
    return rew.shape[0] if type(rew) is np.ndarray and rew.ndim else _leading_dim(rew, "rew")


def _rows_of(data: Mapping[str, Any], start: int, stop: int) -> dict[str, Any]:
    """Rows ``start:stop`` of every value of ``data`` (stacked steps; nested data too)."""
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, Batch):
            out[key] = value[start:stop]
        elif isinstance(value, Mapping):
            out[key] = _rows_of(value, start, stop)
        elif _dict_rows(value):
            out[key] = list(value)[start:stop]
        else:
            out[key] = (
                np.asarray(value)[start:stop]
                if not isinstance(value, np.ndarray)
                else (value[start:stop])
            )
    return out


def _nothing() -> AddResult:
    empty = np.zeros(0, dtype=np.int64)
    return empty, np.zeros(0), empty.copy(), empty.copy()


def _runs(slots: np.ndarray) -> list[tuple[int, int, int]]:
    """``slots`` (consecutive in one lane, maybe wrapping round) as ``(start, stop, row)``
    runs: slots ``start:stop`` take the rows from ``row`` on."""
    if slots.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(slots) != 1) + 1
    starts = [0, *breaks.tolist()]
    stops = [*breaks.tolist(), int(slots.size)]
    return [(int(slots[a]), int(slots[b - 1]) + 1, a) for a, b in zip(starts, stops, strict=True)]


def _nested_rows(data: Mapping[str, Any]) -> dict[str, Any]:
    """``data`` as a dict in which rows of dicts (``info`` as a list or object array of
    dicts, as the spec writes it) are nested data, as a Batch made of ``data`` holds them."""
    out = dict(data)
    for key, value in out.items():
        if _dict_rows(value):
            out[key] = Batch({key: value})[key]
    return out


def _dict_rows(value: Any) -> bool:
    if type(value) is np.ndarray:
        if value.dtype.kind != "O" or value.ndim != 1 or not value.size:
            return False
        items = value.tolist()
    elif isinstance(value, list | tuple):
        items = value
        if not items:
            return False
    else:
        return False
    return all(isinstance(item, Mapping | Batch) for item in items)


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
        hook: tuple[TreeHook | None, Notify | None],
        checks: list[Callable[[Mapping[str, Any]], None]],
        remove: Notify,
        reserved: frozenset[str] = frozenset(),
    ) -> None:
        super().__init__(config, storage, lanes, hook, checks, reserved)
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
                raise IndexError(f"buffer_ids {given.tolist()} out of range [0, {num})")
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

    def add_locking(self, data: Mapping[str, Any], buffer_ids: Any, lock: LockFields) -> Any:
        """None: a cached add maps cache ids to lanes and may move an episode, which the
        locked path does (through :meth:`add`, whose own adds are compiled)."""
        return None

    def extend(self, data: Mapping[str, Any], lane: Any) -> AddResult:
        """Steps of cache ``lane``: each episode that ends inside is committed to lane 0,
        and its rows report the committed slots, as ``add`` reports them."""
        cache = self._lane(lane, self.caches)
        rows = _step_count(data)
        if rows == 0:
            return _nothing()
        p = self._prepare_rows(data, rows)  # the whole batch, checked before any write
        done = p.prepared["done"]
        ends = [int(i) + 1 for i in np.flatnonzero(done)]
        if not ends or ends[-1] != rows:
            ends.append(rows)
        parts: list[AddResult] = []
        start = 0
        for stop in ends:
            piece = self._prepare_rows(_rows_of(data, start, stop), stop - start)
            idx, ep_rew, ep_len, ep_start = self._extend(piece, cache + 1, stop - start)
            if done[stop - 1]:
                moved = self._commit_episode(cache + 1)
                idx[-1] = moved[-1] if moved.size else -1
                ep_start[-1] = moved[0] if moved.size else -1
            parts.append((idx, ep_rew, ep_len, ep_start))
            start = stop
        joined = [np.concatenate([part[k] for part in parts]) for k in range(4)]
        return joined[0], joined[1], joined[2], joined[3]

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
        keep = int(lanes.capacity[0])
        if keep:
            order = lanes.lane_order(lane)[-keep:]
            rows = {key: self.storage.gather(key, order) for key in self.storage.keys()}
            dest = self.append(0, rows, order.size)
        else:  # a main lane that holds nothing: the episode is dropped
            dest = np.zeros(0, dtype=np.int64)
        cache = lanes.lane_order(lane)
        if self.journal is not None:
            self.keep(cache, 0)
        lanes.table[lane] = 0
        lanes.returns[lane] = 0.0
        lanes.bump(cache)
        if self.storage.compress:
            # Compressed rows of slots that hold nothing are empty: their bytes are reused.
            for _, column in self.storage.leaves():
                if type(column) is CompressedColumn:
                    column.index[cache] = 0
        # The emptied cache keeps its rows, as the reference's does (they hold nothing
        # now; the next write of a slot writes or zeroes every column).
        self.remove(cache)
        return dest
