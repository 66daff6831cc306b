"""The allow-list pickle decoder: allowed values come back as pickle makes them; nothing runs;
hostile pickles are refused with a ``PickleDataError`` before they can crash the process, hang
it or take its memory (the cases that would crash or hang if a check failed run in a child)."""

from __future__ import annotations

import collections
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from _limited import run_limited
from replaybuf.io.safe_pickle import (
    MAX_DEPTH,
    Foreign,
    PickleDataError,
    Record,
    decode,
    decode_sized,
    first_foreign,
    foreign_parts,
)

PROTOCOLS = range(pickle.HIGHEST_PROTOCOL + 1)
VALUES: list[Any] = [
    None, True, -5, 2**100, 2.5, 3 + 4j, "é", b"xy", (1,), [[1, [2]], ()],
    {"a": {"b": None}}, {1, 2}, frozenset([3]), collections.OrderedDict(a=1),
]  # fmt: skip
ARRAYS = [
    np.arange(6).reshape(2, 3),
    np.arange(6.0).reshape(3, 2).T,  # Fortran order
    np.zeros((0, 3), ">f4"),
    np.array(["ab", "c"]),
    np.array([b"ab"]),
    np.array([True, False]),
    np.array([1, None, "x", {"a": [1]}], dtype=object),
]


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_plain_values_and_arrays_come_back_as_pickle_makes_them(protocol: int) -> None:
    for value in VALUES:
        got = decode(pickle.dumps(value, protocol=protocol))
        assert got == value and type(got) in (type(value), dict)
    for arr in ARRAYS:
        got = decode(pickle.dumps(arr, protocol=protocol))
        assert got.dtype == arr.dtype and got.shape == arr.shape
        assert got.tolist() == arr.tolist()
    for scalar in (np.float32(2.5), np.int16(-3), np.bool_(True)):
        got = decode(pickle.dumps(scalar, protocol=protocol))
        assert got == scalar and got.dtype == scalar.dtype


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_random_state_becomes_a_record_of_its_state(protocol: int) -> None:
    rs = np.random.RandomState(5)
    rs.randn(3)
    got = decode(pickle.dumps(rs, protocol=protocol))
    want = rs.get_state(legacy=False)
    assert isinstance(got, Record) and got.cls == "RandomState"
    np.testing.assert_array_equal(got.state["state"]["key"], want["state"]["key"])
    assert (got.state["state"]["pos"], got.state["has_gauss"], got.state["gauss"]) == (
        want["state"]["pos"], want["has_gauss"], want["gauss"],
    )  # fmt: skip


class _Marker:
    def __init__(self, path: str) -> None:
        self.path = path

    def __setstate__(self, state: dict[str, Any]) -> None:
        Path(state["path"]).write_text("ran")


class _Reduce:
    def __init__(self, func: Any, *args: Any) -> None:
        self.func, self.args = func, args

    def __reduce__(self) -> Any:
        return (self.func, self.args)


@pytest.mark.parametrize("protocol", PROTOCOLS)
def test_everything_else_stays_inert_and_is_found(protocol: int, tmp_path: Path) -> None:
    marker = tmp_path / "marker"
    hostile = [
        _Reduce(os.system, f"touch {marker}"),
        _Reduce(exec, f"open({str(marker)!r}, 'w')"),
        _Marker(str(marker)),
        _Reduce(getattr, _Reduce(__import__, "os"), "system"),
    ]
    for value in hostile:
        nested = {"ok": [1, np.arange(2)], "deep": [{"x": value}]}
        got = decode(pickle.dumps(nested, protocol=protocol))
        found = first_foreign(got)
        assert found is not None and found[0] == ".deep[0].x"
        assert isinstance(found[1], Foreign)
    assert not marker.exists()


def test_calls_of_allowed_names_with_other_arguments_stay_inert() -> None:
    weird = _Reduce(np.dtype, "M8[ns]")  # a dtype outside the plain kinds
    assert isinstance(decode(pickle.dumps(weird)), Foreign)
    arr = decode(pickle.dumps(np.array([_Reduce(os.getcwd)], dtype=object)))
    assert isinstance(arr[0], Foreign)


