"""Reading pickles without running them: a pickle machine with an allow-list.

Files written by Tianshou's ``save_hdf5`` hold pickles (its generator, its
priority tree, a vector buffer's sub-buffers, object columns). ``pickle.loads``
would run whatever a file names; :func:`decode` runs nothing. It walks the
opcodes (tokenised by :func:`pickletools.genops`, which executes nothing) with
its own stack and memo, and builds only:

- plain values: None, bools, ints, floats, complex numbers, str, bytes, and
  lists, tuples, dicts, sets and frozensets of values;
- NumPy arrays and scalars from their raw bytes (``_reconstruct`` and
  ``ndarray.__setstate__``, ``_frombuffer``, ``scalar``) with dtypes of plain
  kinds (bools, numbers, bytes, text, objects); an object array holds the
  values decoded here, never anything else;
- :class:`Record` s: inert records (a class name and its state dict) for the
  classes in :data:`RECORD_CLASSES` (Tianshou's buffers, ``Batch``,
  ``SegmentTree``) and for ``RandomState`` / ``MT19937`` states.

Any other global is pushed as an inert :class:`Foreign` (nothing is imported)
and any call of it, or of an allow-listed name with arguments it does not
take, yields another :class:`Foreign` holding the call; :func:`first_foreign`
finds them in a result, so the caller refuses (or drops) that value. Malformed
data (truncated, garbled, inconsistent sizes) raises :class:`PickleDataError`.
"""

from __future__ import annotations

import math
import pickletools
import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "RECORD_CLASSES",
    "Foreign",
    "PickleDataError",
    "Record",
    "decode",
    "first_foreign",
]

# Classes rebuilt as Records: (module, name) -> the class name a Record carries.
RECORD_CLASSES: dict[tuple[str, str], str] = {
    **{
        (module, name): name
        for module in ("tianshou.data.buffer.buffer_base", "tianshou.data.buffer.base")
        for name in ("ReplayBuffer",)
    },
    ("tianshou.data.buffer.prio", "PrioritizedReplayBuffer"): "PrioritizedReplayBuffer",
    ("tianshou.data.buffer.her", "HERReplayBuffer"): "HERReplayBuffer",
    ("tianshou.data.buffer.manager", "ReplayBufferManager"): "ReplayBufferManager",
    ("tianshou.data.buffer.vecbuf", "VectorReplayBuffer"): "VectorReplayBuffer",
    ("tianshou.data.batch", "Batch"): "Batch",
    ("tianshou.data.utils.segtree", "SegmentTree"): "SegmentTree",
}
RANDOM_STATE = "RandomState"
BIT_GENERATOR = "MT19937"


class PickleDataError(ValueError):
    """The bytes are not a well-formed pickle of allowed values (message says where)."""


@dataclass(eq=False)
class Record:
    """An object of an allow-listed class, as its class name and its state (never built)."""

    cls: str
    state: dict[str, Any] = field(default_factory=dict)


@dataclass(eq=False)
class Foreign:
    """Something outside the allow-list: a global (``module.name``), or a call of one.

    Nothing of it was imported or run; ``what`` says what the pickle asked for.
    """

    what: str


@dataclass(eq=False)
class _Name:
    """An allow-listed global as pushed on the stack (a callable or a class marker)."""

    module: str
    name: str


@dataclass(eq=False)
class _Pending:
    """A value finished by the BUILD that follows (an array or a dtype awaiting its state)."""

    kind: str  # "array" or "dtype"
    spec: Any = None


