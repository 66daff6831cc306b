"""The calls :mod:`replaybuf.io.safe_pickle` rebuilds: NumPy arrays, dtypes and scalars,
generator states, records of allow-listed classes and a few builtins.

Each function takes the arguments a pickle passes and returns the value, or
:data:`REFUSED` when the call is outside what it rebuilds (the machine then
keeps it as an inert ``Foreign``); malformed arguments raise
``PickleDataError``. Memory is charged to the machine (``m.charge``) before
anything is allocated, and containers are registered with it (``m.made``),
so that their nesting depth is known.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from replaybuf.io.safe_pickle import _Machine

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
MAX_DEPTH = 100  # levels of nesting a value may have (see replaybuf.io.safe_pickle)

NUMPY_CORE = ("numpy.core.multiarray", "numpy._core.multiarray")
NUMPY_NUMERIC = ("numpy.core.numeric", "numpy._core.numeric")
BUILTINS = ("builtins", "__builtin__")
ALLOWED: frozenset[tuple[str, str]] = frozenset(
    {
        *((m, n) for m in NUMPY_CORE for n in ("_reconstruct", "scalar")),
        *((m, "_frombuffer") for m in NUMPY_NUMERIC),
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.random._pickle", "__randomstate_ctor"),
        ("numpy.random._pickle", "__bit_generator_ctor"),
        ("numpy.random._mt19937", "MT19937"),
        *((m, n) for m in BUILTINS for n in ("set", "frozenset", "bytearray", "bytes")),
        *((m, n) for m in BUILTINS for n in ("complex", "object")),
        ("_codecs", "encode"),
        ("copyreg", "_reconstructor"),
        ("copy_reg", "_reconstructor"),
        ("collections", "OrderedDict"),
    }
)
# Dtype strings an array may have: bools, numbers, bytes, text and objects.
_DTYPE_SPEC = re.compile(r"^[biufcSUO]\d{0,9}$")
_BIG = 1 << 62
ARRAY_BYTES = 112  # an ndarray object, before its data
RECORD_BYTES = 256  # a Record or Foreign and its dict


class PickleDataError(ValueError):
    """The bytes are not a well-formed pickle of allowed values (message says where)."""


@dataclass(eq=False)
class Record:
    """An object of an allow-listed class, as its class name and its state (never built)."""

    cls: str
    state: dict[str, Any] = field(default_factory=dict)


@dataclass(eq=False)
class Name:
    """An allow-listed global as pushed on the stack (a callable or a class marker)."""

    module: str
    name: str


@dataclass(eq=False)
class Pending:
    """A value finished by the BUILD that follows (an array or a dtype awaiting its state)."""

    kind: str  # "array" or "dtype"
    spec: Any = None


REFUSED: Any = object()


def call_allowed(m: _Machine, key: tuple[str, str], args: tuple[Any, ...]) -> Any:
    """What the allow-listed global ``key`` called with ``args`` rebuilds, or REFUSED."""
    module, name = key
    if key in RECORD_CLASSES:  # copyreg-free protocol 0/1 pickles call the class
        return REFUSED
    if name == "_reconstruct" and module in NUMPY_CORE:
        cls = args[0] if args else None
        if not is_name(cls, "numpy", "ndarray"):
            return REFUSED
        return Pending("array")
    if name == "scalar" and module in NUMPY_CORE:
        return _scalar(m, args)
    if name == "_frombuffer" and module in NUMPY_NUMERIC:
        return _frombuffer(m, args)
    if key == ("numpy", "dtype"):
        if not args or not isinstance(args[0], str) or not _DTYPE_SPEC.match(args[0]):
            return REFUSED
        return Pending("dtype", args[0])
    if key == ("numpy.random._pickle", "__bit_generator_ctor"):
        if args not in (("MT19937",), ()) and not (
            len(args) == 1 and is_name(args[0], "numpy.random._mt19937", "MT19937")
        ):
            return REFUSED
        return m.made(Record(BIT_GENERATOR), (), RECORD_BYTES)
    if key == ("numpy.random._pickle", "__randomstate_ctor"):
        ok = all(
            a == "MT19937"
            or is_name(a, "numpy.random._mt19937", "MT19937")
            or is_name(a, "numpy.random._pickle", "__bit_generator_ctor")
            or (isinstance(a, Record) and a.cls == BIT_GENERATOR)
            for a in args
        )
        return m.made(Record(RANDOM_STATE), (), RECORD_BYTES) if ok and len(args) <= 2 else REFUSED
    if key in (("copyreg", "_reconstructor"), ("copy_reg", "_reconstructor")):
        if len(args) == 3 and isinstance(args[0], Name) and args[2] is None:
            cls = (args[0].module, args[0].name)
            if cls in RECORD_CLASSES and is_builtin(args[1], "object"):
                return new_record(m, cls)
        return REFUSED
    if module in BUILTINS:
        return _builtin(m, name, args)
    if key == ("collections", "OrderedDict"):
        return m.made({}, (), 232) if args == () else REFUSED
    if key == ("_codecs", "encode"):
        if len(args) == 2 and isinstance(args[0], str) and args[1] in ("latin1", "latin-1"):
            m.charge(64 + len(args[0]))
            return args[0].encode("latin-1")
        return REFUSED
    return REFUSED


def is_name(value: Any, module: str, name: str) -> bool:
    return isinstance(value, Name) and (value.module, value.name) == (module, name)


def is_builtin(value: Any, name: str) -> bool:
    return isinstance(value, Name) and value.module in BUILTINS and value.name == name


def new_record(m: _Machine, cls: tuple[str, str]) -> Record:
    record: Record = m.made(Record(RECORD_CLASSES[cls]), (), RECORD_BYTES)
    return record


def _builtin(m: _Machine, name: str, args: tuple[Any, ...]) -> Any:
    if name in ("set", "frozenset") and len(args) <= 1:
        items = list(args[0]) if args else []
        m.check_keys(items)  # hashed: flat values only
        made = set(items) if name == "set" else frozenset(items)
        return m.made(made, items, 232 + 64 * len(items))
    if name == "bytearray" and len(args) <= 1 and all(isinstance(a, bytes) for a in args):
        m.charge(64 + (len(args[0]) if args else 0))
        return bytes(args[0]) if args else b""
    if name == "bytes" and not args:
        return b""
    if name == "complex" and len(args) <= 2 and all(_is_real(a) for a in args):
        return complex(*args)
    return REFUSED


def _is_real(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def set_record_state(record: Record, state: Any) -> None:
    """Apply a BUILD's ``state`` (a dict of names, or ``(dict, slots)``) to ``record``."""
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


