"""The allow-list pickle decoder: allowed values come back as pickle makes them; nothing runs."""

from __future__ import annotations

import collections
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from replaybuf.io.safe_pickle import Foreign, PickleDataError, Record, decode, first_foreign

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


def test_deep_and_shared_structures_decode_without_recursion() -> None:
    n = 100_000  # lists nested n deep: pickle.dumps itself cannot write this
    deep = decode(b"\x80\x04" + b"]" * n + b"a" * (n - 1) + b".")
    for _ in range(n - 1):
        deep = deep[0]
    assert deep == []
    shared = decode(pickle.dumps([np.arange(3)] * 1000))
    assert first_foreign(shared) is None
    assert shared[0] is shared[999]