_NUMPY_CORE = ("numpy.core.multiarray", "numpy._core.multiarray")
_NUMPY_NUMERIC = ("numpy.core.numeric", "numpy._core.numeric")
_BUILTINS = ("builtins", "__builtin__")
_ALLOWED: frozenset[tuple[str, str]] = frozenset(
    {
        *((m, n) for m in _NUMPY_CORE for n in ("_reconstruct", "scalar")),
        *((m, "_frombuffer") for m in _NUMPY_NUMERIC),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.random._pickle", "__randomstate_ctor"),
        ("numpy.random._pickle", "__bit_generator_ctor"),
        ("numpy.random._mt19937", "MT19937"),
        *((m, n) for m in _BUILTINS for n in ("set", "frozenset", "bytearray", "bytes")),
        *((m, n) for m in _BUILTINS for n in ("complex", "object")),
        ("_codecs", "encode"),
        ("copyreg", "_reconstructor"),
        ("copy_reg", "_reconstructor"),
        ("collections", "OrderedDict"),
    }
)
# Dtype strings an array may have: bools, numbers, bytes, text and objects.
_DTYPE_SPEC = re.compile(r"^[biufcSUO]\d{0,9}$")
_BIG = 1 << 62


def decode(data: bytes) -> Any:
    """The value the pickle ``data`` holds, rebuilt from allow-listed parts only.

    Raises :class:`PickleDataError` for malformed data. Values outside the
    allow-list come back as :class:`Foreign` records (see :func:`first_foreign`).

    Examples
    --------
    >>> import pickle
    >>> import numpy as np
    >>> decode(pickle.dumps({"a": np.arange(3), "b": [1.5, None]}))
    {'a': array([0, 1, 2]), 'b': [1.5, None]}
    >>> import os
    >>> class Evil:
    ...     def __reduce__(self):
    ...         return (os.system, ("echo pwned",))
    >>> decode(pickle.dumps(Evil()))
    Foreign(what="a call of posix.system with ('echo pwned',)")
    """
    try:
        return _Machine(bytes(data)).run()
    except PickleDataError:
        raise
    except (ValueError, TypeError, KeyError, IndexError, OverflowError, MemoryError) as exc:
        raise PickleDataError(f"malformed pickle ({type(exc).__name__}: {exc})") from None
    except RecursionError:
        raise PickleDataError("malformed pickle (nested too deeply)") from None


def first_foreign(value: Any) -> tuple[str, Foreign] | None:
    """``(path, item)`` of the first :class:`Foreign` inside ``value``, or None if there is none.

    The path reads like ``[0]._meta.info`` (items, keys, record fields).
    Shared and cyclic parts are visited once.

    Examples
    --------
    >>> first_foreign({"a": [1, Foreign("os.system")]})
    ('.a[1]', Foreign(what='os.system'))
    >>> first_foreign([1, 2]) is None
    True
    """
    for path, item in _walk(value):
        if isinstance(item, Foreign):
            return path, item
        if isinstance(item, _Name):  # a bare reference to an allowed global, as data
            return path, Foreign(f"{item.module}.{item.name}")
    return None


def _walk(value: Any) -> Any:
    """Every part of ``value`` with its path, depth first; shared parts once."""
    seen: set[int] = set()
    todo: list[tuple[str, Any]] = [("", value)]
    while todo:
        path, item = todo.pop()
        yield path, item
        if id(item) in seen:
            continue
        if isinstance(item, list | tuple | set | frozenset):
            seen.add(id(item))
            todo.extend((f"{path}[{i}]", v) for i, v in reversed(list(enumerate(item))))
        elif isinstance(item, dict):
            seen.add(id(item))
            todo.extend((f"{path}.{k}", v) for k, v in reversed(list(item.items())))
        elif isinstance(item, Record):
            seen.add(id(item))
            todo.extend((f"{path}.{k}", v) for k, v in reversed(list(item.state.items())))
        elif isinstance(item, np.ndarray) and item.dtype.hasobject:
            seen.add(id(item))
            flat = item.reshape(-1)
            todo.extend((f"{path}[{i}]", flat[i]) for i in range(len(flat) - 1, -1, -1))