def _from_bytes(
    m: _Machine, raw: Any, dtype: np.dtype[Any], shape: tuple[int, ...], order: str
) -> np.ndarray:
    if not isinstance(raw, bytes):
        raise PickleDataError("an array's data is not bytes")
    if dtype.hasobject:
        raise PickleDataError("an object array's data is raw bytes")
    count = math.prod(shape)
    if len(raw) != count * dtype.itemsize:
        raise PickleDataError(f"an array of shape {shape} and dtype {dtype} has {len(raw)} bytes")
    m.charge(ARRAY_BYTES)
    if dtype.itemsize == 0:
        # No bytes in the pickle, yet NumPy gives each item one byte (S0/U0 arrays are
        # made S1/U1): charged before it is made, so a huge shape cannot claim memory.
        m.charge(count * 4)
        return np.zeros(shape, dtype=dtype)
    # A view of the pickle's bytes (charged when they were read): no copy.
    return np.frombuffer(raw, dtype=dtype).reshape(shape, order=order)  # type: ignore[call-overload]


def finish(m: _Machine, pending: Pending, state: Any) -> Any:
    """The array or dtype ``pending`` becomes with the BUILD ``state``."""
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
        return _from_bytes(m, raw, dtype, shape, order)
    if not isinstance(raw, list) or len(raw) != math.prod(shape):
        raise PickleDataError(f"an object array of shape {shape} does not list its items")
    m.charge(ARRAY_BYTES + 8 * len(raw))
    out = np.empty(len(raw), dtype=object)
    for i, item in enumerate(raw):
        out[i] = item
    return m.made(out.reshape(shape, order=order), raw, 0)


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


def _scalar(m: _Machine, args: tuple[Any, ...]) -> Any:
    if len(args) not in (1, 2):
        return REFUSED
    dtype = _checked_dtype(args[0])
    if dtype.hasobject:
        return args[1] if len(args) == 2 else None
    if len(args) != 2:
        return REFUSED
    return _from_bytes(m, args[1], dtype, (), "C")[()]


def _frombuffer(m: _Machine, args: tuple[Any, ...]) -> Any:
    if len(args) != 4 or args[3] not in ("C", "F"):
        return REFUSED
    return _from_bytes(m, args[0], _checked_dtype(args[1]), _shape(args[2]), args[3])


def describe(value: Any) -> str:
    """A short description for messages: one level of a tuple, never a repr of arbitrary data."""
    if isinstance(value, tuple):
        inner = ", ".join(describe_flat(v) for v in value[:4])
        return f"({inner}{', ...' if len(value) > 4 else ''}{',' if len(value) == 1 else ''})"
    return describe_flat(value)


def describe_flat(value: Any) -> str:
    if isinstance(value, Name):
        return f"{value.module}.{value.name}"
    what = getattr(value, "what", None)  # a Foreign (defined in safe_pickle)
    if isinstance(what, str):
        return what if len(what) <= 200 else what[:197] + "..."
    if isinstance(value, str | float | bool) or value is None:
        text = repr(value)
    elif isinstance(value, int):
        text = repr(value) if value.bit_length() < 200 else "a large int"
    else:
        return type(value).__name__
    return text if len(text) <= 60 else text[:57] + "..."
