"""Input layouts of the add path: what is planned once and then recognised cheaply.

An environment step hands a buffer the same *layout* again and again: the
same keys, the same types, dtypes and shapes, the same lane mode. The first
add of a layout goes through the planning path (``ColumnStorage.plan``,
which checks everything, converts what may be converted and explains what
it refuses). When it is written, the writer asks :func:`learn` for the
layout's :class:`Layout`:

- an *extractor*: straight-line Python generated for the layout, which takes
  one input, checks every value's Python type (and an array's dtype, by
  identity) against its column, and returns the argument tuple of the
  compiled commit (step flags, reward, then one value per leaf column), or
  None whenever anything differs (a new key, another dtype, a list);
- the columns of those values, in order, for the commit's descriptor.

Shapes and integer/float ranges are checked by the compiled commit itself
(:mod:`replaybuf.core.commit_kernels`), which returns "slow" on anything the
planning path would convert or refuse, before writing anything. So a value
that takes the compiled path is one that the planning path accepts as it is
and writes the same way.

Once a layout has taken the planning path :data:`COMPILE_AFTER` times (or
its argument types were compiled before in this process), the commit is
specialised for its argument types (numba caches that on disk, so a later
process loads it in milliseconds); from then on its adds take the compiled
path. A layout that cannot take it (an object column, a column the input
leaves out, vector rewards, ...) is remembered as such until the columns
change.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from replaybuf.batch import Batch
from replaybuf.core import commit
from replaybuf.core.compressed import CompressedColumn

__all__ = ["COMPILE_AFTER", "Layout", "learn"]

# Planning-path adds of one layout before its commit is compiled (a compile costs
# about half a second the first time a machine sees a layout's argument types).
COMPILE_AFTER = 64
# Argument-type signatures compiled for one layout at most (inputs that vary in memory
# layout or writability beyond that stay on the planning path).
MAX_SIGNATURES = 4
# Top-level keys the commit itself reads (``done`` is derived, an input ``done`` ignored).
_STEP_KEYS = frozenset({"terminated", "truncated", "rew", "done"})
_REQUIRED = frozenset({"obs", "act", "rew", "terminated", "truncated"})
_OBJECT = np.dtype(object)
_BOOL = np.dtype(bool)
_F64 = np.dtype(np.float64)
_F32 = np.dtype(np.float32)
_INT_SCALARS = (int, np.int8, np.int16, np.int32, np.int64, np.uint8, np.uint16, np.uint32)
_BOOL_SCALARS = (bool, np.bool_)
_FLOAT_SCALARS = (float, np.float32, np.float64)
# The scalar types that reach the compiled commit as one numba type each: a position
# takes the types of one class only (numba would convert the others unsafely).
SCALAR_CLASS: dict[type, str] = {
    bool: "b1",
    np.bool_: "b1",
    int: "i8",
    np.int64: "i8",
    np.int32: "i4",
    np.int16: "i2",
    np.int8: "i1",
    np.uint8: "u1",
    np.uint16: "u2",
    np.uint32: "u4",
    float: "f8",
    np.float64: "f8",
    np.float32: "f4",
}
_CLASS_TYPES: dict[str, tuple[type, ...]] = {}
for _type, _class in SCALAR_CLASS.items():
    _CLASS_TYPES[_class] = (*_CLASS_TYPES.get(_class, ()), _type)
# Signatures compiled in this process: a layout learned again (after its columns
# changed) takes the compiled path at once.
_compiled: set[Any] = set()


def scalar_types(column: np.ndarray) -> frozenset[type]:
    """Python/NumPy scalar types the commit writes into ``column`` (one value per row)."""
    if column.ndim != 1:
        return frozenset()
    kind, size = column.dtype.kind, column.dtype.itemsize
    if kind == "b":
        return frozenset(_BOOL_SCALARS)
    if kind == "i" and size in (4, 8):  # the integer columns the commit writes scalars into
        return frozenset(_BOOL_SCALARS + _INT_SCALARS)
    if kind == "f" and size in (4, 8):
        return frozenset(_BOOL_SCALARS + _INT_SCALARS + _FLOAT_SCALARS)
    return frozenset()


class Layout:
    """One input layout: its extractor, the columns its values go to, what was compiled.

    Attributes
    ----------
    extract:
        ``extract(data)`` gives the commit's arguments after the descriptor
        and output arrays, or None (the planning path takes the add).
    columns:
        The column of each value argument, in order.
    kinds:
        Per argument: ``"array"`` or the scalar type class it takes (:data:`SCALAR_CLASS`).
    ready:
        Whether the commit has been compiled for this layout's inputs.
    entry:
        The compiled entry its adds call (:func:`replaybuf.core.commit.entry`).
    """

    __slots__ = (
        "columns",
        "desc",
        "desc_locking",
        "entry",
        "extract",
        "hits",
        "kinds",
        "ready",
        "signatures",
    )

    def __init__(
        self,
        extract: Any,
        columns: list[Any],
        kinds: tuple[str, ...],
    ) -> None:
        self.extract = extract
        self.columns = columns
        self.kinds = kinds
        self.ready = False
        self.hits = 0
        self.signatures: set[Any] = set()
        self.desc: commit.Descriptor | None = None
        # The descriptor of commits that take the cross-process lock themselves.
        self.desc_locking: commit.Descriptor | None = None
        self.entry: Any = None

    @property
    def compressed(self) -> tuple[CompressedColumn, ...]:
        """The compressed columns among ``columns`` (the commit encodes their values)."""
        return tuple(c for c in self.columns if type(c) is CompressedColumn)


class _Unfit:
    """A layout found not to fit the compiled commit (until the columns change)."""

    ready = False


UNFIT: Any = _Unfit()


def learn(
    layouts: dict[Any, Any],
    key: Any,
    data: Mapping[str, Any],
    tree: Mapping[str, Any],
    leaf_count: int,
    one: bool,
    skip: frozenset[str],
    head: tuple[Any, ...],
) -> None:
    """After a planning-path add of ``data``: count it for its layout, compile when due.

    ``head`` holds the arguments before the extracted ones (the lanes of a
    many-row add), for the compile. ``skip`` names input keys the buffer
    does not store (``obs_next`` when it is ignored).
    """
    layout: Any = layouts.get(key)
    if layout is UNFIT:
        return
    args = None if layout is None else layout.extract(data)
    if args is None:
        if len(layouts) > 64:  # inputs of ever new layouts: keep the table small
            layouts.clear()
        layout = build(key, data, tree, leaf_count, one, skip)
        if layout is None:  # this input's form (a dtype to convert, a list...) is not one
            layouts.pop(key, None)
            return
        layouts[key] = layout
        if layout is UNFIT:
            return
        args = layout.extract(data)
        if args is None:  # cannot happen for the data it was built from; be safe
            layouts[key] = UNFIT
            return
    layout.hits += 1
    kinds = (*(("array",) * len(head)), *layout.kinds)
    signature = _signature(one, kinds, (*head, *args))
    if signature in layout.signatures:
        return
    if signature not in _compiled:
        if layout.hits < COMPILE_AFTER or len(layout.signatures) >= MAX_SIGNATURES:
            return
        try:
            commit.compile_layout(one, kinds, (*head, *args))
        except Exception:  # a type combination the kernels cannot take: stay planned
            layouts[key] = UNFIT
            return
        _compiled.add(signature)
    layout.entry = commit.entry(one, kinds)
    layout.signatures.add(signature)
    layout.ready = True


def _signature(one: bool, kinds: tuple[str, ...], args: tuple[Any, ...]) -> Any:
    import numba

    return (one, kinds, tuple(numba.typeof(a) for a in args))


def build(
    key: Any,
    data: Mapping[str, Any],
    tree: Mapping[str, Any],
    leaf_count: int,
    one: bool,
    skip: frozenset[str],
) -> Any:
    """The :class:`Layout` of inputs like ``data`` (keys in this order); :data:`UNFIT` if
    no input with these keys can take the compiled commit (the columns do not fit it);
    None if this one cannot (a value to convert, a list, ...) but others may."""
    if not _REQUIRED <= data.keys():
        return UNFIT
    steps: list[Any] = [tree.get(k) for k in ("terminated", "truncated", "done", "rew")]
    if not all(type(c) is np.ndarray and c.ndim == 1 for c in steps):
        return UNFIT
    if any(c.dtype != _BOOL for c in steps[:3]) or steps[3].dtype not in (_F64, _F32):
        return UNFIT
    gen = _Source(one)
    if not (
        gen.flag("terminated", data["terminated"])
        and gen.flag("truncated", data["truncated"])
        and gen.reward(data["rew"])
    ):
        return None
    covered = 4
    for name in data:
        if name in _STEP_KEYS or name in skip:
            continue
        got = gen.value(name, data[name], tree.get(name), "d")
        if got == _NO_COLUMN:
            return UNFIT
        if got < 0:
            return None
        covered += got
    if covered != leaf_count:
        return UNFIT  # this layout leaves columns out: the planning path zero-fills them
    return Layout(gen.compile(), gen.columns, tuple(gen.kinds))


class _Source:
    """Writes the extractor's source: constants are bound by position, never inlined.

    Each argument takes the form the sample input had: an array (of its
    column's dtype), or a scalar of the sample's type class, so that the
    numba type of every scalar argument is fixed (``kinds``).
    """

    def __init__(self, one: bool) -> None:
        self.one = one
        self.lines: list[str] = []
        self.consts: dict[str, Any] = {
            "nd": np.ndarray,
            "Bt": Batch,
            "MISSING": _MISSING,
            "LO": -(2**63),
            "HI": 2**63 - 1,
            "empty_rows": _empty_rows,
        }
        self.args: list[str] = []
        self.kinds: list[str] = []
        self.columns: list[Any] = []
        self._n = 0

    def _const(self, value: Any) -> str:
        name = f"C{self._n}"
        self._n += 1
        self.consts[name] = value
        return name

    def _take(self, a: str, sample: Any, dtype: np.dtype | None, scalars: frozenset[type]) -> bool:
        """Lines that check argument ``a`` (read already) has the form ``sample`` has:
        an ndarray of ``dtype`` (any dtype when None), or a scalar of its class."""
        if type(sample) is np.ndarray:
            if dtype is not None and sample.dtype != dtype:
                return False
            want = self._const(sample.dtype if dtype is None else dtype)
            self.lines += [f"if type({a}) is not nd or {a}.dtype is not {want}:", "    return None"]
            self.kinds.append("array")
            return True
        cls = SCALAR_CLASS.get(type(sample))
        if cls is None or type(sample) not in scalars:
            return False
        members = [t for t in _CLASS_TYPES[cls] if t in scalars]
        test = " and ".join(f"t is not {self._const(t)}" for t in members)
        self.lines += [f"t = type({a})", f"if {test}:", "    return None"]
        if int in members:  # a Python int beyond int64 would reach numba as another type
            self.lines += [f"if t is int and not LO <= {a} <= HI:", "    return None"]
        self.kinds.append(cls)
        return True

    def flag(self, key: str, sample: Any) -> bool:
        a = f"a{len(self.args)}"
        self.args.append(a)
        self.lines.append(f"{a} = d[{self._const(key)}]")
        if self.one and type(sample) is np.ndarray and sample.shape:
            return False
        return self._take(a, sample, _BOOL, frozenset(_BOOL_SCALARS) if self.one else frozenset())

    def reward(self, sample: Any) -> bool:
        a = f"a{len(self.args)}"
        self.args.append(a)
        self.lines.append(f"{a} = d[{self._const('rew')}]")
        if type(sample) is np.ndarray:
            if sample.dtype not in (_F64, _F32) or sample.ndim != (0 if self.one else 1):
                return False
            return self._take(a, sample, None, frozenset())
        if not self.one:
            return False
        return self._take(a, sample, None, frozenset(_FLOAT_SCALARS + _INT_SCALARS + _BOOL_SCALARS))

    def value(self, key: str, value: Any, node: Any, src: str) -> int:
        """Lines that take ``src[key]`` into the arguments; the leaves covered, -1 if unfit."""
        k = self._const(key)
        if isinstance(node, dict):
            return self._nested(k, value, node, src)
        packed = type(node) is CompressedColumn  # encoded inside the commit: arrays only
        if not packed and (type(node) is not np.ndarray or node.dtype.hasobject):
            return _NO_COLUMN
        if node.ndim - 1 > 6:
            return _NO_COLUMN
        a = f"a{len(self.args)}"
        self.args.append(a)
        self.columns.append(node)
        self.lines.append(f"{a} = {src}[{k}]" if src == "d" else f"{a} = {src}.get({k}, MISSING)")
        scalars = scalar_types(node) if self.one and not packed else frozenset()
        return 1 if self._take(a, value, node.dtype, scalars) else -1

    def _nested(self, k: str, value: Any, node: dict[str, Any], src: str) -> int:
        m = f"m{self._n}"
        self._n += 1
        get = f"{src}[{k}]" if src == "d" else f"{src}.get({k}, MISSING)"
        self.lines += [
            f"v = {get}",
            "t = type(v)",
            "if t is Bt:",
            f"    {m} = v.__dict__",
            "elif t is dict:",
            f"    {m} = v",
        ]
        if not node:  # no columns under it: the input must hold nothing either
            self.lines += [
                "elif empty_rows(v):",
                f"    {m} = None",
                "else:",
                "    return None",
                f"if {m}:",
                "    return None",
            ]
            return 0 if _holds_nothing(value) else -1
        self.lines += ["else:", "    return None"]
        sub = value.__dict__ if isinstance(value, Batch) else value
        if not isinstance(sub, Mapping) or set(sub) != set(node):
            return -1
        self.lines += [f"if len({m}) != {len(node)}:", "    return None"]
        covered = 0
        for name in node:
            got = self.value(name, sub[name], node[name], m)
            if got < 0:
                return got
            covered += got
        return covered

    def compile(self) -> Any:
        body = "".join(f"    {line}\n" for line in self.lines)
        source = f"def extract(d):\n{body}    return ({', '.join(self.args)},)\n"
        exec(compile(source, "<replaybuf layout>", "exec"), self.consts)  # no user data in source
        return self.consts["extract"]


_MISSING: Any = object()
# What Source.value gives for a column the commit cannot write (objects, deep rows).
_NO_COLUMN = -2


def _empty_rows(value: Any) -> bool:
    """Whether ``value`` is rows of empty dicts (``np.array([{}] * n)``, as the spec writes
    ``info``): one dict object repeated, or equal empty dicts."""
    if type(value) is np.ndarray:
        if value.dtype is not _OBJECT or value.ndim != 1:
            return False
        items = value.tolist()
    elif type(value) is list:
        items = value
    else:
        return False
    if not items:
        return False
    first = items[0]
    return type(first) is dict and not first and items.count(first) == len(items)


def _holds_nothing(value: Any) -> bool:
    if isinstance(value, Batch):
        return not value.__dict__
    if isinstance(value, dict):
        return not value
    return _empty_rows(value)