def _describe(value: Any) -> str:
    """A short description for messages (never a repr of arbitrary data)."""
    if isinstance(value, _Name):
        return f"{value.module}.{value.name}"
    if isinstance(value, Foreign):
        return value.what
    if isinstance(value, str | int | float | bool) or value is None:
        text = repr(value)
        return text if len(text) <= 60 else text[:57] + "..."
    if isinstance(value, tuple):
        inner = ", ".join(_describe(v) for v in value[:4])
        return f"({inner}{', ...' if len(value) > 4 else ''}{',' if len(value) == 1 else ''})"
    return type(value).__name__


class _Machine:
    """The pickle machine: a stack, a mark stack and a memo, driven by the opcodes."""

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.stack: list[Any] = []
        self.marks: list[list[Any]] = []
        self.memo: dict[int, Any] = {}
        # Memo keys of each value still pending a BUILD, so BUILD can update them.
        self.pending_keys: dict[int, list[int]] = {}

    def run(self) -> Any:
        if not self.data:
            raise PickleDataError("empty pickle")
        end = -1
        for op, arg, pos in pickletools.genops(self.data):
            handler = _OPS.get(op.name)
            if handler is None:
                raise PickleDataError(f"opcode {op.name} at byte {pos} is not allowed")
            if op.name == "STOP":
                end = pos if pos is not None else -1
                break
            handler(self, arg)
        if end < 0:
            raise PickleDataError("pickle ends before its STOP opcode")
        if end + 1 != len(self.data):
            raise PickleDataError(f"{len(self.data) - end - 1} bytes follow the pickle's STOP")
        if len(self.stack) != 1 or self.marks:
            raise PickleDataError("pickle leaves a malformed stack")
        value = self.stack[0]
        for path, item in _walk(value):
            if isinstance(item, _Pending):
                raise PickleDataError(f"pickle leaves an unfinished {item.kind} at {path or 'top'}")
        return value

    # -- stack helpers ------------------------------------------------------------------------

    def pop(self) -> Any:
        if not self.stack:
            raise PickleDataError("pickle pops an empty stack")
        return self.stack.pop()

    def pop_mark(self) -> list[Any]:
        if not self.marks:
            raise PickleDataError("pickle closes a mark it never set")
        items = self.stack
        self.stack = self.marks.pop()
        return items

    def top(self) -> Any:
        if not self.stack:
            raise PickleDataError("pickle reads an empty stack")
        return self.stack[-1]

    def memoize(self, key: int) -> None:
        value = self.top()
        self.memo[key] = value
        if isinstance(value, _Pending):
            self.pending_keys.setdefault(id(value), []).append(key)

    def get(self, key: int) -> None:
        if key not in self.memo:
            raise PickleDataError(f"pickle reads memo entry {key}, which was never stored")
        self.stack.append(self.memo[key])

    # -- objects ------------------------------------------------------------------------------

    def global_(self, module: str, name: str) -> None:
        if not isinstance(module, str) or not isinstance(name, str):
            raise PickleDataError("a global's module and name must be text")
        if (module, name) in RECORD_CLASSES or (module, name) in _ALLOWED:
            self.stack.append(_Name(module, name))
        else:
            self.stack.append(Foreign(f"{module}.{name}"))

    def call(self, func: Any, args: Any) -> Any:
        """What calling ``func(*args)`` rebuilds, for the allow-listed calls only."""
        if not isinstance(args, tuple):
            raise PickleDataError(f"call of {_describe(func)} with arguments that are not a tuple")
        if not isinstance(func, _Name):
            return Foreign(f"a call of {_describe(func)} with {_describe(args)}")
        key = (func.module, func.name)
        out = _call_allowed(key, args)
        if out is _REFUSED:
            return Foreign(f"a call of {_describe(func)} with {_describe(args)}")
        return out

    def build(self, state: Any) -> None:
        obj = self.pop()
        if isinstance(obj, Record):
            _set_record_state(obj, state)
            self.stack.append(obj)
        elif isinstance(obj, _Pending):
            done = _finish(obj, state)
            for key in self.pending_keys.pop(id(obj), []):
                self.memo[key] = done
            self.stack.append(done)
        elif isinstance(obj, Foreign):
            self.stack.append(obj)  # stays inert: its state is never applied
        else:
            raise PickleDataError(f"BUILD on a {type(obj).__name__}, which takes no state")


