"""Reading pickles without running them: a pickle machine with an allow-list.

Files written by Tianshou's ``save_hdf5`` hold pickles (its generator, its
priority tree, a vector buffer's sub-buffers, object columns, NumPy scalars).
``pickle.loads`` would run whatever a file names; :func:`decode` runs nothing.
It walks the opcodes (tokenised by :func:`pickletools.genops`, which executes
nothing) with its own stack and memo, and builds only:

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
finds them in a result, so the caller refuses (or drops) that value.

A hostile pickle cannot make decoding crash, hang or exhaust memory; each of
these is a :class:`PickleDataError` raised before the value is built:

- nesting deeper than :data:`MAX_DEPTH` levels (Tianshou's pickles nest about
  five; CPython and NumPy recurse in C through nested values, when hashing,
  comparing or freeing them, and a deep enough value overflows the C stack);
- a container changed after it was placed inside another (a cycle, or a
  pickle forged to grow a value's depth behind the count): buffer files
  never hold cycles;
- a dict key or set item other than None, a bool, a 64-bit int, a float, text
  or bytes: those hash in constant time without recursion (text and bytes
  with a randomised hash that a file cannot aim collisions at);
- more than ``max_bytes`` of memory, estimated before each part is made (an
  array whose dtype has no size, such as ``S0``, still takes a byte an item);
- malformed data (truncated, garbled, inconsistent sizes, forbidden opcodes).

Decoding takes time linear in the pickle's length.
"""

from __future__ import annotations

import gc
import pickletools
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from replaybuf.io._pickle_values import (
    ALLOWED,
    BIT_GENERATOR,
    RANDOM_STATE,
    RECORD_BYTES,
    RECORD_CLASSES,
    REFUSED,
    Name,
    Pending,
    PickleDataError,
    Record,
    call_allowed,
    finish,
    new_record,
    set_record_state,
)

__all__ = [
    "BIT_GENERATOR",
    "DEFAULT_MAX_BYTES",
    "MAX_DEPTH",
    "RANDOM_STATE",
    "RECORD_CLASSES",
    "Decoded",
    "Foreign",
    "PickleDataError",
    "Record",
    "decode",
    "decode_sized",
    "first_foreign",
    "foreign_parts",
]

MAX_DEPTH = 100
DEFAULT_MAX_BYTES = 1 << 30
_MAX_MARKS = 2 * MAX_DEPTH  # open marks: one per container being filled, at most
_KEY_INTS = (-(1 << 63), 1 << 64)
_KEY_TYPES = (str, bytes, bool, int, float, type(None))
# Estimated bytes: a stack slot, a small object, an empty container, an item in a
# dict or set (its entry and table share), a memo entry.
_SLOT, _SMALL, _CONTAINER, _ENTRY, _MEMO = 8, 32, 232, 64, 64


@dataclass(eq=False)
class Foreign:
    """Something outside the allow-list: a global (``module.name``), or a call of one.

    Nothing of it was imported or run; ``what`` says what the pickle asked for,
    ``name`` is the global's ``module.name`` ("" for a call of anything else)
    and ``call`` whether this is a call of it.
    """

    what: str
    name: str = field(default="", repr=False)
    call: bool = field(default=False, repr=False)


