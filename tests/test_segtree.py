"""Tests of replaybuf.core.segtree.SegmentTree against a plain-numpy model."""

from __future__ import annotations

import doctest
import math
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import replaybuf.core.segtree as segtree_module
from replaybuf.core.segtree import SegmentTree

SETTINGS = settings(
    max_examples=150,
    deadline=None,  # the first example pays numba's compile / cache load
    suppress_health_check=[HealthCheck.too_slow],
)

# Priorities: zeros (often), small integers and floats of wide dynamic range,
# the last to provoke rounding in sums and in the descent.
priorities = st.one_of(
    st.just(0.0),
    st.integers(0, 5).map(float),
    st.floats(min_value=0.0, max_value=1e6, allow_nan=False, allow_infinity=False),
    st.builds(lambda m, e: m * 10.0**e, st.floats(0.0, 10.0), st.integers(-30, 30)),
)


@st.composite
def filled_trees(draw: st.DrawFn, values: st.SearchStrategy[float] = priorities):
    """A tree after random set operations, and the numpy array it should hold."""
    n = draw(st.integers(1, 300))
    tree = SegmentTree(n)
    model = np.zeros(n)
    for _ in range(draw(st.integers(0, 6))):
        k = draw(st.integers(0, min(2 * n, 64)))
        # Up to twice as many writes as slots, so duplicate indices are common.
        idx = np.array(draw(st.lists(st.integers(0, n - 1), min_size=k, max_size=k)), np.int64)
        if draw(st.booleans()):
            v = draw(values)
            tree[idx] = v
            model[idx] = v
        else:
            vals = np.array(draw(st.lists(values, min_size=k, max_size=k)), np.float64)
            tree[idx] = vals
            model[idx] = vals  # numpy: last write wins, too
    for _ in range(draw(st.integers(0, 3))):  # scalar writes
        i = draw(st.integers(0, n - 1))
        v = draw(values)
        tree[i] = v
        model[i] = v
    return tree, model


def ranges(n: int) -> st.SearchStrategy[tuple[int, int]]:
    return st.tuples(st.integers(0, n), st.integers(0, n)).map(sorted).map(tuple)


def min_positive(a: np.ndarray) -> float:
    pos = a[a > 0]
    return float(pos.min()) if pos.size else math.inf


def check_search_result(model: np.ndarray, v: np.ndarray, idx: np.ndarray) -> None:
    """``idx[k]`` is a positive leaf whose prefix interval contains ``v[k]``, up to rounding."""
    total = model.sum()
    csum = np.cumsum(model)
    assert idx.dtype == np.int64
    assert np.all((idx >= 0) & (idx < model.size))
    assert np.all(model[idx] > 0)
    # np.cumsum and the tree add in different orders; both err by <= n ulps.
    tol = 4 * (model.size + 20) * np.finfo(np.float64).eps * total
    assert np.all(csum[idx] - model[idx] <= v + tol)  # not too far right
    assert np.all(v <= csum[idx] + tol)  # not too far left


# -- model-based property tests -------------------------------------------


@SETTINGS
@given(data=st.data())
def test_matches_numpy_model(data: st.DataObject) -> None:
    tree, model = data.draw(filled_trees())
    n = model.size
    assert len(tree) == n

    # items
    got = tree[np.arange(n)]
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, model)
    i = data.draw(st.integers(0, n - 1))
    assert tree[i] == model[i]
    assert isinstance(tree[i], float)
    idx2d = np.array(data.draw(st.lists(st.integers(0, n - 1), min_size=6, max_size=6)))
    np.testing.assert_array_equal(tree[idx2d.reshape(2, 3)], model[idx2d].reshape(2, 3))

    # sums and minima
    total = tree.reduce()
    assert total == pytest.approx(model.sum(), rel=1e-12, abs=0.0)
    assert tree.reduce(0, n) == total
    assert tree.min() == min_positive(model)
    for lo, hi in data.draw(st.lists(ranges(n), min_size=1, max_size=8)):
        assert tree.reduce(lo, hi) == pytest.approx(model[lo:hi].sum(), rel=1e-12, abs=0.0)
        assert tree.min(lo, hi) == min_positive(model[lo:hi])

    # search
    if total == 0.0:
        with pytest.raises(ValueError, match="all 0"):
            tree.get_prefix_sum_idx(0.0)
        with pytest.raises(ValueError, match="all 0"):
            tree.sample_proportional(np.array([0.5]))
        return
    u = np.array(data.draw(st.lists(st.floats(0.0, 1.0, exclude_max=True), max_size=20)))
    v = np.concatenate([[0.0, np.nextafter(total, 0.0)], u * total])
    v = v[v < total]  # u * total can round up to total when the total is subnormal
    v_before = v.copy()
    idx = tree.get_prefix_sum_idx(v)
    np.testing.assert_array_equal(v, v_before)  # the argument is not modified
    check_search_result(model, v, idx)
    assert [tree.get_prefix_sum_idx(float(x)) for x in v] == idx.tolist()
    # the buffer's path: the same search, scaled inside the kernel
    u_edges = np.concatenate([[0.0, np.nextafter(1.0, 0.0)], u])
    sampled = tree.sample_proportional(u_edges)
    check_search_result(model, u_edges * total, sampled)
    keep = u_edges * total < total
    np.testing.assert_array_equal(sampled[keep], tree.get_prefix_sum_idx(u_edges[keep] * total))


