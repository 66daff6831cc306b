"""Property tests of ``Batch`` on random trees of arrays sharing a first dimension."""

from __future__ import annotations

import copy
import pickle
from typing import Any

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from replaybuf.batch import Batch

SETTINGS = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
KEYS = st.sampled_from(["a", "b", "obs", "rew", "x1", "info"])
DTYPES: st.SearchStrategy[np.dtype[Any]] = st.sampled_from(
    [np.dtype(t) for t in (np.int64, np.int32, np.float64, np.float32, np.bool_)]
)


def _elements(dtype: np.dtype[Any]) -> st.SearchStrategy[Any]:
    if dtype.kind == "f":
        # bounded, so that x + 1 != x; NaN included to exercise NaN == NaN
        bounded = st.floats(-1e3, 1e3, width=32 if dtype.itemsize == 4 else 64)
        return st.one_of(bounded, st.just(float("nan")))
    return hnp.from_dtype(dtype)


@st.composite
def _tree(draw: st.DrawFn, n: int, depth: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key in draw(st.lists(KEYS, min_size=1, max_size=4, unique=True)):
        kind = draw(st.sampled_from(["leaf", "leaf", "leaf", "nested", "empty"]))
        if kind == "nested" and depth > 0:
            out[key] = _tree_batch(draw(_tree(n, depth - 1)))
        elif kind == "empty":
            out[key] = Batch()
        else:
            dtype: np.dtype[Any] = draw(DTYPES)
            tail = draw(hnp.array_shapes(min_dims=0, max_dims=2, min_side=1, max_side=3))
            out[key] = draw(hnp.arrays(dtype, (n, *tail), elements=_elements(dtype)))
    return out


def _tree_batch(d: dict[str, Any]) -> Batch:
    return Batch(d)


@st.composite
def batches(draw: st.DrawFn, min_len: int = 1, max_len: int = 7) -> Batch:
    n = draw(st.integers(min_len, max_len))
    b = Batch(draw(_tree(n, depth=2)))
    if b.is_empty(recurse=True):  # keep at least one leaf so len(b) == n
        b.extra = np.arange(n)
    return b


def _leaves(b: Batch, prefix: str = "") -> list[tuple[str, Any]]:
    out = []
    for k, v in b.items():
        if isinstance(v, Batch):
            out.extend(_leaves(v, f"{prefix}{k}."))
        else:
            out.append((prefix + k, v))
    return out


def _map(b: Batch, fn: Any) -> Batch:
    return Batch._from_dict(
        {k: _map(v, fn) if isinstance(v, Batch) else fn(v) for k, v in b.items()}
    )


def _same_dtypes(x: Batch, y: Batch) -> bool:
    return [(p, np.asarray(v).dtype) for p, v in _leaves(x)] == [
        (p, np.asarray(v).dtype) for p, v in _leaves(y)
    ]


@st.composite
def batch_and_index(draw: st.DrawFn) -> tuple[Batch, Any]:
    b = draw(batches())
    n = len(b)
    index = draw(
        st.one_of(
            st.integers(-n, n - 1),
            st.slices(n),
            st.lists(st.integers(-n, n - 1), max_size=8).map(
                lambda xs: np.array(xs, dtype=np.int64)
            ),
            st.lists(st.integers(0, n - 1), max_size=8),
            hnp.arrays(np.dtype(bool), n),
        )
    )
    return b, index


@st.composite
def batch_and_unique_index(draw: st.DrawFn) -> tuple[Batch, Any]:
    b = draw(batches())
    n = len(b)
    index = draw(
        st.one_of(
            st.integers(-n, n - 1),
            st.slices(n),
            st.permutations(range(n)).flatmap(
                lambda p: st.integers(0, len(p)).map(lambda k: np.array(p[:k], dtype=np.intp))
            ),
            hnp.arrays(np.dtype(bool), n),
        )
    )
    return b, index


@SETTINGS
@given(batches())
def test_len_and_shape(b: Batch) -> None:
    n = len(b)
    for _, leaf in _leaves(b):
        if not isinstance(leaf, Batch):
            assert leaf.shape[0] == n
    assert b.shape[0] == n


@SETTINGS
@given(batch_and_index())
def test_index_equals_elementwise_indexing(case: tuple[Batch, Any]) -> None:
    b, index = case
    leaf_index = np.asarray(index, dtype=np.intp) if isinstance(index, list) else index
    expected = _map(b, lambda v: v[leaf_index])
    got = b[index]
    assert got == expected
    assert _same_dtypes(got, expected)
    for (p, x), (q, y) in zip(_leaves(got), _leaves(expected), strict=True):
        assert p == q and np.shape(x) == np.shape(y)


@SETTINGS
@given(batches(), st.integers(1, 8))
def test_cat_of_split_is_identity(b: Batch, size: int) -> None:
    parts = list(b.split(size, shuffle=False))
    assert sum(len(p) for p in parts) == len(b)
    back = Batch.cat(parts)
    assert back == b
    assert _same_dtypes(back, b)


@SETTINGS
@given(batches())
def test_shuffled_split_is_a_permutation(b: Batch) -> None:
    b.row_id = np.arange(len(b))
    parts = list(b.split(3, shuffle=True, merge_last=True))
    ids = np.concatenate([p.row_id for p in parts])
    assert sorted(ids.tolist()) == list(range(len(b)))
    shuffled = Batch.cat(parts)
    assert shuffled == b[ids]


@SETTINGS
@given(batches())
def test_stack_of_rows_is_identity(b: Batch) -> None:
    back = Batch.stack([b[i] for i in range(len(b))])
    assert back == b
    assert _same_dtypes(back, b)
    assert Batch.stack(list(b)) == b


@SETTINGS
@given(batches())
def test_copies_and_pickle_are_equal(b: Batch) -> None:
    assert b == b.copy()
    assert b == b.copy(deep=False)
    assert b == copy.deepcopy(b)
    back = pickle.loads(pickle.dumps(b))
    assert back == b and b == back
    assert _same_dtypes(back, b)
    assert repr(back) == repr(b)


@st.composite
def assignment(draw: st.DrawFn) -> tuple[Batch, Any, Batch]:
    b, index = draw(batch_and_unique_index())
    target = b[index]

    def fresh(v: Any) -> Any:
        arr = np.asarray(v)
        return draw(hnp.arrays(arr.dtype, arr.shape, elements=_elements(arr.dtype)))

    return b, index, _map(target, fresh)


@SETTINGS
@given(assignment())
def test_assign_then_read_back(case: tuple[Batch, Any, Batch]) -> None:
    b, index, value = case
    untouched = b.copy()
    b[index] = value
    assert b[index] == value
    # rows outside the index keep their old values
    mask = np.ones(len(b), dtype=bool)
    mask[np.arange(len(b))[index]] = False
    assert b[mask] == untouched[mask]


@SETTINGS
@given(batches(), batches())
def test_equality_is_symmetric(x: Batch, y: Batch) -> None:
    assert (x == y) == (y == x)
    assert (x != y) == (not x == y)
    assert x == x.copy() and x.copy() == x


@SETTINGS
@given(batches(), st.data())
def test_changing_one_element_breaks_equality(b: Batch, data: st.DataObject) -> None:
    changed = b.copy()
    leaves = [(p, v) for p, v in _leaves(changed) if np.size(v) > 0]
    path, leaf = data.draw(st.sampled_from(leaves))
    pos = tuple(data.draw(st.integers(0, dim - 1)) for dim in leaf.shape)
    old = leaf[pos]
    if leaf.dtype.kind == "b":
        leaf[pos] = not old
    elif leaf.dtype.kind == "f":
        leaf[pos] = 0.0 if np.isnan(old) else old + 1
    else:
        leaf[pos] = old ^ 1
    assert changed != b and b != changed, path
    assert not changed == b
