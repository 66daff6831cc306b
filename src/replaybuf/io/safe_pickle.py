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

from replaybuf.io._pickle_ops import OPS, STOP
from replaybuf.io._pickle_values import (
    ALLOWED,
    BIT_GENERATOR,
    MAX_DEPTH,
    RANDOM_STATE,
    RECORD_BYTES,
    RECORD_CLASSES,
    REFUSED,
    Name,
    Pending,
    PickleDataError,
    Record,
    call_allowed,
    describe,
    finish,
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

DEFAULT_MAX_BYTES = 1 << 30
_KEY_INTS = (-(1 << 63), 1 << 64)
_KEY_TYPES = (str, bytes, bool, int, float, type(None))
# Estimated bytes: a stack slot, a memo entry (the opcodes count the rest).
_SLOT, _MEMO = 8, 64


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
        ops = OPS
        for op, arg, pos in pickletools.genops(self.data):
            handler = ops.get(op.name)
            if handler is None:
                raise PickleDataError(f"opcode {op.name} at byte {pos} is not allowed")
            if handler is STOP:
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
            raise PickleDataError(f"call of {describe(func)} with arguments that are not a tuple")
        if isinstance(func, Pending):
            raise PickleDataError(f"pickle calls an unfinished {func.kind}")
        self._take(args, as_data=False)  # placed inside the call: they cannot change
        if not isinstance(func, Name):
            return self.foreign(f"a call of {describe(func)} with {describe(args)}", func)
        out = call_allowed(self, (func.module, func.name), args)
        if out is REFUSED:
            return self.foreign(f"a call of {describe(func)} with {describe(args)}", func)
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