@settings(SETTINGS, max_examples=100)
@given(data=st.data())
def test_search_ties_exact(data: st.DataObject) -> None:
    """Integer priorities keep every sum exact, so the tie rule can be checked exactly.

    Rule (the reference's, plus skipping zero leaves): smallest ``i`` with
    ``v <= cumsum[i]`` and ``tree[i] > 0``.
    """
    tree, model = data.draw(filled_trees(st.integers(0, 1000).map(float)))
    total = tree.reduce()
    if total == 0.0:
        return
    csum = np.cumsum(model)
    assert total == csum[-1]
    v = np.unique(
        np.concatenate([[0.0, np.nextafter(total, 0.0), total - 0.5], csum, csum - 0.5, csum + 0.5])
    )
    v = v[(v >= 0) & (v < total)]
    expected = np.searchsorted(csum, v, side="left")
    expected[v == 0] = np.searchsorted(csum, 0.0, side="right")  # first positive leaf
    np.testing.assert_array_equal(tree.get_prefix_sum_idx(v), expected)
    assert np.all(model[expected] > 0)


@settings(SETTINGS, max_examples=50)
@given(data=st.data())
def test_failed_set_changes_nothing(data: st.DataObject) -> None:
    tree, model = data.draw(filled_trees())
    n = model.size
    before = (tree._sum.copy(), tree._min.copy())
    k = data.draw(st.integers(1, 10))
    idx = np.array(data.draw(st.lists(st.integers(0, n - 1), min_size=k, max_size=k)))
    vals = np.ones(k)
    bad = data.draw(st.integers(0, k - 1))
    if data.draw(st.booleans()):
        idx[bad] = data.draw(st.sampled_from([-1, n, n + 7, -n - 1]))
        with pytest.raises(IndexError):
            tree[idx] = vals
    else:
        vals[bad] = data.draw(st.sampled_from([-1.0, -1e-300, math.nan, math.inf, -math.inf]))
        with pytest.raises(ValueError, match="finite and >= 0"):
            tree[idx] = vals
    np.testing.assert_array_equal(tree._sum, before[0])
    np.testing.assert_array_equal(tree._min, before[1])


# -- fixed examples --------------------------------------------------------


def test_reference_tie_example() -> None:
    # From the reference's own test suite: ties go to the lower index.
    tree = SegmentTree(10)
    tree[np.arange(3)] = np.array([0.1, 0.0, 0.1])
    got = tree.get_prefix_sum_idx(np.array([0.0, 0.1, 0.1 + 1e-6, 0.2 - 1e-6]))
    np.testing.assert_array_equal(got, [0, 0, 2, 2])


def test_ties_and_zero() -> None:
    tree = SegmentTree(6)
    tree[np.arange(6)] = np.array([0.0, 0.0, 2.0, 0.0, 3.0, 0.0])
    vals = [0.0, 1e-300, 1.0, 2.0, 2.5, 4.9999, np.nextafter(5.0, 0.0)]
    # The reference gives 0 (a zero-priority leaf) for v == 0; we skip to leaf 2.
    assert [tree.get_prefix_sum_idx(v) for v in vals] == [2, 2, 2, 2, 4, 4, 4]
    assert isinstance(tree.get_prefix_sum_idx(2.0), int)


def test_rounding_in_descent_is_clamped() -> None:
    # Found by random search: the reference returns 7, a padding leaf of this
    # size-7 tree, for v just below the total.
    prio = np.array(
        [
            0.0,
            4904355901064.71,
            5.955792507972673e-16,
            802361761005655.2,
            4.7478656691935904e17,
            9.219805923176383e-22,
            23047906796194.33,
        ]
    )
    tree = SegmentTree(7)
    tree[np.arange(7)] = prio
    v = np.nextafter(tree.reduce(), 0.0)
    assert v == 4.7561688094306195e17
    assert tree.get_prefix_sum_idx(v) == 6
    np.testing.assert_array_equal(tree.get_prefix_sum_idx(np.array([v])), [6])
    assert tree.sample_proportional(np.array([np.nextafter(1.0, 0.0)]))[0] == 6