_REFUSED: Any = object()


def _call_allowed(key: tuple[str, str], args: tuple[Any, ...]) -> Any:
    module, name = key
    if key in RECORD_CLASSES:  # copyreg-free protocol 0/1 pickles call the class
        return _REFUSED
    if name == "_reconstruct" and module in _NUMPY_CORE:
        cls = args[0] if args else None
        if not (isinstance(cls, _Name) and (cls.module, cls.name) == ("numpy", "ndarray")):
            return _REFUSED
        return _Pending("array")
    if name == "scalar" and module in _NUMPY_CORE:
        return _scalar(args)
    if name == "_frombuffer" and module in _NUMPY_NUMERIC:
        return _frombuffer(args)
    if key == ("numpy", "dtype"):
        if not args or not isinstance(args[0], str) or not _DTYPE_SPEC.match(args[0]):
            return _REFUSED
        return _Pending("dtype", args[0])
    if key == ("numpy.random._pickle", "__bit_generator_ctor"):
        if args not in (("MT19937",), ()) and not (
            len(args) == 1 and _is_name(args[0], "numpy.random._mt19937", "MT19937")
        ):
            return _REFUSED
        return Record(BIT_GENERATOR)
    if key == ("numpy.random._pickle", "__randomstate_ctor"):
        ok = all(
            a == "MT19937"
            or _is_name(a, "numpy.random._mt19937", "MT19937")
            or _is_name(a, "numpy.random._pickle", "__bit_generator_ctor")
            or (isinstance(a, Record) and a.cls == BIT_GENERATOR)
            for a in args
        )
        return Record(RANDOM_STATE) if ok and len(args) <= 2 else _REFUSED
    if key in (("copyreg", "_reconstructor"), ("copy_reg", "_reconstructor")):
        if len(args) == 3 and isinstance(args[0], _Name) and args[2] is None:
            cls = (args[0].module, args[0].name)
            if cls in RECORD_CLASSES and _is_builtin(args[1], "object"):
                return _new_record(cls)
        return _REFUSED
    if module in _BUILTINS:
        return _builtin(name, args)
    if key == ("collections", "OrderedDict"):
        return {} if args == () else _REFUSED
    if key == ("_codecs", "encode"):
        if len(args) == 2 and isinstance(args[0], str) and args[1] in ("latin1", "latin-1"):
            return args[0].encode("latin-1")
        return _REFUSED
    return _REFUSED


def _is_name(value: Any, module: str, name: str) -> bool:
    return isinstance(value, _Name) and (value.module, value.name) == (module, name)


def _is_builtin(value: Any, name: str) -> bool:
    return isinstance(value, _Name) and value.module in _BUILTINS and value.name == name


def _new_record(cls: tuple[str, str]) -> Record:
    return Record(RECORD_CLASSES[cls])


def _builtin(name: str, args: tuple[Any, ...]) -> Any:
    if name in ("set", "frozenset") and len(args) <= 1:
        items = list(args[0]) if args else []
        return set(items) if name == "set" else frozenset(items)
    if name == "bytearray" and len(args) <= 1 and all(isinstance(a, bytes) for a in args):
        return bytes(args[0]) if args else b""
    if name == "bytes" and not args:
        return b""
    if name == "complex" and len(args) <= 2 and all(_is_real(a) for a in args):
        return complex(*args)
    return _REFUSED


