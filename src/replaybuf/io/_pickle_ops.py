"""The opcodes :class:`replaybuf.io.safe_pickle._Machine` runs: one handler each.

A handler takes the machine and the opcode's argument (as :func:`pickletools.genops`
decodes it) and changes the machine's stack, marks or memo; it builds containers
through the machine (``m.made``, ``m.grow``), which counts their depth and memory.
Opcodes not in :data:`OPS` are refused.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from replaybuf.io._pickle_values import (
    MAX_DEPTH,
    RECORD_CLASSES,
    Name,
    PickleDataError,
    describe,
    new_record,
)

if TYPE_CHECKING:
    from replaybuf.io.safe_pickle import _Machine

# Estimated bytes: a small object, an empty container, an item in a dict or set (its
# entry and its share of the table).
_SMALL, _CONTAINER, _ENTRY = 32, 232, 64
_MAX_MARKS = 2 * MAX_DEPTH  # open marks: one per container being filled, at most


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
    return m.foreign(f"an object of {describe(cls)} made with {describe(args)}", cls)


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


def STOP(m: _Machine, _arg: Any) -> None:
    return None


OPS: dict[str, Any] = {
    "PROTO": _nothing,
    "FRAME": _nothing,
    "STOP": STOP,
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