def test_size_one_and_powers_of_two() -> None:
    for n in (1, 2, 4, 5, 1024):
        tree = SegmentTree(n)
        tree[n - 1] = 3.0
        assert tree.reduce() == 3.0
        assert tree.min() == 3.0
        assert tree.get_prefix_sum_idx(0.0) == n - 1
        assert tree.get_prefix_sum_idx(2.9) == n - 1
        np.testing.assert_array_equal(tree.sample_proportional(np.array([0.0, 0.99])), [n - 1] * 2)


def test_shapes_and_broadcasting() -> None:
    tree = SegmentTree(8)
    tree[np.array([[0, 1], [2, 3]])] = np.array([[1.0, 2.0], [3.0, 4.0]])
    tree[np.array([4, 5])] = 0.5  # scalar broadcast
    tree[np.array([[6], [7]])] = np.array([1.0, 2.0])[:, None]
    tree[np.array([6, 7], dtype=np.uint8)] = np.array([1.5, 2.5], dtype=np.float32)
    tree[np.int32(3)] = np.float32(4.5)
    tree[[]] = []
    np.testing.assert_array_equal(tree[np.arange(8)], [1, 2, 3, 4.5, 0.5, 0.5, 1.5, 2.5])
    assert tree[np.array([], dtype=np.int64)].shape == (0,)
    assert tree.get_prefix_sum_idx(np.empty((0,))).shape == (0,)
    got = tree.get_prefix_sum_idx(np.array([[0.5, 1.5], [3.5, 15.4]]))
    assert got.shape == (2, 2)
    np.testing.assert_array_equal(got, [[0, 1], [2, 7]])
    assert tree.sample_proportional(np.zeros((3, 1))).shape == (3, 1)
    assert tree.get_prefix_sum_idx([0.5, 1.5]).tolist() == [0, 1]  # lists work too


def test_negative_zero_and_repr_and_pickle() -> None:
    tree = SegmentTree(3)
    tree[np.array([0, 1])] = np.array([-0.0, 2.0])
    tree[2] = -0.0
    assert math.copysign(1.0, tree[0]) == 1.0
    assert math.copysign(1.0, tree[2]) == 1.0
    assert tree.min() == 2.0
    assert repr(tree) == "SegmentTree(size=3, total=2.0)"
    clone = pickle.loads(pickle.dumps(tree))
    np.testing.assert_array_equal(clone[np.arange(3)], tree[np.arange(3)])
    clone[1] = 1.0
    assert (clone.reduce(), tree.reduce()) == (1.0, 2.0)


def test_reduce_and_min_ranges() -> None:
    tree = SegmentTree(5)
    tree[np.arange(5)] = np.array([1.0, 0.0, 4.0, 2.0, 8.0])
    assert tree.reduce(0, -1) == 7.0
    assert tree.reduce(-2) == 10.0
    assert tree.reduce(-5, -3) == 1.0
    assert tree.reduce(3, 3) == 0.0
    assert tree.reduce(start=2, end=5) == 14.0
    assert tree.reduce(np.int64(1), np.int64(3)) == 4.0
    assert tree.min(1, 2) == math.inf
    assert tree.min(2, 2) == math.inf
    assert tree.min(-2) == 2.0
    assert tree.min(0, 2) == 1.0
    for lo, hi in [(3, 1), (0, 6), (-6, 2), (0, -6), (6, 6)]:
        with pytest.raises(ValueError, match="invalid range"):
            tree.reduce(lo, hi)
        with pytest.raises(ValueError, match="invalid range"):
            tree.min(lo, hi)
    for args in [(0.0, 2), (0, 2.0), ("0",), (None,)]:
        with pytest.raises(TypeError):
            tree.reduce(*args)
        with pytest.raises(TypeError):
            tree.min(*args)


# -- errors ----------------------------------------------------------------


def test_constructor_errors() -> None:
    for bad in (0, -1, np.int64(0)):
        with pytest.raises(ValueError, match=">= 1"):
            SegmentTree(bad)
    for bad in (1.5, 2.0, "3", None, True):
        with pytest.raises(TypeError):
            SegmentTree(bad)  # type: ignore[arg-type]
    assert len(SegmentTree(np.int16(7))) == 7