def decode(data: bytes, max_bytes: int = DEFAULT_MAX_BYTES) -> Any:
    """The value the pickle ``data`` holds, rebuilt from allow-listed parts only.

    Raises :class:`PickleDataError` for malformed or hostile data (see the
    module docstring), including a value that would take more than
    ``max_bytes`` of memory. Values outside the allow-list come back as
    :class:`Foreign` records (see :func:`first_foreign`).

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
    return decode_sized(data, max_bytes).value


class Decoded(NamedTuple):
    """What :func:`decode_sized` returns."""

    value: Any
    nbytes: int  # the memory the value was estimated to take
    inert: bool  # True: the value holds no Foreign part (first_foreign would find none)


def decode_sized(data: bytes, max_bytes: int = DEFAULT_MAX_BYTES) -> Decoded:
    """:func:`decode`, with the memory the value takes and whether it may hold Foreign parts."""
    collecting = gc.isenabled()
    gc.disable()  # what the machine builds holds no cycles (refused): nothing to collect
    try:
        machine = _Machine(bytes(data), max_bytes)
        value = machine.run()
        return Decoded(value, machine.spent, not machine.suspect)
    except PickleDataError:
        raise
    except (ValueError, TypeError, KeyError, IndexError, OverflowError) as exc:
        raise PickleDataError(f"malformed pickle ({type(exc).__name__}: {exc})") from None
    except MemoryError:
        raise PickleDataError("the pickle's values do not fit in this process's memory") from None
    except RecursionError:  # not expected: depths are bounded well below the limit
        raise PickleDataError("malformed pickle (nested too deeply)") from None
    finally:
        if collecting:
            gc.enable()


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
    return next(foreign_parts(value), None)


def foreign_parts(value: Any) -> Iterator[tuple[str, Foreign]]:
    """Every :class:`Foreign` inside ``value`` with its path, depth first (see
    :func:`first_foreign`); a bare reference to an allowed global counts as one.

    Walked with a stack of iterators, one per open container, so memory grows
    with the depth only; a shared container is entered once, and a path is
    written out only for what is found (a path per part would take time
    quadratic in the depth).
    """
    seen: set[int] = set()
    labels: list[Any] = []  # the labels of the path to ``item``
    open_parts: list[Iterator[tuple[Any, Any]]] = []
    item = value
    while True:
        if isinstance(item, Foreign):
            yield _path(labels), item
        elif isinstance(item, Name):  # a bare reference to an allowed global, as data
            what = f"{item.module}.{item.name}"
            yield _path(labels), Foreign(what, what)
        elif id(item) not in seen:
            children = _children(item)
            if children is not None:
                seen.add(id(item))
                open_parts.append(children)
                labels.append(None)
        while open_parts:  # on to the next part: a child, or a sibling of an ancestor
            step = next(open_parts[-1], None)
            if step is None:
                open_parts.pop()
                labels.pop()
                continue
            labels[-1], item = step
            break
        else:
            return


def _children(item: Any) -> Iterator[tuple[Any, Any]] | None:
    """``(label, child)`` of a container, None for anything else."""
    if isinstance(item, list | tuple | set | frozenset):
        return enumerate(item)
    if isinstance(item, dict):
        return ((("key", k), v) for k, v in item.items())
    if isinstance(item, Record):
        return ((("key", k), v) for k, v in item.state.items())
    if isinstance(item, np.ndarray) and item.dtype.hasobject:
        return enumerate(item.reshape(-1))
    return None


def _path(labels: list[Any]) -> str:
    parts = []
    for label in labels:
        if isinstance(label, tuple):
            text = str(label[1]) if isinstance(label[1], str | int) else type(label[1]).__name__
            parts.append("." + (text if len(text) <= 40 else text[:37] + "..."))
        else:
            parts.append(f"[{label}]")
    return "".join(parts)


def _describe(value: Any) -> str:
    """A short description for messages: one level of a tuple, never a repr of arbitrary data."""
    if isinstance(value, tuple):
        inner = ", ".join(_describe_flat(v) for v in value[:4])
        return f"({inner}{', ...' if len(value) > 4 else ''}{',' if len(value) == 1 else ''})"
    return _describe_flat(value)


def _describe_flat(value: Any) -> str:
    if isinstance(value, Name):
        return f"{value.module}.{value.name}"
    if isinstance(value, Foreign):
        return value.what if len(value.what) <= 200 else value.what[:197] + "..."
    if isinstance(value, str | float | bool) or value is None:
        text = repr(value)
    elif isinstance(value, int):
        text = repr(value) if value.bit_length() < 200 else "a large int"
    else:
        return type(value).__name__
    return text if len(text) <= 60 else text[:57] + "..."


class _Machine:
    """The pickle machine: a stack, a mark stack and a memo, driven by the opcodes.

    Every container it makes is registered with its nesting depth (``depths``);
    one placed inside another is sealed: changing it later is refused, so the
    depths stay exact (see the module docstring).
    """

    def __init__(self, data: bytes, max_bytes: int) -> None:
        self.data, self.budget = data, max_bytes
        self.spent = len(data)
        self.stack: list[Any] = []
        self.marks: list[list[Any]] = []
        self.memo: dict[int, Any] = {}
        # Memo keys of each value still pending a BUILD, so BUILD can update them.
        self.pending_keys: dict[int, list[int]] = {}
        self.depths: dict[int, int] = {}
        self.sealed: set[int] = set()
        self.keep: list[Any] = []  # every registered container, so that ids stay theirs
        # Whether the value may hold a Foreign part: set when one is made, or when an
        # allowed global (a Name) is placed in a value as data (tuples holding one, as
        # call arguments do, are in ``name_tuples`` until placed themselves).
        self.suspect = False
        self.name_tuples: set[int] = set()

    def run(self) -> Any:
        if not self.data:
            raise PickleDataError("empty pickle")
        end = -1
        ops = _OPS
        for op, arg, pos in pickletools.genops(self.data):
            handler = ops.get(op.name)
            if handler is None:
                raise PickleDataError(f"opcode {op.name} at byte {pos} is not allowed")
            if handler is _stop:
                end = pos if pos is not None else -1
                break
            self.spent += _SLOT  # the stack slot or memo key each opcode may add
            handler(self, arg)
        if end < 0:
            raise PickleDataError("pickle ends before its STOP opcode")
        if end + 1 != len(self.data):
            raise PickleDataError(f"{len(self.data) - end - 1} bytes follow the pickle's STOP")
        if len(self.stack) != 1 or self.marks:
            raise PickleDataError("pickle leaves a malformed stack")
        value = self.stack[0]
        if isinstance(value, Pending):
            raise PickleDataError(f"pickle leaves an unfinished {value.kind}")
        if isinstance(value, Name) or id(value) in self.name_tuples:
            self.suspect = True
        return value

    # -- budgets, depths, seals ---------------------------------------------------------------

    def charge(self, nbytes: int) -> None:
        """Count ``nbytes`` more of memory, before they are taken."""
        self.spent += nbytes
        if self.spent > self.budget:
            raise PickleDataError(
                f"the pickle's values need more than {self.budget} bytes of memory"
            )

    def made(self, obj: Any, items: Any, nbytes: int) -> Any:
        """Register the new container ``obj`` holding ``items`` (``nbytes`` of memory)."""
        self.charge(nbytes)
        if isinstance(obj, tuple):  # maybe a call's arguments: Names in it are not data yet
            depth = 1 + self._take(items, as_data=False)
            if any(isinstance(item, Name) or id(item) in self.name_tuples for item in items):
                self.name_tuples.add(id(obj))
        else:
            depth = 1 + self._take(items)
        if depth > MAX_DEPTH:
            raise PickleDataError(f"pickle nests values more than {MAX_DEPTH} levels deep")
        self.depths[id(obj)] = depth
        self.keep.append(obj)
        return obj

    def grow(self, target: Any, items: Any, nbytes: int) -> None:
        """Account for ``items`` about to be added to the container ``target``."""
        key = id(target)
        if key in self.sealed:
            raise PickleDataError(
                f"pickle changes a {type(target).__name__} after placing it inside another "
                "value (a cycle, which buffer files do not hold)"
            )
        self.charge(nbytes)
        depth = 1 + self._take(items, key)
        if depth > self.depths.get(key, 1):
            if depth > MAX_DEPTH:
                raise PickleDataError(f"pickle nests values more than {MAX_DEPTH} levels deep")
            self.depths[key] = depth

    def _take(self, items: Any, into: int = 0, as_data: bool = True) -> int:
        """Seal the containers among ``items`` (placed inside another, the container of id
        ``into`` if given; ``as_data``: in a value, not a call's arguments); their
        greatest depth.

        A container placed in itself is the one cycle a seal cannot see coming: any
        other needs a container that is already inside another to change.
        """
        deepest = 0
        for item in items:
            if isinstance(item, Pending):
                raise PickleDataError(f"pickle uses an unfinished {item.kind} inside a value")
            if as_data and (isinstance(item, Name) or id(item) in self.name_tuples):
                self.suspect = True
            depth = self.depths.get(id(item))
            if depth is not None:
                if id(item) == into:
                    raise PickleDataError(
                        f"pickle places a {type(item).__name__} inside itself (a cycle, which "
                        "buffer files do not hold)"
                    )
                self.sealed.add(id(item))
                deepest = max(deepest, depth)
        return deepest

    def check_keys(self, keys: Any) -> None:
        """Refuse dict keys or set items that are not flat values (module docstring)."""
        for key in keys:
            if not isinstance(key, _KEY_TYPES) or (
                isinstance(key, int) and not _KEY_INTS[0] <= key < _KEY_INTS[1]
            ):
                what = "an int beyond 64 bits" if isinstance(key, int) else type(key).__name__
                raise PickleDataError(
                    f"a dict key or set item is {what}: keys in buffer files are text, bytes, "
                    "numbers or None"
                )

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
        self.charge(_MEMO)
        self.memo[key] = value
        if isinstance(value, Pending):
            self.pending_keys.setdefault(id(value), []).append(key)

    def get(self, key: int) -> None:
        if key not in self.memo:
            raise PickleDataError(f"pickle reads memo entry {key}, which was never stored")
        self.stack.append(self.memo[key])

    # -- objects ------------------------------------------------------------------------------

    def global_(self, module: str, name: str) -> None:
        if not isinstance(module, str) or not isinstance(name, str):
            raise PickleDataError("a global's module and name must be text")
        self.charge(RECORD_BYTES + len(module) + len(name))
        if (module, name) in RECORD_CLASSES or (module, name) in ALLOWED:
            self.stack.append(Name(module, name))
        else:
            self.suspect = True
            self.stack.append(Foreign(f"{module}.{name}", f"{module}.{name}"))

    def call(self, func: Any, args: Any) -> Any:
        """What calling ``func(*args)`` rebuilds, for the allow-listed calls only."""
        if not isinstance(args, tuple):
            raise PickleDataError(f"call of {_describe(func)} with arguments that are not a tuple")
        if isinstance(func, Pending):
            raise PickleDataError(f"pickle calls an unfinished {func.kind}")
        self._take(args, as_data=False)  # placed inside the call: they cannot change
        if not isinstance(func, Name):
            return self.foreign(f"a call of {_describe(func)} with {_describe(args)}", func)
        out = call_allowed(self, (func.module, func.name), args)
        if out is REFUSED:
            return self.foreign(f"a call of {_describe(func)} with {_describe(args)}", func)
        return out

    def foreign(self, what: str, func: Any) -> Foreign:
        """An inert record of a call of ``func`` (nothing of it is kept but ``what``)."""
        self.charge(RECORD_BYTES + len(what))
        self.suspect = True
        if isinstance(func, Name):
            return Foreign(what, f"{func.module}.{func.name}", True)
        if isinstance(func, Foreign) and not func.call:
            return Foreign(what, func.name, True)
        return Foreign(what, "", True)

    def build(self, state: Any) -> None:
        obj = self.pop()
        if isinstance(obj, Record):
            self.grow(obj, (state,), 0)
            set_record_state(obj, state)
            self.stack.append(obj)
        elif isinstance(obj, Pending):
            self._take((state,), as_data=False)  # what the array takes of it is taken again
            done = finish(self, obj, state)
            for key in self.pending_keys.pop(id(obj), []):
                self.memo[key] = done
            self.stack.append(done)
        elif isinstance(obj, Foreign):
            self._take((state,), as_data=False)
            self.stack.append(obj)  # stays inert: its state is never applied
        else:
            raise PickleDataError(f"BUILD on a {type(obj).__name__}, which takes no state")


# -- opcodes ----------------------------------------------------------------------------------


def _scalar_value(m: _Machine, value: Any) -> None:
    if isinstance(value, str | bytes):
        m.charge(64 + len(value))
    elif isinstance(value, int):
        m.charge(_SMALL + value.bit_length() // 8)
    else:
        m.charge(_SMALL)
    m.stack.append(value)


def _tuple(n: int) -> Any:
    def op(m: _Machine, _arg: Any) -> None:
        if len(m.stack) < n:
            raise PickleDataError("pickle builds a tuple from too few items")
        items = tuple(m.stack[len(m.stack) - n :]) if n else ()
        del m.stack[len(m.stack) - n :]
        m.stack.append(m.made(items, items, 56 + 8 * n))

    return op


def _tuple_from_mark(m: _Machine, _arg: Any) -> None:
    items = tuple(m.pop_mark())  # first: it swaps m.stack
    m.stack.append(m.made(items, items, 56 + 8 * len(items)))


def _empty(factory: Any, nbytes: int) -> Any:
    def op(m: _Machine, _arg: Any) -> None:
        m.charge(nbytes)
        made = factory()
        m.depths[id(made)] = 1  # as m.made(made, (), nbytes) does, without its loop
        m.keep.append(made)
        m.stack.append(made)

    return op


def _list_from_mark(m: _Machine, _arg: Any) -> None:
    items = m.pop_mark()  # first: it swaps m.stack
    m.stack.append(m.made(list(items), items, 56 + 8 * len(items)))


def _appends(m: _Machine, _arg: Any) -> None:
    items = m.pop_mark()
    target = m.top()
    if not isinstance(target, list):
        raise PickleDataError("APPENDS on something that is not a list")
    m.grow(target, items, 8 * len(items))
    target.extend(items)


def _append_one(m: _Machine, _arg: Any) -> None:
    item = m.pop()
    target = m.top()
    if not isinstance(target, list):
        raise PickleDataError("APPEND on something that is not a list")
    m.grow(target, (item,), 8)
    target.append(item)


def _pairs(m: _Machine, items: list[Any], what: str) -> list[Any]:
    if len(items) % 2:
        raise PickleDataError(f"{what} with an odd number of items")
    keys = items[0::2]
    m.check_keys(keys)
    return keys


def _setitems(m: _Machine, _arg: Any) -> None:
    items = m.pop_mark()
    target = m.top()
    if not isinstance(target, dict):
        raise PickleDataError("SETITEMS on something that is not a dict")
    _pairs(m, items, "SETITEMS")
    m.grow(target, items, _ENTRY * (len(items) // 2))
    for i in range(0, len(items), 2):
        target[items[i]] = items[i + 1]


def _setitem(m: _Machine, _arg: Any) -> None:
    value, key = m.pop(), m.pop()
    target = m.top()
    if not isinstance(target, dict):
        raise PickleDataError("SETITEM on something that is not a dict")
    m.check_keys((key,))
    m.grow(target, (key, value), _ENTRY)
    target[key] = value


def _dict_from_mark(m: _Machine, _arg: Any) -> None:
    items = m.pop_mark()
    _pairs(m, items, "DICT")
    out = {items[i]: items[i + 1] for i in range(0, len(items), 2)}
    m.stack.append(m.made(out, items, _CONTAINER + _ENTRY * (len(items) // 2)))


def _additems(m: _Machine, _arg: Any) -> None:
    items = m.pop_mark()
    target = m.top()
    if not isinstance(target, set):
        raise PickleDataError("ADDITEMS on something that is not a set")
    m.check_keys(items)
    m.grow(target, items, _ENTRY * len(items))
    target.update(items)


def _frozenset(m: _Machine, _arg: Any) -> None:
    items = m.pop_mark()  # first: it swaps m.stack
    m.check_keys(items)
    m.stack.append(m.made(frozenset(items), items, _CONTAINER + _ENTRY * len(items)))


def _mark(m: _Machine, _arg: Any) -> None:
    if len(m.marks) >= _MAX_MARKS:
        raise PickleDataError(f"pickle opens more than {_MAX_MARKS} marks at once")
    m.charge(56)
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
    m.stack.append(_new(m, cls, args, {}))


def _newobj_ex(m: _Machine, _arg: Any) -> None:
    kwargs, args, cls = m.pop(), m.pop(), m.pop()
    m.stack.append(_new(m, cls, args, kwargs))


def _new(m: _Machine, cls: Any, args: Any, kwargs: Any) -> Any:
    if isinstance(cls, Name) and (cls.module, cls.name) in RECORD_CLASSES:
        if args == () and kwargs == {}:
            return new_record(m, (cls.module, cls.name))
    if isinstance(args, tuple):
        m._take(args, as_data=False)
    return m.foreign(f"an object of {_describe(cls)} made with {_describe(args)}", cls)


def _build(m: _Machine, _arg: Any) -> None:
    state = m.pop()
    m.build(state)


def _ascii(m: _Machine, arg: Any) -> None:
    # Python 2 str: read as ASCII text, as pickle.loads does by default
    raw = arg if isinstance(arg, bytes) else str(arg).encode("latin-1")
    _scalar_value(m, raw.decode("ascii"))


def _bytes(m: _Machine, arg: Any) -> None:
    _scalar_value(m, bytes(arg))


def _nothing(m: _Machine, _arg: Any) -> None:
    return None


def _stop(m: _Machine, _arg: Any) -> None:
    return None


_OPS: dict[str, Any] = {
    "PROTO": _nothing,
    "FRAME": _nothing,
    "STOP": _stop,
    "MARK": _mark,
    "POP": _pop,
    "POP_MARK": _pop_mark,
    "DUP": _dup,
    "NONE": lambda m, a: _scalar_value(m, None),
    "NEWTRUE": lambda m, a: _scalar_value(m, True),
    "NEWFALSE": lambda m, a: _scalar_value(m, False),
    # protocol 0 writes True/False as the ints "01"/"00"; genops gives bools then
    "INT": _scalar_value,
    "BININT": _scalar_value,
    "BININT1": _scalar_value,
    "BININT2": _scalar_value,
    "LONG": _scalar_value,
    "LONG1": _scalar_value,
    "LONG4": _scalar_value,
    "FLOAT": _scalar_value,
    "BINFLOAT": _scalar_value,
    "STRING": _ascii,
    "BINSTRING": _ascii,
    "SHORT_BINSTRING": _ascii,
    "BINBYTES": _bytes,
    "SHORT_BINBYTES": _bytes,
    "BINBYTES8": _bytes,
    "BYTEARRAY8": _bytes,
    "UNICODE": _scalar_value,
    "BINUNICODE": _scalar_value,
    "SHORT_BINUNICODE": _scalar_value,
    "BINUNICODE8": _scalar_value,
    "EMPTY_TUPLE": _tuple(0),
    "TUPLE1": _tuple(1),
    "TUPLE2": _tuple(2),
    "TUPLE3": _tuple(3),
    "TUPLE": _tuple_from_mark,
    "EMPTY_LIST": _empty(list, 56),
    "LIST": _list_from_mark,
    "APPEND": _append_one,
    "APPENDS": _appends,
    "EMPTY_DICT": _empty(dict, _CONTAINER),
    "DICT": _dict_from_mark,
    "SETITEM": _setitem,
    "SETITEMS": _setitems,
    "EMPTY_SET": _empty(set, _CONTAINER),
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