@pytest.mark.parametrize(
    "data",
    [
        b"",
        b"\x80\x04K\x01",  # no STOP
        b"\x80\x04K\x01.junk",  # bytes after STOP
        b"\x80\x04.",  # empty stack
        b"\x80\x04K\x01K\x02.",  # two values left
        b"\x80\x04h\x05.",  # memo entry never stored
        b"\x80\x04K\x01}b.",  # BUILD on an int
        b"(S'touch x'\nios\nsystem\n.",  # INST
        b"\x80\x02\x82\x01.",  # EXT1
        b"\x80\x04K\x01Q.",  # BINPERSID
        b"\xff\xfe\xfd",
    ],
)
def test_malformed_or_forbidden_opcodes_raise(data: bytes) -> None:
    with pytest.raises(PickleDataError):
        decode(data)


def test_array_sizes_must_match_their_bytes() -> None:
    good = pickle.dumps(np.arange(4, dtype=np.int64), protocol=4)
    short = good.replace(b"\x00" * 8 + b"\x01\x00", b"\x01\x00", 1)  # drop 8 bytes of data
    assert short != good
    with pytest.raises(PickleDataError):
        decode(short)


def test_values_nested_up_to_the_limit_decode() -> None:
    deep: Any = {"k": (1,)}  # two levels
    for _ in range(MAX_DEPTH - 2):
        deep = [deep, {"k": 2}]
    for protocol in (0, 2, 5):
        data = pickle.dumps(deep, protocol=protocol)
        assert decode(data) == pickle.loads(data)
    with pytest.raises(PickleDataError, match=f"more than {MAX_DEPTH} levels deep"):
        decode(pickle.dumps([deep]))
    shared = decode(pickle.dumps([np.arange(3)] * 1000))
    assert first_foreign(shared) is None
    assert shared[0] is shared[999]


P4 = b"\x80\x04"


def _deep(kind: str, n: int) -> bytes:
    """A pickle nesting ``n`` levels of ``kind``, written opcode by opcode (pickle.dumps
    itself cannot write most of these)."""
    return {
        "lists": P4 + b"]" * n + b"a" * (n - 1) + b".",
        "dicts": P4 + b"}" + b"X\x01\x00\x00\x00k}" * (n - 1) + b"s" * (n - 1) + b".",
        "tuples": P4 + b"(" * n + b"t" * n + b".",
        # the crash of issue 22: a tuple n deep, hashed as a dict key, a set item, in a frozenset
        "tuple_key": P4 + b"}" + b")" + b"\x85" * n + b"Ns.",
        "tuple_in_set": P4 + b"\x8f(" + b")" + b"\x85" * n + b"\x90.",
        "tuple_in_frozenset": P4 + b"(" + b")" + b"\x85" * n + b"\x91.",
        # object arrays holding object arrays: freed recursively in C
        "object_arrays": P4 + _object_array_of(n),
    }[kind]


def _object_array_of(n: int) -> bytes:
    """Object arrays n deep, each holding the next: ``_reconstruct`` then ``BUILD`` with
    ``(1, (1,), dtype("O"), False, [inner])``."""
    head = b"cnumpy._core.multiarray\n_reconstruct\ncnumpy\nndarray\nK\x00\x85C\x01b\x87R"
    dtype = (
        b"cnumpy\ndtype\nX\x02\x00\x00\x00O8\x89\x88\x87R"
        b"(K\x03X\x01\x00\x00\x00|NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK?tb"
    )
    return (head + b"(K\x01K\x01\x85" + dtype + b"\x89]") * n + b"N" + b"atb" * n + b"."


DEEP_IN_CHILD = """
import json, sys, time
sys.path.insert(0, sys.argv[1])
from test_safe_pickle import _deep
from replaybuf.io.safe_pickle import decode, PickleDataError
for kind in sys.argv[3].split(","):
    data = _deep(kind, int(sys.argv[2]))
    start = time.process_time()
    try:
        decode(data)
        out = "decoded"
    except PickleDataError as exc:
        out = str(exc)
    print("RESULT", json.dumps([kind, out, time.process_time() - start]), flush=True)
"""
TESTS = str(Path(__file__).parent)