def test_item_errors() -> None:
    tree = SegmentTree(5)
    for bad in (-1, 5, 100, np.int64(-1)):
        with pytest.raises(IndexError, match="out of range"):
            tree[bad]
        with pytest.raises(IndexError, match="out of range"):
            tree[bad] = 1.0
        with pytest.raises(IndexError, match="out of range"):
            tree[np.array([0, bad])]
        with pytest.raises(IndexError, match="out of range"):
            tree[np.array([0, bad])] = 1.0
    for bad_index in (1.0, np.array([0.0, 1.0]), np.array([True, False]), True, slice(0, 2)):
        with pytest.raises(TypeError, match="integer"):
            tree[bad_index]
        with pytest.raises(TypeError, match="integer"):
            tree[bad_index] = 1.0
    for bad_value in (-1.0, math.nan, math.inf, np.float32(-2.0)):
        with pytest.raises(ValueError, match="finite and >= 0"):
            tree[0] = bad_value
        with pytest.raises(ValueError, match="finite and >= 0"):
            tree[np.array([0, 1])] = bad_value
    with pytest.raises(ValueError, match="cannot set"):
        tree[np.array([0, 1, 2])] = np.array([1.0, 2.0])
    assert tree.reduce() == 0.0
    assert tree.min() == math.inf


def test_search_errors() -> None:
    tree = SegmentTree(4)
    with pytest.raises(ValueError, match="all 0"):
        tree.get_prefix_sum_idx(0.0)
    with pytest.raises(ValueError, match="all 0"):
        tree.get_prefix_sum_idx(np.array([0.0]))
    with pytest.raises(ValueError, match="all 0"):
        tree.sample_proportional(np.array([0.0]))
    tree[np.arange(4)] = 1.0
    for bad in (-1e-300, -1.0, float(np.nextafter(4.0, 5.0)), 5.0, math.nan, math.inf):
        with pytest.raises(ValueError, match="outside"):
            tree.get_prefix_sum_idx(bad)
        with pytest.raises(ValueError, match="outside"):
            tree.get_prefix_sum_idx(np.array([1.0, bad]))
    for bad in (1.0, -0.5, math.nan):
        with pytest.raises(ValueError, match="outside"):
            tree.sample_proportional(np.array([0.5, bad]))
    tree[0] = 1.5e308
    tree[1] = 1.5e308  # the total overflows to inf
    with pytest.raises(ValueError, match="inf"):
        tree.sample_proportional(np.array([0.5]))


# -- packaging -------------------------------------------------------------


def test_docstring_examples() -> None:
    result = doctest.testmod(segtree_module, extraglobs={"np": np})
    assert result.attempted > 0
    assert result.failed == 0


def test_import_does_not_import_numba() -> None:
    # The directory holding the package under test (not resolved: it may be a link farm),
    # not the package's own: there its subpackage io would shadow the standard library's.
    src = str(Path(segtree_module.__file__).parents[2])
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([src, os.environ.get("PYTHONPATH", "")]))
    code = "import replaybuf.core.segtree, sys; assert 'numba' not in sys.modules, 'numba imported'"
    proc = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 0, proc.stderr


@settings(max_examples=50, deadline=None)
@given(
    size=st.integers(1, 200),
    writes=st.lists(
        st.tuples(st.integers(0, 199), st.floats(0, 100, allow_nan=False)), max_size=60
    ),
)
def test_untracked_min_agrees_with_tracked(size: int, writes: list[tuple[int, float]]) -> None:
    tracked, untracked = SegmentTree(size), SegmentTree(size, track_min=False)
    for i, v in writes:
        if i < size:
            tracked[i] = v
            untracked[np.array([i])] = np.array([v])
    assert untracked.reduce() == tracked.reduce()
    assert untracked.min() == tracked.min()
    assert untracked.min(0, size // 2) == tracked.min(0, size // 2)
    if tracked.reduce() > 0:
        u = np.array([0.0, 0.25, 0.5, 0.75, 0.9]) * tracked.reduce()
        u = u[u < tracked.reduce()]  # u * total can round up to total when it is subnormal
        assert np.array_equal(untracked.get_prefix_sum_idx(u), tracked.get_prefix_sum_idx(u))
    before = untracked.reduce()
    with pytest.raises(ValueError):
        untracked[np.array([0])] = np.array([-1.0])
    assert untracked.reduce() == before


def test_search_at_exactly_the_total_gives_the_last_positive_leaf() -> None:
    # The documented rule (smallest i with v <= prefix sum) holds at v == total too.
    tree = SegmentTree(6)
    tree[np.arange(6)] = np.array([1.0, 0.0, 2.0, 3.0, 0.0, 0.0])
    assert tree.get_prefix_sum_idx(6.0) == 3
    assert tree.get_prefix_sum_idx(np.array([0.0, 6.0, 5.5])).tolist() == [0, 3, 3]
    tree[np.arange(6)] = np.array([0.1, 0.2, 0.0, 0.0, 0.0, 0.7])
    total = tree.reduce()
    assert tree.get_prefix_sum_idx(total) == 5
    assert tree.get_prefix_sum_idx(np.array([total])).tolist() == [5]
