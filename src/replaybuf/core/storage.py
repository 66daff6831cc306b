"""The preallocated column tree a buffer writes into.

A storage is a tree of named columns: each leaf is an array of ``capacity``
rows, each inner node a dict (nested data such as ``info`` or dict
observations). Columns are allocated from the first row that carries them,
with its shape and dtype, and a key that first appears later is allocated
then, always through the buffer's backing (as ``columns/<path>``).

Writing is two-phase: :meth:`ColumnStorage.plan` checks a whole input
against the columns and raises before anything changes (a new column is
only described there); :meth:`ColumnStorage.write` allocates what the plan
described and assigns, and cannot fail on shapes or dtypes.
The add path's compiled commit writes the columns of inputs whose layout it
knows itself (:mod:`replaybuf.buffer.layouts`); this module stays the one
place that decides what a column accepts.

Numbers going into a column of another dtype (see :func:`_cast_to_column`):

- a cast NumPy calls unsafe across kinds (float into int, ...) is refused
  (TypeError);
- integers must fit a narrower integer column (ValueError naming the value);
- float narrowing (float64 into a float32 or float16 column, complex128 into
  complex64, integers into float16) may round, and tiny values may become
  subnormal or 0: that is accepted, as float narrowing always is; a *finite*
  value that would overflow to ``inf`` is refused (TypeError naming the key and
  the value). NaN and infinities are stored as given: they are representable.

The plan casts every value to its column's dtype (under
``np.errstate(all="ignore")``, after the checks above) and allocates the new
columns, so the write phase assigns arrays of the columns' own dtypes and
cannot raise, whatever ``np.errstate`` the caller runs under: a refused add
changes nothing, and an accepted one is written whole.

Values that a buffer file cannot hold are refused when they arrive
(:func:`as_leaf`), naming the key: bytes, strings containing a NUL character,
dates and times (``datetime64``/``timedelta64``) and structured (void) arrays.
Any other Python object is kept in an object column, as the reference keeps
it (a ragged list becomes one object per row), except for bytes or
NUL-holding string elements; saving refuses objects that are not plain data
(None, bools, numbers, strings, lists and dicts of these).
Plain ``str`` and numbers are always accepted.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterator, Mapping
from typing import Any, TypeAlias

import numpy as np

from replaybuf.batch import Batch
from replaybuf.batch._convert import object_rows, tensor_to_numpy
from replaybuf.core import outpool as _outpool
from replaybuf.core.backing import Backing
from replaybuf.core.compressed import (
    CompressedColumn,
    CompressedSlice,
    compressed_path,
)

# A leaf is an array or a CompressedColumn, which reads like one (it is typed as one).
Node: TypeAlias = "np.ndarray | dict[str, Node]"

# Columns whose dtype the buffer fixes, whatever the first row carried.
_BOOL_KEYS = frozenset({"terminated", "truncated", "done"})
_SCALARS = (bool, int, float, complex, np.generic, str, bytes, np.ndarray)

_cast_ok: dict[tuple[np.dtype, np.dtype], bool] = {}


def _castable(src: np.dtype, dst: np.dtype) -> bool:
    key = (src, dst)
    ok = _cast_ok.get(key)
    if ok is None:
        ok = dst.kind == "O" or (src.kind != "O" and np.can_cast(src, dst, "same_kind"))
        _cast_ok[key] = ok
    return ok


def as_leaf(value: Any, path: str) -> np.ndarray:
    """One input value as an array, or a TypeError/ValueError that names ``path``.

    Refuses what a buffer file cannot hold (see the module docstring). A torch
    tensor of a dtype NumPy lacks (bfloat16, float8) is widened to float32,
    which holds it exactly (:func:`replaybuf.batch._convert.tensor_to_numpy`).
    """
    if type(value) is np.ndarray:
        if value.dtype.kind in _CHECKED_KINDS:
            check_storable(value, path)
        return value
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(value, torch.Tensor):
        arr = tensor_to_numpy(value, path)
    elif type(value) is str:
        if "\0" in value:
            raise TypeError(_NUL.format(path))
        return np.asarray(value)
    elif value is None:
        return np.array(None, dtype=object)  # "no value": an object column keeps it
    elif isinstance(value, _SCALARS):
        arr = np.asarray(value)
    elif isinstance(value, list | tuple):
        arr = object_rows(value)
    elif isinstance(value, Mapping | Batch):
        raise TypeError(f"key '{path}': a nested value where a column holds leaves")
    else:
        # Any other object goes into an object column, as the reference keeps it;
        # saving refuses it unless it is plain data (see replaybuf.io.plain).
        arr = np.empty((), dtype=object)
        arr[()] = value
    if arr.dtype.kind in _CHECKED_KINDS:
        check_storable(arr, path)
    return arr


# Kinds as_leaf looks at more closely: bytes, text, dates, times, structured, objects.
_CHECKED_KINDS = frozenset("SUMmVO")
_NUL = (
    "key '{}': a string containing a NUL character ('\\0') cannot be stored "
    "(buffer files hold text without NULs)"
)
_BYTES = "key '{}': bytes cannot be stored (buffer files hold text as str): decode them first"


def check_storable(arr: np.ndarray, path: str) -> None:
    """TypeError naming ``path`` unless a buffer file can hold ``arr``'s values.

    Refused: bytes (dtype ``S``, or bytes objects in an object array), strings
    containing a NUL character, ``datetime64``/``timedelta64`` and structured
    (void) dtypes. Other object arrays pass (saving refuses them, explaining).
    """
    kind = arr.dtype.kind
    if kind == "S":
        raise TypeError(_BYTES.format(path))
    if kind in "Mm":
        raise TypeError(
            f"key '{path}': dtype {arr.dtype} (dates and times) cannot be stored in a buffer "
            "file: store numbers instead (e.g. .astype('int64'))"
        )
    if kind == "V":
        raise TypeError(
            f"key '{path}': structured dtype {arr.dtype} cannot be stored: store its fields "
            "as nested keys"
        )
    if kind == "U":
        # NumPy drops trailing NULs of its strings; a NUL followed by a character is inner.
        width = arr.dtype.itemsize // 4
        if arr.size and width > 1:
            points = np.ascontiguousarray(arr).view(np.uint32).reshape(-1, width)
            if ((points[:, :-1] == 0) & (points[:, 1:] != 0)).any():
                raise TypeError(_NUL.format(path))
    elif kind == "O":
        for item in arr.flat:
            if isinstance(item, bytes):
                raise TypeError(_BYTES.format(path))
            if isinstance(item, str) and "\0" in item:
                raise TypeError(_NUL.format(path))


def _children(value: Any) -> Mapping[str, Any] | None:
    """The mapping behind a nested value, or None for a leaf."""
    if type(value) is Batch:
        return value.__dict__
    if isinstance(value, Batch | dict):
        return value.__dict__ if isinstance(value, Batch) else value
    return None


class NewColumn:
    """A column a plan will allocate when it is written (``array`` is set then)."""

    __slots__ = ("array", "dtype", "path", "row_shape")

    def __init__(self, path: str, row_shape: tuple[int, ...], dtype: np.dtype) -> None:
        self.path, self.row_shape, self.dtype = path, row_shape, dtype
        self.array: np.ndarray | None = None


class WritePlan:
    """What one validated write will do; built by :meth:`ColumnStorage.plan`."""

    __slots__ = ("assign", "new_columns", "untouched")

    def __init__(self) -> None:
        self.assign: list[tuple[np.ndarray | NewColumn, Any]] = []
        # (parent node, key, new node) for nodes created by this write, children first.
        self.new_columns: list[tuple[dict[str, Node], str, dict[str, Node] | NewColumn]] = []
        self.untouched: list[np.ndarray] | None = None


def _skeleton(node: dict[str, Node]) -> dict[str, Any]:
    """The tree's shape as plain data: a leaf is None, an inner node a dict, a compressed
    column ``[codec, dtype, row shape]`` (its arrays alone do not say how rows look)."""
    return {
        k: _skeleton(v)
        if isinstance(v, dict)
        else ([v.codec, v.dtype.str, list(v.row_shape)] if type(v) is CompressedColumn else None)
        for k, v in node.items()
    }


def _from_skeleton(
    skeleton: Any,
    backing: Backing,
    prefix: str,
    capacity: int,
    lanes: Any,
    known: Mapping[str, CompressedColumn],
) -> dict[str, Node]:
    if not isinstance(skeleton, dict):
        raise ValueError("the column tree kept beside the arrays is not a tree")
    out: dict[str, Node] = {}
    for key, sub in skeleton.items():
        path = prefix + key
        if sub is None:
            try:
                out[key] = backing["columns/" + path]
            except KeyError:
                raise ValueError(f"column '{path}' has no array") from None
        elif isinstance(sub, list):
            column = _attach_compressed(sub, backing, path, capacity, lanes, known.get(path))
            out[key] = column  # type: ignore[assignment]  # it reads like an array
        else:
            out[key] = _from_skeleton(sub, backing, path + "/", capacity, lanes, known)
    return out


def _attach_compressed(
    sub: list[Any],
    backing: Backing,
    path: str,
    capacity: int,
    lanes: Any,
    known: CompressedColumn | None,
) -> CompressedColumn:
    """The compressed column ``path`` a directory holds, its description checked first."""
    ok = len(sub) == 3 and isinstance(sub[0], str) and isinstance(sub[1], str)
    shape = sub[2] if ok else None
    ok = ok and isinstance(shape, list) and len(shape) <= 8
    ok = ok and all(type(n) is int and 0 < n < 2**31 for n in shape)  # type: ignore[union-attr]
    try:
        dtype = np.dtype(sub[1]) if ok else None
    except TypeError:
        dtype = None
    if not ok or dtype is None or dtype.kind not in "biuf" or lanes is None:
        raise ValueError(f"column '{path}': its description as a compressed column is malformed")
    row_shape = tuple(shape)  # type: ignore[arg-type]
    if known is not None and (known.codec, known.dtype, known.row_shape) == (
        sub[0],
        dtype,
        row_shape,
    ):
        known.reattach()
        return known
    return CompressedColumn(backing, path, capacity, row_shape, dtype, sub[0], lanes, attach=True)


class ColumnStorage:
    """A tree of columns with ``capacity`` rows each.

    Parameters
    ----------
    capacity:
        Rows of every column.
    backing:
        Where columns are allocated.
    compress:
        The buffer's canonical ``compress`` setting
        (:func:`~replaybuf.core.compressed.parse_compress`): which new columns
        are :class:`~replaybuf.core.compressed.CompressedColumn`.
    lanes:
        The lane state (compressed columns keep one arena per lane); needed
        when ``compress`` is set.
    """

    def __init__(
        self, capacity: int, backing: Backing, compress: str = "", lanes: Any = None
    ) -> None:
        self.capacity = int(capacity)
        self.backing = backing
        self.compress = compress
        self.lanes = lanes
        self.tree: dict[str, Node] = {}
        self._leaf_count = 0
        # Bumped whenever columns appear or are replaced (row views rebuild on it).
        self.version = 0

    # -- reading ------------------------------------------------------------------------------

    def __contains__(self, key: str) -> bool:
        return key in self.tree

    def keys(self) -> list[str]:
        """Top-level keys, in the order they were first stored."""
        return list(self.tree)

    def column(self, key: str) -> np.ndarray | Batch:
        """The whole column ``key`` (all ``capacity`` rows): an array, or a Batch of views."""
        return _as_batch_value(self.tree[key])

    def gather(self, key: str, index: Any) -> np.ndarray | Batch:
        """Rows ``index`` of column ``key`` (a fresh array or Batch)."""
        return _gather(self.tree[key], index)

    def leaves(self) -> Iterator[tuple[str, np.ndarray]]:
        """Every leaf column with its ``/``-joined path."""
        yield from _walk(self.tree, "")

    def inner_nodes(self) -> Iterator[str]:
        """Paths of every nested node (including empty ones such as ``info`` with no keys)."""
        stack: list[tuple[str, dict[str, Node]]] = [("", self.tree)]
        while stack:
            prefix, node = stack.pop()
            for key, child in node.items():
                if isinstance(child, dict):
                    path = prefix + key
                    yield path
                    stack.append((path + "/", child))

    def rows(self, start: int, stop: int) -> RowsView:
        """A read-only storage over rows ``[start, stop)``; it follows new columns here."""
        return RowsView(self, start, stop)

    @property
    def leaf_count(self) -> int:
        """Number of leaf columns."""
        return self._leaf_count

    @property
    def nbytes(self) -> int:
        """Bytes held by all columns."""
        return sum(arr.nbytes for _, arr in self.leaves())

    # -- writing ------------------------------------------------------------------------------

    def plan(self, data: Mapping[str, Any], rows: int | None) -> WritePlan:
        """Check ``data`` against the columns; raise before anything changes.

        ``rows`` is the leading dimension every value must have, or None for a
        single unstacked transition.
        """
        plan = WritePlan()
        touched = self._plan_node(self.tree, data, rows, "", plan)
        if touched < self._leaf_count:
            plan.untouched = self._untouched(plan)
        # Allocate now, before the caller commits anything: a column too large for
        # memory is refused here (MemoryError naming it), not half-way through a write.
        if plan.new_columns:
            with self.backing.changes():  # the add's new columns in one manifest change
                for _, _, node in plan.new_columns:
                    if isinstance(node, NewColumn):
                        node.array = self._allocate(node)
        return plan

    def write(self, plan: WritePlan, slots: Any) -> None:
        """Carry out a plan at ``slots`` (an int, or an index array of ``rows`` slots)."""
        self._attach_new(plan)
        for target, value in plan.assign:
            column = target.array if type(target) is NewColumn else target
            column[slots] = value  # type: ignore[index]
        if plan.untouched:
            for column in plan.untouched:
                column[slots] = None if column.dtype.kind == "O" else 0

    def _attach_new(self, plan: WritePlan) -> None:
        """Put the columns a plan described (allocated by then) into the tree."""
        if plan.new_columns:
            for parent, key, node in plan.new_columns:
                if isinstance(node, NewColumn):
                    if node.array is None:
                        node.array = self._allocate(node)
                    parent[key] = node.array
                    self._leaf_count += 1
                else:
                    parent[key] = node
            self._schema_changed()

    def write_runs(self, plan: WritePlan, runs: list[tuple[int, int, int]]) -> None:
        """Carry out a plan of stacked rows over contiguous runs of slots: slots
        ``start:stop`` take the rows from ``row`` on, for each ``(start, stop, row)``
        (rows in no run are not written). One copy per column and run."""
        self._attach_new(plan)
        for target, value in plan.assign:
            column = target.array if type(target) is NewColumn else target
            for start, stop, row in runs:
                column[start:stop] = value[row : row + stop - start]  # type: ignore[index]
        if plan.untouched:
            for column in plan.untouched:
                fill = None if column.dtype.kind == "O" else 0
                for start, stop, _ in runs:
                    column[start:stop] = fill

    def add_column(self, key: str, row_shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
        """Allocate a new top-level column of zeros (strings go to an object column)."""
        if key in self.tree:
            raise ValueError(f"key '{key}' is already stored")
        if dtype.kind in "US":
            dtype = np.dtype(object)
        array = self._allocate(NewColumn(key, tuple(row_shape), np.dtype(dtype)))
        self.tree[key] = array
        self._leaf_count += 1
        self._schema_changed()
        return array

    def _allocate(self, node: NewColumn) -> np.ndarray:
        """The array of a new column, or a MemoryError that names it and its size."""
        shape = (self.capacity, *node.row_shape)
        codec = compressed_path(self.compress, node.path, node.row_shape, node.dtype)
        try:
            if codec:
                return CompressedColumn(  # type: ignore[return-value]
                    self.backing,
                    node.path,
                    self.capacity,
                    node.row_shape,
                    node.dtype,
                    codec,
                    self.lanes,
                )
            return self.backing.allocate("columns/" + node.path, shape, node.dtype)
        except (MemoryError, ValueError) as exc:  # ValueError: numpy's "array is too big"
            nbytes = math.prod(shape) * node.dtype.itemsize
            raise MemoryError(
                f"key '{node.path}': cannot allocate its column of {self.capacity} rows "
                f"(shape {shape}, dtype {node.dtype}, {nbytes} bytes): {exc}"
            ) from None

    def load_columns(
        self, tree: Mapping[str, Any], ranges: list[tuple[int, int]] | None = None
    ) -> None:
        """Replace every column by a copy of ``tree``'s (checked, ``capacity`` rows each).

        Only the rows ``ranges`` (``[start, stop)`` pairs; default: all) are
        copied, the others are zero (the rows of slots that hold nothing).
        Leaves are arrays, or column sources with ``read_into(out, ranges)``
        (a file's columns), read straight into the new column; a source with
        ``check_rows(ranges)`` is asked, for every column before any is
        allocated, whether it holds those rows (it raises if not). The copies are
        allocated through the backing; the old columns are released. Memory
        that cannot be had is a MemoryError naming the column and its size.
        """
        rows = [(0, self.capacity)] if ranges is None else [(a, b) for a, b in ranges if b > a]
        nodes: list[Any] = [tree]
        while nodes:
            for value in nodes.pop().values():
                if isinstance(value, Mapping):
                    nodes.append(value)
                elif (check := getattr(value, "check_rows", None)) is not None:
                    check(rows)
        for path, column in list(self.leaves()):
            if type(column) is CompressedColumn:
                for name in column.names():
                    self.backing.release(name)
            else:
                self.backing.release("columns/" + path)
        self.tree = self._copy_node(tree, "", rows)
        self._leaf_count = sum(1 for _ in _walk(self.tree, ""))
        self._schema_changed()

    def _copy_node(
        self, node: Mapping[str, Any], prefix: str, rows: list[tuple[int, int]]
    ) -> dict[str, Node]:
        out: dict[str, Node] = {}
        for key, value in node.items():
            path = prefix + key
            if isinstance(value, Mapping):
                out[key] = self._copy_node(value, path + "/", rows)
                continue
            shape, dtype = tuple(value.shape), np.dtype(value.dtype)
            codec = compressed_path(self.compress, path, shape[1:], dtype) if len(shape) else ""
            if codec:
                column = CompressedColumn(
                    self.backing, path, self.capacity, shape[1:], dtype, codec, self.lanes
                )
                column.fill(value, rows)
                out[key] = column  # type: ignore[assignment]  # it reads like an array
                continue
            try:
                arr = self.backing.allocate("columns/" + path, shape, dtype)
                if isinstance(value, np.ndarray):
                    for lo, hi in rows:
                        arr[lo:hi] = value[lo:hi]
                else:
                    value.read_into(arr, rows)
            except MemoryError as exc:
                nbytes = math.prod(shape) * dtype.itemsize
                raise MemoryError(
                    f"key '{path}': cannot allocate and fill its column (shape {shape}, "
                    f"dtype {dtype}, {nbytes} bytes): {exc or 'out of memory'}"
                ) from None
            out[key] = arr
        return out

    def clear_rows(self, lo: int = 0, hi: int | None = None) -> None:
        """Zero rows ``[lo, hi)`` of every column (None in object columns), in place."""
        for _, column in _walk(self.tree, ""):
            column[lo:hi] = None if column.dtype.hasobject else 0

    def clear_columns(self) -> None:
        """Drop every column (the buffer is empty and forgets its keys)."""
        self.load_columns({})

    def state_dict(self, copy: bool = True) -> dict[str, Any]:
        """The column tree as nested dicts of arrays (copies unless ``copy=False``)."""
        return _copy_tree(self.tree) if copy else _nested(self.tree)

    def _schema_changed(self) -> None:
        self.version += 1
        self.backing.array_epoch += 1
        self.backing.set_meta("columns", _skeleton(self.tree))

    def attach(self) -> None:
        """Rebuild the column tree from the backing (a reopened buffer, or columns that
        another process of a shared buffer added): its ``columns`` meta and arrays."""
        skeleton = self.backing.get_meta("columns") or {}
        # Compressed columns already made are brought up to date in place (views of them
        # stay valid); the other leaves are the backing's arrays.
        known: dict[str, Any] = {
            p: c for p, c in _walk(self.tree, "") if type(c) is CompressedColumn
        }
        self.tree = _from_skeleton(skeleton, self.backing, "", self.capacity, self.lanes, known)
        self._leaf_count = sum(1 for _ in _walk(self.tree, ""))
        self.version += 1
        self.backing.array_epoch += 1

    def _plan_node(
        self,
        node: dict[str, Node],
        data: Mapping[str, Any],
        rows: int | None,
        prefix: str,
        plan: WritePlan,
    ) -> int:
        touched = 0
        for key, value in data.items():
            path = prefix + key
            column = node.get(key)
            sub = _children(value)
            if sub is not None:
                if column is None:
                    fresh: dict[str, Node] = {}
                    self._plan_node(fresh, sub, rows, path + "/", plan)
                    plan.new_columns.append((node, key, fresh))
                elif isinstance(column, dict):
                    touched += self._plan_node(column, sub, rows, path + "/", plan)
                else:
                    raise TypeError(f"key '{path}': stored as an array, got nested data")
                continue
            leaf = as_leaf(value, path)
            if isinstance(column, dict):
                raise TypeError(f"key '{path}': stored as nested data, got an array")
            if column is None:
                new = self._new_column(leaf, rows, path)
                plan.new_columns.append((node, key, new))
                value = leaf[()] if new.dtype.kind == "O" and leaf.ndim == 0 else leaf
                plan.assign.append((new, value))
                continue
            expected = column.shape[1:]
            shape = leaf.shape if rows is None else leaf.shape[1:]
            if shape != expected or (rows is not None and leaf.shape[:1] != (rows,)):
                want = expected if rows is None else (rows, *expected)
                raise ValueError(f"key '{path}': shape {leaf.shape} does not match {want}")
            if leaf.dtype is not column.dtype:
                if not _castable(leaf.dtype, column.dtype):
                    raise TypeError(
                        f"key '{path}': cannot store dtype {leaf.dtype} in a column of dtype "
                        f"{column.dtype} without losing information"
                    )
                if column.dtype.kind != "O":
                    leaf = _cast_to_column(leaf, column.dtype, path)
            plan.assign.append((column, _for_column(leaf, column)))
            touched += 1
        return touched

    def _new_column(self, leaf: np.ndarray, rows: int | None, path: str) -> NewColumn:
        if rows is not None and leaf.shape[:1] != (rows,):
            raise ValueError(f"key '{path}': shape {leaf.shape} lacks the leading dimension {rows}")
        row_shape = leaf.shape if rows is None else leaf.shape[1:]
        dtype = leaf.dtype
        if dtype.kind in "US":
            # Strings go to object columns, so a longer one later is kept whole.
            dtype = np.dtype(object)
        if path in _BOOL_KEYS:
            dtype = np.dtype(bool)
        elif path == "rew" and dtype.kind not in "fc":
            dtype = np.dtype(np.float64)
        return NewColumn(path, row_shape, dtype)

    def _untouched(self, plan: WritePlan) -> list[np.ndarray]:
        written = {id(column) for column, _ in plan.assign}
        return [arr for _, arr in _walk(self.tree, "") if id(arr) not in written]


def _for_column(leaf: np.ndarray, column: np.ndarray) -> Any:
    """The value to assign: an object column stores a 0-d array's element, not the array."""
    if column.dtype.kind == "O" and leaf.ndim == 0:
        return leaf[()]
    return leaf


def _cast_to_column(leaf: np.ndarray, dtype: np.dtype, path: str) -> np.ndarray:
    """``leaf`` (castable ``same_kind``) as an array of the column's ``dtype``, checked.

    The rule for numbers (also in the module docstring): integers must fit a
    narrower integer column (:func:`_check_range`, ValueError); float
    narrowing may round and may turn tiny values subnormal or 0, which is
    accepted, but a finite value that would overflow to ``inf`` is refused
    (TypeError, as every lossy cast is). NaN and infinities stay as they are.
    The cast runs with NumPy's floating-point errors ignored (they are the
    checks' business), so it gives the same result under any ``np.errstate``.
    """
    _check_range(leaf, dtype, path)
    with np.errstate(all="ignore"):
        cast = leaf.astype(dtype)
    if dtype.kind in "fc" and leaf.size:
        overflow = np.isinf(cast)
        if overflow.any():
            overflow &= np.isfinite(leaf)
            if overflow.any():
                bad = leaf.reshape(-1)[np.flatnonzero(overflow.reshape(-1))[0]]
                raise TypeError(
                    f"key '{path}': value {bad.item()!r} overflows the column's dtype {dtype} "
                    "(it would be stored as inf)"
                )
    return cast


def _check_range(leaf: np.ndarray, dtype: np.dtype, path: str) -> None:
    """Integers going into a narrower integer column must fit it (ValueError otherwise).

    Floats are checked by :func:`_cast_to_column`: only a finite value that
    overflows to ``inf`` is refused there; rounding and underflow (to a
    subnormal or 0) are float narrowing, accepted.
    """
    if dtype.kind not in "iu" or leaf.dtype.kind not in "iu" or leaf.size == 0:
        return
    info = np.iinfo(dtype)
    low, high = leaf.min(), leaf.max()
    if low < info.min or high > info.max:
        bad = low if low < info.min else high
        raise ValueError(f"key '{path}': value {bad} does not fit the column's dtype {dtype}")


def _walk(node: dict[str, Node], prefix: str) -> Iterator[tuple[str, np.ndarray]]:
    for key, child in node.items():
        if isinstance(child, dict):
            yield from _walk(child, prefix + key + "/")
        else:
            yield prefix + key, child


def _as_batch_value(node: Node) -> np.ndarray | Batch:
    if isinstance(node, dict):
        return Batch._from_dict({k: _as_batch_value(v) for k, v in node.items()})
    return node


def gather_rows(node: Node, index: Any) -> np.ndarray | Batch:
    """Rows ``index`` of a column or subtree (pooled output memory for large gathers)."""
    return _gather(node, index)


def _gather(node: Node, index: Any) -> np.ndarray | Batch:
    if isinstance(node, dict):
        return Batch._from_dict({k: _gather(v, index) for k, v in node.items()})
    if type(node) is not np.ndarray:  # a compressed column (or a lane's rows of one)
        return node[index]
    if type(index) is np.ndarray:
        # take() is several times faster than fancy indexing for row gathers.
        # Columns are C-contiguous rows, so a row is strides[0] bytes.
        if index.size * node.strides[0] >= _outpool.MIN_BYTES and not node.dtype.hasobject:
            shape = index.shape + node.shape[1:]
            # mode="clip" avoids take's buffered path with out= (slots are in range)
            return node.take(index, axis=0, out=_outpool.empty(shape, node.dtype), mode="clip")
        return node.take(index, axis=0)
    return node[index]


def _slice_tree(node: dict[str, Node], rows: slice) -> dict[str, Node]:
    return {
        k: _slice_tree(v, rows)
        if isinstance(v, dict)
        else (CompressedSlice(v, rows) if type(v) is CompressedColumn else v[rows])
        for k, v in node.items()
    }


def _copy_tree(node: dict[str, Node]) -> dict[str, Any]:
    return {k: _copy_tree(v) if isinstance(v, dict) else v.copy() for k, v in node.items()}


def _nested(node: dict[str, Node]) -> dict[str, Any]:
    return {k: _nested(v) if isinstance(v, dict) else v for k, v in node.items()}


class RowsView(ColumnStorage):
    """Rows ``[start, stop)`` of another storage, read-only; it follows that storage's columns."""

    def __init__(self, owner: ColumnStorage, start: int, stop: int) -> None:
        self._owner = owner
        self._rows = slice(start, stop)
        self.capacity = stop - start
        self._seen = -1
        self._tree: dict[str, Node] = {}

    @property
    def version(self) -> int:  # type: ignore[override]
        """The owner's: the columns this view shows change exactly when the owner's do."""
        return self._owner.version

    @property
    def tree(self) -> dict[str, Node]:  # type: ignore[override]
        if self._seen != self._owner.version:
            self._tree = _slice_tree(self._owner.tree, self._rows)
            self._seen = self._owner.version
        return self._tree

    def plan(self, data: Mapping[str, Any], rows: int | None) -> WritePlan:
        raise TypeError("a lane view is read-only: add through the buffer that owns the lane")