def test_deep_nesting_is_refused_before_it_is_built() -> None:
    # 200k levels: the 200 KB tuple key that killed the process with SIGSEGV;
    # benchmarks/pickle_fuzz.py --depth-timings times 100k and 1M levels
    kinds = ["lists", "dicts", "tuples", "tuple_key", "tuple_in_set", "tuple_in_frozenset",
             "object_arrays"]  # fmt: skip
    child = run_limited(DEEP_IN_CHILD, TESTS, "200000", ",".join(kinds), timeout=600)
    assert child.returncode == 0, child.stderr[-3000:]  # no SIGSEGV, no MemoryError
    assert [r[0] for r in child.results] == kinds
    for kind, out, _ in child.results:
        assert "levels deep" in out or "marks at once" in out, (kind, out)


def test_object_arrays_nested_within_the_limit_decode() -> None:
    got = decode(_deep("object_arrays", MAX_DEPTH - 1))
    for _ in range(MAX_DEPTH - 1):
        assert isinstance(got, np.ndarray) and got.dtype == object and got.shape == (1,)
        got = got[0]
    assert got is None


class _Zero:
    """Pickles as an array of an itemsize-0 dtype (``S0``/``U0``) of any shape, no bytes."""

    def __init__(self, spec: str, shape: tuple[int, ...]) -> None:
        self.spec, self.shape = spec, shape

    def __reduce__(self) -> Any:
        from numpy._core.multiarray import _reconstruct

        state = (1, self.shape, np.dtype(self.spec), False, b"")
        return (_reconstruct, (np.ndarray, (0,), b"b"), state)


@pytest.mark.parametrize("spec", ["S0", "U0"])
def test_zero_itemsize_arrays_take_memory_all_the_same(spec: str) -> None:
    data = pickle.dumps(_Zero(spec, (1 << 40,)))
    assert len(data) < 200
    with pytest.raises(PickleDataError, match="bytes of memory"):
        decode(data)  # before: ~1 GiB allocated from 135 bytes (and 2**40 items here)
    small = decode(pickle.dumps(_Zero(spec, (3, 2))))
    assert small.shape == (3, 2) and small.dtype.kind == spec[0]
    assert decode(pickle.dumps(np.bytes_(b""))) == b""


def test_memory_is_bounded_before_values_are_made() -> None:
    many = pickle.dumps([[] for _ in range(100_000)])  # 56 bytes each from 2 of the pickle
    value, nbytes, inert = decode_sized(many)
    assert len(value) == 100_000 and nbytes > 100_000 * 56 and inert
    with pytest.raises(PickleDataError, match="more than 1000000 bytes of memory"):
        decode(many, max_bytes=1_000_000)
    with pytest.raises(PickleDataError, match="bytes of memory"):
        decode(pickle.dumps(b"x" * 100_000), max_bytes=50_000)


def test_keys_must_be_flat_values() -> None:
    flat = {None: 1, True: 2, 3: 3, 4.5: 4, "s": 5, b"b": 6, -(2**63): 7, 2**64 - 1: 8}
    assert decode(pickle.dumps(flat)) == flat
    assert decode(pickle.dumps({1, "a", b"b", None})) == {1, "a", b"b", None}
    for value in ({(1, 2): 3}, {frozenset([1]): 1}, {(1,)}, frozenset([(1,)]), {2**64: 1},
                  {1j: 1}, [{(): 0}]):  # fmt: skip
        for protocol in PROTOCOLS:
            with pytest.raises(PickleDataError, match="dict key or set item"):
                decode(pickle.dumps(value, protocol=protocol))