def _is_real(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _set_record_state(record: Record, state: Any) -> None:
    slots = None
    if isinstance(state, tuple) and len(state) == 2:
        state, slots = state
    if slots is not None and not isinstance(slots, dict):
        slots = {"_extra_state": slots}  # kept, so that first_foreign sees what it holds
    for part in (state, slots):
        if part is None:
            continue
        if not isinstance(part, dict) or not all(isinstance(k, str) for k in part):
            raise PickleDataError(f"the state of a {record.cls} is not a dict of names")
        record.state.update(part)


def _checked_dtype(value: Any) -> np.dtype[Any]:
    if not isinstance(value, np.dtype):
        raise PickleDataError(f"an array's dtype is a {type(value).__name__}, not a dtype")
    return value


def _shape(value: Any) -> tuple[int, ...]:
    if not isinstance(value, tuple) or len(value) > 32:
        raise PickleDataError("an array's shape is not a tuple of at most 32 sizes")
    for n in value:
        if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n < _BIG:
            raise PickleDataError("an array's shape holds a size that is not a count")
    if math.prod(value) >= _BIG:
        raise PickleDataError("an array's shape is beyond any memory")
    return value


def _from_bytes(raw: Any, dtype: np.dtype[Any], shape: tuple[int, ...], order: str) -> np.ndarray:
    if not isinstance(raw, bytes):
        raise PickleDataError("an array's data is not bytes")
    if dtype.hasobject:
        raise PickleDataError("an object array's data is raw bytes")
    need = math.prod(shape) * dtype.itemsize
    if len(raw) != need:
        raise PickleDataError(f"an array of shape {shape} and dtype {dtype} has {len(raw)} bytes")
    if dtype.itemsize == 0:
        return np.zeros(shape, dtype=dtype)
    return np.frombuffer(raw, dtype=dtype).reshape(shape, order=order)  # type: ignore[call-overload]


def _finish(pending: _Pending, state: Any) -> Any:
    if pending.kind == "dtype":
        return _finish_dtype(pending.spec, state)
    # ndarray.__setstate__: (version, shape, dtype, is_fortran, data), version optional
    if isinstance(state, tuple) and len(state) == 5:
        state = state[1:]
    if not isinstance(state, tuple) or len(state) != 4:
        raise PickleDataError("an array's state is not (shape, dtype, is_fortran, data)")
    shape, dtype, fortran, raw = _shape(state[0]), _checked_dtype(state[1]), state[2], state[3]
    if not isinstance(fortran, bool):
        raise PickleDataError("an array's order flag is not a bool")
    order: Any = "F" if fortran else "C"
    if not dtype.hasobject:
        return _from_bytes(raw, dtype, shape, order)
    if not isinstance(raw, list) or len(raw) != math.prod(shape):
        raise PickleDataError(f"an object array of shape {shape} does not list its items")
    out = np.empty(len(raw), dtype=object)
    for i, item in enumerate(raw):
        out[i] = item
    return out.reshape(shape, order=order)


def _finish_dtype(spec: str, state: Any) -> np.dtype[Any]:
    # (version, byte order, subarray, names, fields, elsize, alignment, flags)
    if not isinstance(state, tuple) or len(state) not in (8, 9) or state[0] not in (3, 4):
        raise PickleDataError(f"the state of dtype {spec!r} is not a plain dtype's")
    order, sub, names, fields, elsize = state[1:6]
    if sub is not None or names is not None or fields is not None:
        raise PickleDataError(f"dtype {spec!r} is structured or a sub-array")
    if order not in ("<", ">", "|", "="):
        raise PickleDataError(f"dtype {spec!r} has byte order {order!r}")
    dtype = np.dtype(spec)
    if order in "<>":
        dtype = dtype.newbyteorder(order)
    if elsize != -1 and elsize != dtype.itemsize:
        raise PickleDataError(f"dtype {spec!r} claims {elsize} bytes an item")
    return dtype


def _scalar(args: tuple[Any, ...]) -> Any:
    if len(args) not in (1, 2):
        return _REFUSED
    dtype = _checked_dtype(args[0])
    if dtype.hasobject:
        return args[1] if len(args) == 2 else None
    if len(args) != 2:
        return _REFUSED
    return _from_bytes(args[1], dtype, (), "C")[()]


def _frombuffer(args: tuple[Any, ...]) -> Any:
    if len(args) != 4 or args[3] not in ("C", "F"):
        return _REFUSED
    return _from_bytes(args[0], _checked_dtype(args[1]), _shape(args[2]), args[3])


# -- opcodes ----------------------------------------------------------------------------------


def _append(m: _Machine, value: Any) -> None:
    m.stack.append(value)


def _text_int(m: _Machine, arg: Any) -> None:
    # protocol 0 writes True/False as the ints "01"/"00"; genops gives bools then
    m.stack.append(arg)


def _tuple(n: int) -> Any:
    def op(m: _Machine, _arg: Any) -> None:
        if len(m.stack) < n:
            raise PickleDataError("pickle builds a tuple from too few items")
        items = tuple(m.stack[len(m.stack) - n :]) if n else ()
        del m.stack[len(m.stack) - n :]
        m.stack.append(items)

    return op


def _appends(m: _Machine, _arg: Any) -> None:
    items = m.pop_mark()
    target = m.top()
    if not isinstance(target, list):
        raise PickleDataError("APPENDS on something that is not a list")
    target.extend(items)


def _append_one(m: _Machine, _arg: Any) -> None:
    item = m.pop()
    target = m.top()
    if not isinstance(target, list):
        raise PickleDataError("APPEND on something that is not a list")
    target.append(item)


def _setitems(m: _Machine, _arg: Any) -> None:
    items = m.pop_mark()
    target = m.top()
    if not isinstance(target, dict) or len(items) % 2:
        raise PickleDataError("SETITEMS on something that is not a dict, or an odd count")
    for i in range(0, len(items), 2):
        target[items[i]] = items[i + 1]


def _setitem(m: _Machine, _arg: Any) -> None:
    value, key = m.pop(), m.pop()
    target = m.top()
    if not isinstance(target, dict):
        raise PickleDataError("SETITEM on something that is not a dict")
    target[key] = value


def _additems(m: _Machine, _arg: Any) -> None:
    items = m.pop_mark()
    target = m.top()
    if not isinstance(target, set):
        raise PickleDataError("ADDITEMS on something that is not a set")
    target.update(items)


def _dict_from_mark(m: _Machine, _arg: Any) -> None:
    items = m.pop_mark()
    if len(items) % 2:
        raise PickleDataError("DICT with an odd number of items")
    m.stack.append({items[i]: items[i + 1] for i in range(0, len(items), 2)})


def _mark(m: _Machine, _arg: Any) -> None:
    m.marks.append(m.stack)
    m.stack = []


def _pop(m: _Machine, _arg: Any) -> None:
    m.pop()


def _pop_mark(m: _Machine, _arg: Any) -> None:
    m.pop_mark()


def _dup(m: _Machine, _arg: Any) -> None:
    m.stack.append(m.top())


def _memoize(m: _Machine, _arg: Any) -> None:
    m.memoize(len(m.memo))


def _put(m: _Machine, arg: Any) -> None:
    m.memoize(int(arg))


def _get(m: _Machine, arg: Any) -> None:
    m.get(int(arg))


def _global(m: _Machine, arg: Any) -> None:
    module, _, name = str(arg).partition(" ")
    m.global_(module, name)


def _stack_global(m: _Machine, _arg: Any) -> None:
    name, module = m.pop(), m.pop()
    m.global_(module, name)


def _reduce(m: _Machine, _arg: Any) -> None:
    args, func = m.pop(), m.pop()
    m.stack.append(m.call(func, args))


def _newobj(m: _Machine, _arg: Any) -> None:
    args, cls = m.pop(), m.pop()
    m.stack.append(_new(cls, args, {}))


def _newobj_ex(m: _Machine, _arg: Any) -> None:
    kwargs, args, cls = m.pop(), m.pop(), m.pop()
    m.stack.append(_new(cls, args, kwargs))


def _new(cls: Any, args: Any, kwargs: Any) -> Any:
    if isinstance(cls, _Name) and (cls.module, cls.name) in RECORD_CLASSES:
        if args == () and kwargs == {}:
            return _new_record((cls.module, cls.name))
    return Foreign(f"an object of {_describe(cls)} made with {_describe(args)}")


def _build(m: _Machine, _arg: Any) -> None:
    state = m.pop()
    m.build(state)


def _frozenset(m: _Machine, _arg: Any) -> None:
    items = m.pop_mark()  # first: it swaps m.stack
    m.stack.append(frozenset(items))


def _list_from_mark(m: _Machine, _arg: Any) -> None:
    items = m.pop_mark()  # first: it swaps m.stack
    m.stack.append(list(items))


def _tuple_from_mark(m: _Machine, _arg: Any) -> None:
    items = m.pop_mark()  # first: it swaps m.stack
    m.stack.append(tuple(items))


def _ascii(m: _Machine, arg: Any) -> None:
    # Python 2 str: read as ASCII text, as pickle.loads does by default
    raw = arg if isinstance(arg, bytes) else str(arg).encode("latin-1")
    m.stack.append(raw.decode("ascii"))


def _bytes(m: _Machine, arg: Any) -> None:
    m.stack.append(bytes(arg))


def _nothing(m: _Machine, _arg: Any) -> None:
    return None


_OPS: dict[str, Any] = {
    "PROTO": _nothing,
    "FRAME": _nothing,
    "STOP": _nothing,
    "MARK": _mark,
    "POP": _pop,
    "POP_MARK": _pop_mark,
    "DUP": _dup,
    "NONE": lambda m, a: _append(m, None),
    "NEWTRUE": lambda m, a: _append(m, True),
    "NEWFALSE": lambda m, a: _append(m, False),
    "INT": _text_int,
    "BININT": _append,
    "BININT1": _append,
    "BININT2": _append,
    "LONG": _append,
    "LONG1": _append,
    "LONG4": _append,
    "FLOAT": _append,
    "BINFLOAT": _append,
    "STRING": _ascii,
    "BINSTRING": _ascii,
    "SHORT_BINSTRING": _ascii,
    "BINBYTES": _bytes,
    "SHORT_BINBYTES": _bytes,
    "BINBYTES8": _bytes,
    "BYTEARRAY8": _bytes,
    "UNICODE": _append,
    "BINUNICODE": _append,
    "SHORT_BINUNICODE": _append,
    "BINUNICODE8": _append,
    "EMPTY_TUPLE": _tuple(0),
    "TUPLE1": _tuple(1),
    "TUPLE2": _tuple(2),
    "TUPLE3": _tuple(3),
    "TUPLE": _tuple_from_mark,
    "EMPTY_LIST": lambda m, a: _append(m, []),
    "LIST": _list_from_mark,
    "APPEND": _append_one,
    "APPENDS": _appends,
    "EMPTY_DICT": lambda m, a: _append(m, {}),
    "DICT": _dict_from_mark,
    "SETITEM": _setitem,
    "SETITEMS": _setitems,
    "EMPTY_SET": lambda m, a: _append(m, set()),
    "ADDITEMS": _additems,
    "FROZENSET": _frozenset,
    "GET": _get,
    "BINGET": _get,
    "LONG_BINGET": _get,
    "PUT": _put,
    "BINPUT": _put,
    "LONG_BINPUT": _put,
    "MEMOIZE": _memoize,
    "GLOBAL": _global,
    "STACK_GLOBAL": _stack_global,
    "REDUCE": _reduce,
    "NEWOBJ": _newobj,
    "NEWOBJ_EX": _newobj_ex,
    "BUILD": _build,
}
# Not here, so refused: INST and OBJ (protocol 0/1 class calls), PERSID/BINPERSID
# (persistent ids), EXT1/2/4 (the copyreg extension registry), NEXT_BUFFER and
# READONLY_BUFFER (out-of-band buffers).
