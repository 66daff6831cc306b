"""Reading files written by Tianshou 2.0.1's ``save_hdf5`` into replaybuf buffers.

Tianshou writes a buffer's ``__dict__`` with ``to_hdf5``: numbers as
attributes of the root, arrays as datasets, the ``_meta`` Batch (the columns)
as a group, and everything else pickled into int8 datasets: the generator
(``_random_state``, a ``RandomState``), a prioritized buffer's tree
(``weight``, a ``SegmentTree``), a vector buffer's sub-buffers (``buffers``),
object columns (``pickled_ndarray``) and a HER buffer's reward function.
Such a file has no marker and no checksum; it is recognised by that layout
(:func:`looks_like_tianshou`).

The pickles are read by :mod:`replaybuf.io.safe_pickle`, which runs nothing
from the file. What they rebuild is mapped onto replaybuf's state: columns,
one lane per sub-buffer with its pointers and running episode statistics, the
generators (MT19937 states, bit-exact), the priorities and the sampler's
``beta``/``max_prio``/``min_prio``. A key whose pickle holds anything outside
the allow-list, or a column holding objects that are not plain data, is a
:class:`BufferFileError` naming it, unless ``drop_unknown`` drops it
(a dropped generator starts from its default seed, dropped priorities are
``max_prio ** alpha``). The reward function of a HER buffer is code, so it is
never read: pass ``compute_reward_fn`` to ``load_hdf5``.

Checked as for replaybuf's own files (:func:`replaybuf.io.safety.inventory`):
a regular file, hard links only, no external or virtual storage, plain dtypes
and attributes, declared sizes within ``max_bytes``, the rows and pickles to be
read stored in the file (:func:`replaybuf.io.safety.check_stored`); then every
part's shape, type and consistency. There is no checksum to verify.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import h5py
import numpy as np

from replaybuf.buffer.config import BufferConfig
from replaybuf.errors import BufferFileError
from replaybuf.io import plain, safe_pickle
from replaybuf.io.safety import Entry, check_stored, inventory

if TYPE_CHECKING:
    from replaybuf.buffer.composed import ComposedReplayBuffer

__all__ = ["looks_like_tianshou", "read"]

_DATA_TYPE = "__data_type__"
_ARRAY_TYPES = ("ndarray", "Tensor")
_COMMON = {
    "maxsize",
    "stack_num",
    "_save_obs_next",
    "_save_only_last_obs",
    "_sample_avail",
    "_insertion_idx",
    "_size",
    "_ep_return",
    "_ep_len",
    "_ep_start_idx",
}
_MANAGER = {"buffer_num", "cached_buffer_num"}
_PRIO = {"_alpha", "_beta", "_max_prio", "_min_prio", "_weight_norm"}
_PRIO_IGNORED = {"_PrioritizedReplayBuffer__eps"}
_HER = {"horizon", "future_p"}
_KNOWN_ATTRS = _COMMON | _MANAGER | _PRIO | _PRIO_IGNORED | _HER
_KNOWN_ITEMS = {
    "_meta",
    "options",
    "_indices",
    "last_index",
    "_random_state",
    "_ep_return",
    "weight",
    "buffers",
    "_offset",
    "_extend_offset",
    "_lengths",
    # Copies of entries of ``buffers`` (a cached buffer's), never read.
    "main_buffer",
    "cached_buffers",
    # A HER buffer's reward function (code) and its sampling cache (empty once saved).
    "compute_reward_fn",
    "_altered_indices",
    "_original_meta",
}
_SUB_CLASSES = ("ReplayBuffer", "PrioritizedReplayBuffer", "HERReplayBuffer")
# How torch pickles a tensor (its storage inside): a call of one of these.
_TENSOR_REBUILDS = frozenset(
    {
        "torch._utils._rebuild_tensor_v2",
        "torch._utils._rebuild_tensor_v3",
        "torch._utils._rebuild_parameter",
        "torch._tensor._rebuild_from_type_v2",
    }
)
_PART_BYTES = 16  # the least a plain part takes, in memory or as JSON text
_DROPPED: Any = object()


def looks_like_tianshou(f: h5py.File) -> bool:
    """Whether ``f`` has the layout of a Tianshou buffer file (see the module docstring)."""
    attrs = f.attrs
    if "format" in attrs or not {"maxsize", "_insertion_idx", "_size"} <= set(attrs):
        return False
    meta = f.get("_meta", getlink=True)
    return isinstance(meta, h5py.HardLink) and isinstance(f.get("_meta"), h5py.Group)


def read(
    cls: type[ComposedReplayBuffer],
    f: h5py.File,
    compute_reward_fn: Any,
    budget: int,
    drop_unknown: bool,
) -> tuple[type[ComposedReplayBuffer], BufferConfig, dict[str, Any]]:
    """The class, configuration and state of the Tianshou buffer in ``f``.

    Raises BufferFileError naming what is wrong (the caller adds the path).
    """
    return _Reader(f, budget, drop_unknown).read(cls, compute_reward_fn)


class _Reader:
    def __init__(self, f: h5py.File, budget: int, drop_unknown: bool) -> None:
        self.f, self.budget, self.drop = f, budget, drop_unknown
        self.entries: dict[str, Entry] = {e.path: e for e in inventory(f)}
        self.attrs: dict[str, Any] = dict(self.entries["/"].attrs)
        self.spent = 0
        self.dropped: list[str] = []
        self.inert: set[str] = set()  # pickles whose values hold no Foreign part

    # -- the whole file -----------------------------------------------------------------------

    def read(
        self, cls: type[ComposedReplayBuffer], compute_reward_fn: Any
    ) -> tuple[type[ComposedReplayBuffer], BufferConfig, dict[str, Any]]:
        self._check_keys()
        self._scalar_items()
        self._claim(sum(e.size * _itemsize(e) for e in self.entries.values() if not e.is_group))
        maxsize = self._count(self.attrs, "maxsize", "maxsize")
        many = "buffers" in self.f
        subs = self._decode_subs() if many else []
        kind = subs[0].cls if subs else ""  # a HER manager's own attributes do not say it
        prioritized = "weight" in self.f or "_alpha" in self.attrs
        hindsight = "horizon" in self.attrs or kind == "HERReplayBuffer"
        cached = "cached_buffer_num" in self.attrs
        if hindsight and "horizon" not in self.attrs:
            self.attrs.update({k: subs[0].state.get(k) for k in _HER})
        if many:
            lanes, states = self._sub_buffers(subs, maxsize, prioritized, hindsight)
        else:
            lanes, states = [self._lane(self._root_lane(), maxsize, "")], [self._root_rng()]
        capacities = [lane.pop("capacity") for lane in lanes]
        if cached and (prioritized or hindsight or len(capacities) < 2):
            raise BufferFileError("holds a cached buffer whose main buffer is not a plain one")
        face = _face(many, cached, prioritized, hindsight, len(set(capacities)) == 1)
        target = _target(cls, face)
        attrs = self._config_attrs(many, cached, prioritized, hindsight)
        code = {"hindsight": {"compute_reward_fn": compute_reward_fn}}
        try:
            config = BufferConfig.from_attrs(capacities, attrs, code)
        except (TypeError, ValueError, KeyError) as exc:
            raise BufferFileError(f"holds settings replaybuf cannot take: {exc}") from None
        data = self._columns(maxsize)
        if many:
            states.insert(0, self._root_rng())
        lane_state = {
            k: np.array([lane[k] for lane in lanes], dtype=np.int64)
            for k in ("cursor", "lengths", "last", "ep_len", "ep_start")
        }
        lane_state["capacity"] = np.array(capacities, dtype=np.int64)
        lane_state["ep_return"] = _returns([lane["ep_return"] for lane in lanes], data)
        state = {
            "lanes": lane_state,
            "data": data,
            "rng": _streams(states),
            "sampler": self._sampler(lanes, capacities, config) if prioritized else {},
        }
        return target, config, state

    def _check_keys(self) -> None:
        unknown = [f"@{k}" for k in self.attrs if k not in _KNOWN_ATTRS]
        unknown += [k for k in self.f if k not in _KNOWN_ITEMS | _KNOWN_ATTRS]
        for key in sorted(unknown):
            self._foreign(key, "a key Tianshou's buffers do not write")

    def _scalar_items(self) -> None:
        """Numbers that Tianshou wrote as datasets, moved to ``self.attrs``.

        ``to_hdf5`` keeps Python ints and floats (``np.float64`` is one) as
        attributes but pickles any other scalar: a DQN's float32 TD errors make
        ``_max_prio``/``_min_prio`` ``np.float32``, float32 rewards make
        ``_ep_return`` one. A 0-d array or tensor is a dataset of its own.
        """
        for key in sorted(_KNOWN_ATTRS.intersection(self.f)):
            entry = self.entries.get("/" + key)
            if entry is None or entry.is_group:
                raise BufferFileError(f"'{key}' should be a number, not a group")
            if key in self.attrs:
                raise BufferFileError(f"'{key}' is both an attribute and a dataset")
            kind = dict(entry.attrs).get(_DATA_TYPE)
            if kind in _ARRAY_TYPES:
                if key == "_ep_return" and entry.shape != ():
                    continue  # vector rewards: an array of running returns (_root_lane)
                value = self._array(key, "biuf", 1)
                if value.shape != ():
                    raise BufferFileError(f"'{key}' should be a number, not {value.shape} values")
                value = value[()]
            else:
                value = self._unpickle(key)
            if not isinstance(value, np.generic) or value.dtype.kind not in "biuf":
                raise BufferFileError(f"'{key}' should be a number, not a {_kind_of(value)}")
            self.attrs[key] = value.item()

    def _foreign(self, key: str, what: str) -> Any:
        if not self.drop:
            raise BufferFileError(
                f"'{key}' holds {what}, which replaybuf does not read (pass "
                "drop_unknown=True to load_hdf5, or --drop-unknown to replaybuf inspect, "
                "to load the file without it)"
            )
        self.dropped.append(key)
        return _DROPPED

    def _claim(self, nbytes: int) -> None:
        self.spent += nbytes
        if self.spent > self.budget:
            raise BufferFileError(
                f"needs more than {self.budget / 2**30:.1f} GiB of memory "
                "(pass max_bytes= to load_hdf5 to allow more)"
            )

    # -- pickles ------------------------------------------------------------------------------

    def _unpickle(self, key: str) -> Any:
        """The value pickled in dataset ``key``, decoded safely (may hold Foreign parts)."""
        entry = self.entries.get("/" + key)
        if entry is None or entry.is_group:
            raise BufferFileError(f"'{key}' is missing or not a dataset")
        if len(entry.shape) != 1 or entry.dtype not in ("|i1", "|u1"):
            raise BufferFileError(f"'{key}' should hold a pickle as bytes, not {entry.dtype}")
        if dict(entry.attrs).get(_DATA_TYPE) in _ARRAY_TYPES:
            raise BufferFileError(f"'{key}' should hold a pickle, but is marked as an array")
        check_stored(self.f[key], key, [(0, entry.size)])
        try:
            raw = np.asarray(self.f[key][()]).tobytes()  # its bytes were claimed with the file's
        except MemoryError:
            raise BufferFileError(
                f"'{key}': its pickle of {entry.size} bytes does not fit in memory"
            ) from None
        try:
            decoded = safe_pickle.decode_sized(raw, max(0, self.budget - self.spent))
        except safe_pickle.PickleDataError as exc:
            raise BufferFileError(f"'{key}' holds a damaged or hostile pickle: {exc}") from None
        self._claim(decoded.nbytes)
        if decoded.inert:
            self.inert.add(key)
        return decoded.value

    def _checked(self, key: str, value: Any, source: str = "") -> Any:
        """``value`` (key ``key``, from the pickle ``source``, default ``key``), or
        _DROPPED/raise if it holds Foreign."""
        if (source or key) in self.inert:
            return value  # nothing to look for (walking a large value takes time)
        found = safe_pickle.first_foreign(value)
        if found is None:
            return value
        where, item = found
        return self._foreign(key + where, f"{item.what} (outside replaybuf's allow-list)")

    # -- lanes --------------------------------------------------------------------------------

    def _root_lane(self) -> dict[str, Any]:
        fields = {k: self.attrs[k] for k in _COMMON if k in self.attrs}
        if "_ep_return" in self.f and "_ep_return" not in self.attrs:
            fields["_ep_return"] = self._array("_ep_return", "fiu", 1 << 20)
        fields["last_index"] = self._array("last_index", "iu", 1)
        return fields

    def _lane(self, fields: Mapping[str, Any], capacity: int, where: str) -> dict[str, Any]:
        """One lane's state (lane-relative) from a buffer's fields."""

        def count(name: str) -> int:
            return self._count(fields, name, f"{where}{name}")

        last = np.asarray(fields.get("last_index", [0]))
        if last.shape != (1,) or last.dtype.kind not in "iu":
            raise BufferFileError(f"'{where}last_index' should be one index")
        ep_return = fields.get("_ep_return", 0.0)
        ep_return = np.asarray(ep_return.item() if isinstance(ep_return, np.generic) else ep_return)
        if ep_return.dtype.kind not in "fiu" or ep_return.size > 1 << 20:
            raise BufferFileError(f"'{where}_ep_return' should be a number")
        return {
            "capacity": capacity,
            "cursor": count("_insertion_idx"),
            "lengths": count("_size"),
            "last": int(last[0]),
            "ep_len": count("_ep_len"),
            "ep_start": count("_ep_start_idx"),
            "ep_return": ep_return.astype(np.float64),
        }

    def _decode_subs(self) -> list[safe_pickle.Record]:
        subs = self._unpickle("buffers")
        if not isinstance(subs, np.ndarray) or subs.ndim != 1 or not subs.dtype.hasobject:
            raise BufferFileError("'buffers' should be a list of sub-buffers")
        if len(subs) == 0 or len(subs) > 1 << 24:
            raise BufferFileError(f"'buffers' holds {len(subs)} sub-buffers")
        for j, sub in enumerate(subs):
            if not isinstance(sub, safe_pickle.Record) or sub.cls not in _SUB_CLASSES:
                what = sub.cls if isinstance(sub, safe_pickle.Record) else type(sub).__name__
                raise BufferFileError(f"'buffers[{j}]' is a {what}, not a sub-buffer")
        return list(subs)

    def _sub_buffers(
        self, subs: list[safe_pickle.Record], maxsize: int, prioritized: bool, hindsight: bool
    ) -> tuple[list[dict[str, Any]], list[Any]]:
        expected = (
            "PrioritizedReplayBuffer"
            if prioritized
            else "HERReplayBuffer"
            if hindsight
            else "ReplayBuffer"
        )
        lanes, states = [], []
        for j, sub in enumerate(subs):
            where = f"buffers[{j}]."
            if sub.cls != expected:
                raise BufferFileError(f"'buffers[{j}]' is a {sub.cls}, expected a {expected}")
            fields = dict(sub.state)
            fields.pop("compute_reward_fn", None)  # code: load_hdf5 takes it instead
            if "_meta" in fields:  # a copy of the data, never read
                fields["_meta"] = self._data_copy(where + "_meta", fields["_meta"])
            if "_random_state" in fields:  # droppable: the lane's generator starts from a seed
                rng = self._checked(where + "_random_state", fields["_random_state"], "buffers")
                if rng is _DROPPED:
                    fields["_random_state"] = _DROPPED
            self._checked_fatal(where, fields)
            capacity = self._count(fields, "maxsize", where + "maxsize")
            lanes.append(self._lane(fields, capacity, where))
            states.append(self._rng_of(fields.get("_random_state", _DROPPED), where))
        caps = [lane["capacity"] for lane in lanes]
        if sum(caps) != maxsize or min(caps) < 1:
            raise BufferFileError(f"sub-buffer sizes {caps[:8]} do not add up to maxsize {maxsize}")
        if "_offset" in self.f:
            offset = self._array("_offset", "iu", len(caps))
            if offset.tolist() != np.concatenate([[0], np.cumsum(caps)[:-1]]).tolist():
                raise BufferFileError("'_offset' does not match the sub-buffer sizes")
        declared = self.attrs.get("buffer_num", len(caps))
        if self._count({"n": declared}, "n", "@buffer_num") != len(caps):
            raise BufferFileError(f"'@buffer_num' does not match the {len(caps)} sub-buffers")
        return lanes, states

    def _data_copy(self, key: str, value: Any) -> Any:
        """A sub-buffer's copy of the data (never read): _DROPPED, unless it holds values
        outside the allow-list other than tensors (which refuses or drops as for any key).

        Tianshou pickles a sub-buffer whole, so columns of torch tensors (an RNN
        policy's hidden states) come as calls of torch's rebuild functions: never
        rebuilt, and not needed, since the columns are read from ``_meta``.
        """
        if "buffers" in self.inert:
            return _DROPPED
        for path, item in safe_pickle.foreign_parts(value):
            if not (item.call and item.name in _TENSOR_REBUILDS):
                return self._foreign(key + path, f"{item.what} (outside replaybuf's allow-list)")
        return _DROPPED

    def _checked_fatal(self, where: str, fields: Mapping[str, Any]) -> None:
        if "buffers" in self.inert:
            return
        found = safe_pickle.first_foreign({k: v for k, v in fields.items() if v is not _DROPPED})
        if found is not None:
            path, item = found
            raise BufferFileError(
                f"'{where.rstrip('.')}{path}' holds {item.what} (outside replaybuf's allow-list); "
                "the sub-buffers' pointers are needed, so it cannot be dropped"
            )

    # -- generators ---------------------------------------------------------------------------

    def _root_rng(self) -> Any:
        if "_random_state" not in self.f:
            return _DROPPED
        return self._rng_of(self._checked("_random_state", self._unpickle("_random_state")), "")

    def _rng_of(self, value: Any, where: str) -> Any:
        if value is _DROPPED:
            return _DROPPED
        key = where + "_random_state"
        if not isinstance(value, safe_pickle.Record) or value.cls != safe_pickle.RANDOM_STATE:
            raise BufferFileError(f"'{key}' is not a RandomState")
        st = value.state
        inner = st.get("state")
        if st.get("bit_generator") != "MT19937" or not isinstance(inner, dict):
            raise BufferFileError(f"'{key}' is not an MT19937 generator state")
        keys, pos = np.asarray(inner.get("key")), inner.get("pos")
        has_gauss, gauss = st.get("has_gauss", 0), st.get("gauss", 0.0)
        if keys.shape != (624,) or keys.dtype.kind not in "iu":
            raise BufferFileError(f"'{key}' holds a key that is not 624 words")
        if isinstance(pos, bool) or not isinstance(pos, int | np.integer) or not 0 <= pos <= 624:
            raise BufferFileError(f"'{key}' holds a position outside [0, 624]")
        if (
            has_gauss not in (0, 1)
            or not isinstance(gauss, float | int)
            or not math.isfinite(gauss)
        ):
            raise BufferFileError(f"'{key}' holds a bad cached normal")
        return keys.astype(np.uint32), int(pos), float(has_gauss), float(gauss)

    # -- columns ------------------------------------------------------------------------------

    def _columns(self, rows: int) -> dict[str, Any]:
        tree: dict[str, Any] = {}
        group = self.entries["/_meta"]
        self._check_group(group, "_meta")
        for path, entry in self.entries.items():
            if not path.startswith("/_meta/"):
                continue
            key = path[len("/_meta/") :]
            *parents, leaf = key.split("/")
            node: Any = tree
            for part in parents:
                node = node.get(part) if isinstance(node, dict) else None
            if node is None or node is _DROPPED:
                continue  # inside a dropped group
            if entry.is_group:
                node[leaf] = self._check_group(entry, "_meta/" + key)
            else:
                value = self._column(entry, "_meta/" + key, rows)
                if value is not _DROPPED:
                    node[leaf] = value
        return _without_dropped(tree)

    def _check_group(self, entry: Entry, key: str) -> Any:
        attrs = dict(entry.attrs)
        kind = attrs.pop(_DATA_TYPE, "Batch")
        if kind != "Batch" or attrs:
            names = sorted(attrs) or [kind]
            return self._foreign(key, f"values {names} that are not columns")
        return {}

    def _column(self, entry: Entry, key: str, rows: int) -> Any:
        kind = dict(entry.attrs).get(_DATA_TYPE)
        if kind in _ARRAY_TYPES:
            if entry.dtype == "str" or np.dtype(entry.dtype).kind not in "biufcS":
                return self._foreign(key, f"a column of dtype {entry.dtype}")
            if len(entry.shape) == 0 or entry.shape[0] != rows:
                raise BufferFileError(f"column '{key}' has {entry.shape[:1]} rows, not {rows}")
            if key == "_meta/rew" and np.dtype(entry.dtype).kind in "biu":
                # replaybuf keeps rewards as floats (HDF5 converts them as it reads)
                self._claim(entry.size * 8)
                return _Source(self.f[key], entry, np.dtype(np.float64))
            return _Source(self.f[key], entry)
        if kind != "pickled_ndarray":
            return self._foreign(key, f"a pickled {kind}, not a column")
        value = self._checked(key, self._unpickle(key))
        if value is _DROPPED:
            return value
        if not isinstance(value, np.ndarray) or value.ndim == 0 or value.shape[0] != rows:
            raise BufferFileError(f"column '{key}' should be an array of {rows} rows")
        if value.dtype.hasobject:
            check = plain.PlainCheck()  # parts shared by rows are checked once
            limit = max(0, self.budget - self.spent) // _PART_BYTES
            for item in value.reshape(-1):
                bad = check.first_unplain(item)
                if bad is not plain.PLAIN:
                    return self._foreign(key, f"an object of type {type(bad).__name__}")
                if check.parts > limit:  # what copies, comparisons and saves go through
                    raise BufferFileError(
                        f"column '{key}' holds values that expand to more than {limit} parts "
                        "(parts they share counted where they occur), more than memory allows"
                    )
        elif value.dtype.kind not in "biufcSU":
            return self._foreign(key, f"a column of dtype {value.dtype}")
        return np.array(value)  # writable, native

    # -- samplers and settings ----------------------------------------------------------------

    def _sampler(
        self, lanes: list[dict[str, Any]], capacities: list[int], config: BufferConfig
    ) -> dict[str, Any]:
        maxsize = sum(capacities)
        stored = np.zeros(maxsize, dtype=bool)
        start = 0
        for lane, cap in zip(lanes, capacities, strict=True):
            stored[start : start + min(int(lane["lengths"]), cap)] = True
            start += cap
        max_prio = self._number("_max_prio")
        tree = self._checked("weight", self._unpickle("weight")) if "weight" in self.f else _DROPPED
        if tree is _DROPPED:
            alpha = float(config.sampler.settings()["alpha"])
            priorities = np.where(stored, max_prio**alpha, 0.0)
        else:
            priorities = _leaves(tree, maxsize)
            priorities[~stored] = 0.0  # Tianshou's reset() leaves them behind
        return {
            "priorities": priorities,
            "beta": self._number("_beta"),
            "max_prio": max_prio,
            "min_prio": self._number("_min_prio"),
        }

    def _config_attrs(
        self, many: bool, cached: bool, prioritized: bool, hindsight: bool
    ) -> dict[str, Any]:
        a = self.attrs
        attrs: dict[str, Any] = {
            "stack_num": self._count(a, "stack_num", "@stack_num"),
            "ignore_obs_next": not self._flag("_save_obs_next", True),
            "save_only_last_obs": self._flag("_save_only_last_obs", False),
            "sample_avail": self._flag("_sample_avail", False),
            "random_seed": 42,  # not in the file; the generators' states are
            "rows_per_lane": many,
            "cached": cached,
            "sampler": "prioritized" if prioritized else "uniform",
        }
        if prioritized:
            attrs["sampler.alpha"] = self._number("_alpha")
            attrs["sampler.beta"] = self._number("_beta")
            attrs["sampler.weight_norm"] = self._flag("_weight_norm", True)
        if hindsight:
            future_p = self._number("future_p")
            if not 0 <= future_p < 1:
                raise BufferFileError(f"'@future_p' must lie in [0, 1), got {future_p}")
            attrs["transforms"] = "hindsight"
            attrs["hindsight.horizon"] = self._count(a, "horizon", "@horizon")
            attrs["hindsight.future_k"] = 1.0 / (1.0 - future_p)
        return attrs

    # -- small readers ------------------------------------------------------------------------

    def _count(self, fields: Mapping[str, Any], name: str, where: str) -> int:
        value = fields.get(name)
        if isinstance(value, np.generic):
            value = value.item()
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < 2**48:
            raise BufferFileError(f"'{where}' should be a count, got {type(value).__name__}")
        return value

    def _number(self, name: str) -> float:
        value = self.attrs.get(name)
        if isinstance(value, np.generic) and value.dtype.kind in "iuf":
            value = value.item()  # a HER sub-buffer's own fields
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise BufferFileError(f"'@{name}' should be a number, got {_kind_of(value)}")
        return float(value)

    def _flag(self, name: str, default: bool) -> bool:
        value = self.attrs.get(name, default)
        if not isinstance(value, bool):
            raise BufferFileError(f"'@{name}' should be a bool")
        return value

    def _array(self, key: str, kinds: str, limit: int) -> np.ndarray:
        entry = self.entries.get("/" + key)
        if entry is None or entry.is_group or entry.dtype == "str":
            raise BufferFileError(f"'{key}' is missing or not an array")
        if np.dtype(entry.dtype).kind not in kinds or entry.size > limit:
            raise BufferFileError(f"'{key}' has dtype {entry.dtype} and {entry.size} values")
        return np.asarray(self.f[key][()])


class _Source:
    """A numeric column of the file, read (stored rows only) into the buffer's array."""

    def __init__(self, ds: h5py.Dataset, entry: Entry, dtype: np.dtype[Any] | None = None) -> None:
        self.ds, self.shape = ds, entry.shape
        self.dtype = np.dtype(entry.dtype) if dtype is None else dtype
        self.path = entry.path.lstrip("/")

    def check_rows(self, ranges: list[tuple[int, int]]) -> None:
        """Refuse the column if the rows ``ranges`` were declared but never written."""
        check_stored(self.ds, self.path, ranges)

    def read_into(self, out: np.ndarray, ranges: list[tuple[int, int]]) -> None:
        for lo, hi in ranges:
            if hi > lo:
                self.ds.read_direct(out, np.s_[lo:hi], np.s_[lo:hi])


def _kind_of(value: Any) -> str:
    """A short name of what ``value`` is, for messages."""
    if isinstance(value, safe_pickle.Foreign):
        return f"{value.what} (outside replaybuf's allow-list)"
    if isinstance(value, safe_pickle.Record):
        return value.cls
    if isinstance(value, np.ndarray | np.generic):
        return f"{type(value).__name__} of dtype {value.dtype}"
    return type(value).__name__


def _itemsize(entry: Entry) -> int:
    return 8 if entry.dtype == "str" else np.dtype(entry.dtype).itemsize


def _without_dropped(tree: dict[str, Any]) -> dict[str, Any]:
    return {
        k: _without_dropped(v) if isinstance(v, dict) else v
        for k, v in tree.items()
        if v is not _DROPPED
    }


def _leaves(tree: Any, maxsize: int) -> np.ndarray:
    """The priorities (leaf values) of a SegmentTree record of ``maxsize`` leaves."""
    if not isinstance(tree, safe_pickle.Record) or tree.cls != "SegmentTree":
        raise BufferFileError("'weight' is not a SegmentTree")
    size, bound, value = (tree.state.get(k) for k in ("_size", "_bound", "_value"))
    if size != maxsize or not isinstance(bound, int) or bound < max(1, maxsize):
        raise BufferFileError(f"'weight' is a tree of {size} leaves, not {maxsize}")
    value = np.asarray(value)
    if value.shape != (2 * bound,) or value.dtype.kind != "f":
        raise BufferFileError("'weight' holds a malformed tree")
    return np.array(value[bound : bound + maxsize], dtype=np.float64)


def _returns(values: list[np.ndarray], data: Mapping[str, Any]) -> np.ndarray:
    """Running returns, one row per lane shaped like a step's reward."""
    rew = data.get("rew")
    shape = tuple(rew.shape[1:]) if rew is not None else ()
    try:
        return np.stack([np.broadcast_to(v, shape) for v in values]).astype(np.float64)
    except ValueError:
        raise BufferFileError(f"'_ep_return' does not fit rewards of shape {shape}") from None


def _streams(states: list[Any]) -> dict[str, np.ndarray]:
    """Generator states (dropped ones at their default seed) in replaybuf's arrays."""
    default: Any = np.random.RandomState(42).get_state(legacy=True)
    rows = [
        (default[1], default[2], default[3], default[4]) if s is _DROPPED else s for s in states
    ]
    return {
        "keys": np.stack([np.asarray(r[0], dtype=np.uint32) for r in rows]),
        "pos": np.array([r[1] for r in rows], dtype=np.int64),
        "gauss": np.array([[r[2], r[3]] for r in rows], dtype=np.float64),
    }


def _face(many: bool, cached: bool, prioritized: bool, hindsight: bool, equal: bool) -> str:
    if cached:
        return "CachedReplayBuffer"
    kind = "Prioritized" if prioritized else "HER" if hindsight else ""
    if not many:
        return f"{kind}ReplayBuffer"
    return f"{kind}VectorReplayBuffer" if equal else f"{kind}ReplayBufferManager"


def _target(cls: type[ComposedReplayBuffer], face_name: str) -> type[ComposedReplayBuffer]:
    """``cls`` where it is (a subclass of) the face, else the face where it is a ``cls``.

    Called on a class of :mod:`replaybuf.tianshou`, the face comes from there too.
    """
    from replaybuf.buffer import presets

    face: type[ComposedReplayBuffer] = getattr(presets, face_name)
    if issubclass(cls, face):
        return cls
    adapters = sys.modules.get("replaybuf.integrations.tianshou")
    if adapters is not None and cls.__module__ == adapters.__name__:
        face = getattr(adapters, face_name, face)
    if issubclass(face, cls):
        return face
    raise BufferFileError(f"holds a Tianshou {face_name}, which is not a {cls.__name__}")