def test_cycles_and_values_changed_after_use_are_refused() -> None:
    loop: list[Any] = []
    loop.append(loop)
    mapping: dict[str, Any] = {}
    mapping["self"] = mapping
    for value in (loop, mapping, [loop]):
        with pytest.raises(PickleDataError, match="a cycle"):
            decode(pickle.dumps(value))
    # a list placed in another, then grown: the depth count would miss what it gains
    forged = P4 + b"]\x94]h\x00a" + b"h\x00]a" + b"."
    with pytest.raises(PickleDataError, match="after placing it inside another"):
        decode(forged)


def test_unfinished_arrays_cannot_be_used() -> None:
    head = b"cnumpy._core.multiarray\n_reconstruct\ncnumpy\nndarray\nK\x00\x85C\x01b\x87R"
    with pytest.raises(PickleDataError, match="unfinished array"):
        decode(P4 + b"]" + head + b"a.")
    with pytest.raises(PickleDataError, match="unfinished array"):
        decode(P4 + head + b".")


SHARED_IN_CHILD = """
import json, os, pickle, sys
sys.path.insert(0, sys.argv[1])
from test_safe_pickle import _Reduce
from replaybuf.io.safe_pickle import decode, first_foreign
from replaybuf.io import plain
t = ()
for _ in range(90):
    t = (t, t, t, t)  # 4 ** 90 parts when expanded; pickle shares them
data = pickle.dumps(_Reduce(os.system, t, t))
foreign = decode(data)
print("RESULT", json.dumps([len(data), len(foreign.what)]), flush=True)
got = decode(pickle.dumps({"t": t, "l": [t] * 1000}))
print("RESULT", json.dumps(first_foreign(got) is None), flush=True)
row = [1]
for _ in range(60):
    row = [row, row]
check = plain.PlainCheck()
print("RESULT", json.dumps([check.first_unplain(decode(pickle.dumps(row))) is plain.PLAIN,
                            check.parts]), flush=True)
"""


def test_shared_parts_are_visited_once() -> None:
    child = run_limited(SHARED_IN_CHILD, TESTS, timeout=120)
    assert child.returncode == 0, child.stderr[-3000:]
    (size, described), walked, (is_plain, parts) = child.results
    assert size < 5000 and described < 2000  # a description of one level, not of 4 ** 90
    assert walked is True
    assert is_plain is True and parts == 3 * 2**60 - 1  # counted, not walked


def test_foreign_calls_say_what_they_call() -> None:
    value = {"a": _Reduce(os.getcwd), "b": [np.int64(3), _Reduce(getattr, "", "join")]}
    found = list(foreign_parts(decode(pickle.dumps(value))))
    assert [path for path, _ in found] == [".a", ".b[1]"]
    names = [(item.name, item.call) for _, item in found]
    assert names == [(f"{os.getcwd.__module__}.getcwd", True), ("builtins.getattr", True)]
    torch = pytest.importorskip("torch")
    tensor = decode(pickle.dumps(torch.zeros(2, 3)))
    assert isinstance(tensor, Foreign) and tensor.call
    assert tensor.name == "torch._utils._rebuild_tensor_v2"


def test_inert_means_no_foreign_part_anywhere() -> None:
    # decode_sized says when a value cannot hold a Foreign part, so that callers need not
    # walk it; allowed globals placed in a value as data count as Foreign parts
    rs = np.random.RandomState(3)
    inert = [*VALUES, *ARRAYS, rs, {"a": [rs, np.arange(3)]}, np.float32(1.5), (1, (2, ()))]
    hostile = [
        np.ndarray, [np.dtype], ((np.ndarray,),), {"a": (1, (np.ndarray,))}, [((np.dtype,),)],
        _Reduce(os.getcwd), [1, {"x": _Reduce(os.getcwd)}], np.array([np.ndarray], dtype=object),
        _Reduce(np.dtype, "M8[ns]"),
    ]  # fmt: skip
    for protocol in PROTOCOLS:
        for value in inert:
            got = decode_sized(pickle.dumps(value, protocol=protocol))
            assert got.inert and first_foreign(got.value) is None, value
        for value in hostile:
            got = decode_sized(pickle.dumps(value, protocol=protocol))
            assert not got.inert and first_foreign(got.value) is not None, value
