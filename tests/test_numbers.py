"""Bad numbers, by class: every refusal names what it refuses and changes nothing.

- priorities: ``update_weight`` checks the priorities it would set (each
  ``(|td| + eps) ** alpha`` > 0 and at most the limit that keeps the total and
  the priority of new transitions finite) and the new tree total;
- float narrowing: a finite value that would overflow its column to ``inf`` is
  a TypeError; rounding and underflow are accepted; NaN and inf are stored;
- ``np.errstate``: no add form depends on NumPy's error state;
- ``set_batch``: whatever it accepts saves and loads back to the same state;
- the rest: bfloat16 tensors, capacities, cache ids, ``stack_num``, the
  min-tree's untouched memory, and values a file cannot hold.
"""

from __future__ import annotations

import math
import pickle
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from _state import assert_states_equal
from replaybuf import (
    Batch,
    CachedReplayBuffer,
    ComposedReplayBuffer,
    PrioritizedReplayBuffer,
    PrioritizedVectorReplayBuffer,
    ReplayBuffer,
    VectorReplayBuffer,
)
from replaybuf.buffer.config import MAX_SLOTS, BufferConfig
from replaybuf.core.segtree import SegmentTree

SETTINGS = settings(
    max_examples=60,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
EPS = float(np.finfo(np.float32).eps)
FLOAT_MAX = float(np.finfo(np.float64).max)


def step(**changes: Any) -> dict[str, Any]:
    row: dict[str, Any] = dict(obs=np.zeros(2), act=0, rew=1.0, terminated=False, truncated=False)
    row.update(changes)
    return row


def rows(n: int, **changes: Any) -> dict[str, Any]:
    data: dict[str, Any] = dict(
        obs=np.zeros((n, 2)),
        act=np.zeros(n, np.int64),
        rew=np.ones(n),
        terminated=np.zeros(n, bool),
        truncated=np.zeros(n, bool),
    )
    data.update(changes)
    return data


def tree_arrays(buf: Any) -> tuple[np.ndarray, ...]:
    tree = buf.weight
    return (tree._sum.copy(),) + (() if tree._min is None else (tree._min.copy(),))


def assert_unchanged(buf: Any, before: dict[str, Any], trees: tuple[np.ndarray, ...] = ()) -> None:
    assert_states_equal(buf.state_dict(), before)
    if trees:
        for now, then in zip(tree_arrays(buf), trees, strict=True):
            np.testing.assert_array_equal(now, then)


# -- 1. priorities --------------------------------------------------------------------------

# TD errors over every magnitude a float64 has (finite ones; NaN/inf are refused anyway).
td_errors = st.floats(allow_nan=False, allow_infinity=False) | st.sampled_from(
    [0.0, 1e-300, 1e-30, 1.0, 1e10, 1e100, 1e300, -1e300, FLOAT_MAX]
)


@SETTINGS
@given(
    size=st.integers(1, 40),
    stored=st.integers(1, 40),
    alpha=st.sampled_from([0.1, 0.6, 1.0, 2.0, 7.0, 30.0, 47.0, 60.0, 200.0]),
    weight_norm=st.booleans(),
    updates=st.lists(st.lists(td_errors, min_size=1, max_size=6), min_size=1, max_size=4),
    data=st.data(),
)
def test_update_weight_never_leaves_a_priority_that_breaks_sampling(
    size: int,
    stored: int,
    alpha: float,
    weight_norm: bool,
    updates: list[list[float]],
    data: Any,
) -> None:
    buf = PrioritizedReplayBuffer(size, alpha=alpha, beta=0.4, weight_norm=weight_norm)
    for t in range(min(stored, size)):
        buf.add(step(act=t))
    n = len(buf)
    for tds in updates:
        idx = np.array(
            data.draw(st.lists(st.integers(0, n - 1), min_size=len(tds), max_size=len(tds)))
        )
        td = np.array(tds)
        before, trees, max_prio = buf.state_dict(), tree_arrays(buf), buf.sampler.max_prio
        with np.errstate(all="ignore"):
            expected = (np.abs(td) + EPS) ** alpha
        limit = buf.sampler.priority_limit
        bad = np.flatnonzero(~((expected > 0) & (expected <= limit)))
        if bad.size:
            with pytest.raises(ValueError, match=f"position {bad[0]} ") as info:
                buf.update_weight(idx, td)
            assert "alpha" in str(info.value)
            assert_unchanged(buf, before, trees)
            assert buf.sampler.max_prio == max_prio
            continue
        buf.update_weight(idx, td)
        # The last write of a slot wins. The kernel's pow and NumPy's may differ in the last
        # bits (NumPy's SIMD pow on some machines): a few ULPs apart at most.
        last = {int(i): k for k, i in enumerate(idx)}
        for i, k in last.items():
            np.testing.assert_array_max_ulp(buf.weight[i], expected[k], maxulp=4)
        # Every stored slot stays sampleable, the total and new transitions' priority finite.
        prio = buf.weight[np.arange(n)]
        assert (prio > 0).all() and np.isfinite(prio).all()
        assert math.isfinite(buf.weight.reduce())
        assert buf.sampler.max_prio**alpha <= limit
        batch, indices = buf.sample(8)
        assert np.isfinite(batch.weight).all()
        assert set(indices.tolist()) <= set(range(n))
    if len(buf) < size:  # a new transition enters at max_prio ** alpha: finite, total too
        buf.add(step())
        assert 0 < buf.weight[len(buf) - 1] < math.inf and math.isfinite(buf.weight.reduce())


@pytest.mark.parametrize(
    ("alpha", "td", "what"),
    [(60.0, 0.0, "underflows to 0"), (50.0, 1e10, "above"), (1.0, FLOAT_MAX, "above")],
)
def test_update_weight_names_the_position_and_the_value(alpha: float, td: float, what: str) -> None:
    buf = PrioritizedReplayBuffer(8, alpha=alpha, beta=0.4, weight_norm=False)
    for _ in range(4):
        buf.add(step())
    before, trees = buf.state_dict(), tree_arrays(buf)
    with pytest.raises(ValueError, match=what) as info:
        buf.update_weight(np.array([0, 3, 2]), np.array([1.0, 1.0, td]))
    assert "position 2 (index 2" in str(info.value) and repr(td) in str(info.value)
    assert_unchanged(buf, before, trees)


def test_the_tree_total_is_checked_exactly_after_direct_tree_writes() -> None:
    # Priorities above the update limit can only come from writing the live tree
    # (buf.weight) directly (a state holding them does not load); an update is then
    # refused exactly when the total it leads to overflows.
    buf = PrioritizedReplayBuffer(4, alpha=1.0, beta=0.4, weight_norm=False)
    for _ in range(3):
        buf.add(step())
    state = buf.state_dict()
    state["sampler"]["priorities"] = np.array([8e307, 8e307, 1.0, 0.0])
    with pytest.raises(ValueError, match="at most"):
        buf.load_state_dict(state)
    buf.weight[np.arange(3)] = np.array([8e307, 8e307, 1.0])
    big = buf.sampler.priority_limit * 0.9  # allowed per entry
    before, trees = buf.state_dict(), tree_arrays(buf)
    with pytest.raises(ValueError, match="overflow to inf"):
        buf.update_weight(np.array([2]), np.array([big]))  # 1.6e308 + 2e307: inf
    assert_unchanged(buf, before, trees)
    buf.update_weight(np.array([0]), np.array([big]))  # replaces 8e307: finite
    assert math.isfinite(buf.weight.reduce())
    assert buf.weight[0] == (big + EPS) ** 1.0


@pytest.mark.parametrize(
    ("index", "weight"),
    [([], []), (np.array([], np.int64), np.array([])), ((), ()), (np.zeros(0), np.zeros(0))],
)
def test_update_weight_with_nothing_is_a_no_op(index: Any, weight: Any) -> None:
    buf = PrioritizedReplayBuffer(4, alpha=0.6, beta=0.4)
    buf.add(step())
    before, trees = buf.state_dict(), tree_arrays(buf)
    buf.update_weight(index, weight)
    assert_unchanged(buf, before, trees)
    with pytest.raises(ValueError, match="1 weights for 0 indices"):
        buf.update_weight([], [1.0])


def test_update_weight_refuses_what_is_not_a_number() -> None:
    buf = PrioritizedReplayBuffer(4, alpha=0.6, beta=0.4)
    buf.add(step())
    before = buf.state_dict()
    for bad in (np.array(["x"]), np.array([1 + 2j]), np.array([None], dtype=object)):
        with pytest.raises(TypeError, match="new_weight"):
            buf.update_weight(np.array([0]), bad)
    with pytest.raises(TypeError, match="index"):
        buf.update_weight(np.array([0.5]), np.array([1.0]))
    for bad_td in (np.nan, np.inf, -np.inf):
        with pytest.raises(ValueError, match="position 0"):
            buf.update_weight(np.array([0]), np.array([bad_td]))
    assert_unchanged(buf, before)


def test_init_weight_and_set_beta_keep_validating() -> None:
    buf = PrioritizedReplayBuffer(4, alpha=0.6, beta=0.4)
    buf.add(step())
    buf.add(step())
    before, trees = buf.state_dict(), tree_arrays(buf)
    for bad, error in [(2, IndexError), (-1, IndexError), (4, IndexError), ([0, 3], IndexError)]:
        with pytest.raises(error, match="holds no transition"):
            buf.init_weight(bad)
    with pytest.raises(TypeError, match="integers"):
        buf.init_weight(np.array([0.7]))
    for beta in (math.nan, math.inf, -0.5, "1", True, None):
        with pytest.raises((TypeError, ValueError), match="beta"):
            buf.set_beta(beta)
    assert_unchanged(buf, before, trees)
    assert buf.options["beta"] == 0.4
    buf.init_weight(np.array([1]))
    buf.init_weight([])
    # What init_weight leaves still loads: priorities positive exactly on stored slots.
    ComposedReplayBuffer.from_state(buf.config, buf.state_dict())


# -- 2. float narrowing ---------------------------------------------------------------------

NARROW = [np.float16, np.float32, np.complex64]
edge_values = st.floats(allow_nan=True, allow_infinity=True, width=64) | st.sampled_from(
    [3.4028235e38, 3.4028236e38, 3.5e38, 65504.0, 65519.0, 65520.0, 7e4, 1e-50, 1e-40, 1e-8]
)


def overflows(value: Any, dtype: Any) -> bool:
    """Whether a finite ``value`` becomes ``inf`` in ``dtype`` (the refused case)."""
    with np.errstate(all="ignore"):
        cast = np.asarray(value).astype(dtype)
    return bool(np.any(np.isinf(cast) & np.isfinite(np.asarray(value))))


def add_in_form(buf: Any, form: str, value: Any, key: str) -> Any:
    """Add one step carrying ``value`` under ``key`` in the given add form."""
    if form == "single":
        return buf.add(step(**{key: value}) if key != "x" else step(info={"x": value}))
    count = buf.buffer_num if form == "rows" else 1
    ids = None if form == "rows" else [0]
    arr = np.stack([np.asarray(value)] * count)
    data = rows(count, **({key: arr} if key != "x" else {"info": {"x": arr}}))
    return buf.add(data, buffer_ids=ids)


@SETTINGS
@given(
    dtype=st.sampled_from(NARROW),
    key=st.sampled_from(["obs", "rew", "x"]),
    form=st.sampled_from(["single", "single_row", "rows"]),
    values=st.lists(edge_values, min_size=1, max_size=6),
    raise_errors=st.booleans(),
)
def test_a_value_that_overflows_its_column_is_refused_on_every_path(
    dtype: Any, key: str, form: str, values: list[float], raise_errors: bool
) -> None:
    assume(not (key == "rew" and dtype is np.complex64))  # rewards are real
    make: Callable[[], Any] = (
        (lambda: VectorReplayBuffer(6, 2)) if form == "rows" else (lambda: ReplayBuffer(6))
    )
    bufs = [make(), make()]
    bufs[1]._writer.fast = False
    first = np.zeros(2, dtype) if key == "obs" else dtype(0)
    for buf in bufs:
        add_in_form(buf, form, first, key)
        assert (buf.info.x if key == "x" else buf[key]).dtype == dtype
    for value in values:
        v = value if key != "obs" else np.array([value, 0.0])
        for buf in bufs:
            before = buf.state_dict()
            with np.errstate(all="raise" if raise_errors else "warn"):
                if overflows(value, dtype):
                    with pytest.raises(TypeError, match=f"key '(info/)?{key}'.*overflows"):
                        add_in_form(buf, form, v, key)
                    assert_unchanged(buf, before)
                    continue
                index = add_in_form(buf, form, v, key)[0]
            column = buf.info.x if key == "x" else buf._storage.tree[key]
            with np.errstate(all="ignore"):
                want = np.asarray(v).astype(dtype)
            got = column[index[0]]
            assert got.tobytes() == np.broadcast_to(want, got.shape).tobytes()
        assert_states_equal(bufs[0].state_dict(), bufs[1].state_dict())


def test_narrowing_rules_documented() -> None:
    buf = ReplayBuffer(4)
    buf.add(step(obs=np.zeros(2, np.float32), rew=np.float32(0)))
    buf.add(step(obs=np.array([1e-50, 1 / 3]), rew=1e-45))  # underflow, rounding: accepted
    assert buf.obs[1].tolist() == [0.0, float(np.float32(1 / 3))]
    assert buf.rew[1] == np.float32(1e-45)  # a subnormal
    buf.add(step(obs=np.array([np.nan, -np.inf]), rew=np.inf))  # representable: stored
    assert np.isnan(buf.obs[2, 0]) and buf.obs[2, 1] == -np.inf and buf.rew[2] == np.inf
    with pytest.raises(TypeError, match="key 'rew': value 1e\\+300 overflows"):
        buf.add(step(obs=np.zeros(2, np.float32), rew=1e300))
    with pytest.raises(TypeError, match="key 'obs'"):
        buf.add(step(obs=np.array([0.0, -1e39])))
    assert len(buf) == 3


def test_a_longdouble_reward_beyond_float64_is_refused() -> None:
    buf = ReplayBuffer(4)
    huge = np.longdouble(FLOAT_MAX) * 4
    if not np.isfinite(huge):
        pytest.skip("longdouble is float64 here")
    buf.add(step(rew=np.longdouble(1)))
    before = buf.state_dict()
    with np.errstate(all="raise"), pytest.raises(TypeError, match="key 'rew'"):
        buf.add(step(rew=huge))
    assert_unchanged(buf, before)


# -- 3. np.errstate -------------------------------------------------------------------------

FACES: dict[str, Callable[[], Any]] = {
    "plain": lambda: ReplayBuffer(5),
    "prio": lambda: PrioritizedReplayBuffer(5, alpha=0.6, beta=0.4, weight_norm=False),
    "vector": lambda: VectorReplayBuffer(6, 2),
    "prio_vector": lambda: PrioritizedVectorReplayBuffer(6, 2, alpha=0.6, beta=0.4),
    "cached": lambda: CachedReplayBuffer(ReplayBuffer(6), 2, 3),
}
edge = st.sampled_from(
    [0.0, 1.0, -2.5, 1e-50, 1e-40, 1e-8, 65519.0, 7e4, 3.4e38, 3.5e38, 1e300, math.nan, math.inf]
)


@st.composite
def an_add(draw: Any, face: str, narrow: Any) -> tuple[dict[str, Any], Any]:
    """One add for ``face`` (single or rows), with edge values in every column."""
    many = face in ("vector", "prio_vector", "cached")
    as_row = not many and draw(st.booleans())
    n = 2 if many else 1
    if many and draw(st.booleans()):
        n, ids = 1, [draw(st.integers(0, 1))]
    else:
        ids = None if many else ([0] if as_row else None)
    obs = np.array([[draw(edge), draw(edge)] for _ in range(n)])
    rew = np.array([draw(edge) for _ in range(n)])
    x = np.array([draw(edge) for _ in range(n)])
    term = np.array([draw(st.booleans()) for _ in range(n)])
    data = dict(
        obs=obs,
        act=np.arange(n),
        rew=rew,
        terminated=term,
        truncated=np.zeros(n, bool),
        info={"x": x},
    )
    if ids is None and not many:
        data = {
            k: (v[0] if isinstance(v, np.ndarray) else {"x": v["x"][0]}) for k, v in data.items()
        }
        if draw(st.booleans()):  # Python scalars, the fast path's favourite form
            data["rew"] = float(data["rew"])
            data["terminated"] = bool(data["terminated"])
            data["truncated"] = bool(data["truncated"])
    return data, ids


@SETTINGS
@given(
    face=st.sampled_from(sorted(FACES)),
    narrow=st.sampled_from([np.float16, np.float32]),
    data=st.data(),
)
def test_no_add_form_depends_on_numpys_error_state(face: str, narrow: Any, data: Any) -> None:
    """Under ``np.errstate(all="raise")`` every add either succeeds with the data it
    succeeds with otherwise, or raises and changes nothing (fast and general path)."""
    bufs = [FACES[face]() for _ in range(3)]
    bufs[2]._writer.fast = False
    first, ids = data.draw(an_add(face, narrow))
    first["obs"] = np.zeros_like(first["obs"], dtype=narrow)
    first["rew"] = np.zeros_like(np.asarray(first["rew"]), dtype=np.float32)
    first["info"] = {"x": np.zeros_like(np.asarray(first["info"]["x"]), dtype=narrow)}
    for buf in bufs:
        buf.add(Batch(first), buffer_ids=ids)
    for _ in range(data.draw(st.integers(1, 6))):
        payload, ids = data.draw(an_add(face, narrow))
        outcomes = []
        for k, buf in enumerate(bufs):
            before = buf.state_dict()
            with np.errstate(all="raise" if k != 1 else "ignore"):
                try:
                    result = buf.add(Batch(payload), buffer_ids=ids)
                except (TypeError, ValueError) as exc:
                    assert not isinstance(exc, FloatingPointError)
                    assert_unchanged(buf, before)
                    outcomes.append((type(exc), str(exc)))
                    continue
            outcomes.append(repr([np.asarray(part).tolist() for part in result]))
        assert outcomes[0] == outcomes[1] == outcomes[2], (payload, ids)
        assert_states_equal(bufs[0].state_dict(), bufs[1].state_dict())
        assert_states_equal(bufs[0].state_dict(), bufs[2].state_dict())


def test_update_and_set_batch_under_raise() -> None:
    src = ReplayBuffer(4)
    for v in (1e300, 1e-50, math.nan):
        src.add(step(obs=np.array([v, 0.0])))
    dst = ReplayBuffer(4)
    dst.add(step(obs=np.zeros(2, np.float32)))
    before = dst.state_dict()
    with np.errstate(all="raise"), pytest.raises(TypeError, match=r"key 'obs'.*overflows"):
        dst.update(src)
    assert_unchanged(dst, before)
    small = ReplayBuffer(4)
    small.add(step(obs=np.array([1e-50, 0.0])))
    with np.errstate(all="raise"):
        dst.update(small)
    assert dst.obs[1].tolist() == [0.0, 0.0]


# -- 4. set_batch ---------------------------------------------------------------------------


@st.composite
def set_batch_input(draw: Any, n: int) -> dict[str, Any]:
    """Batches of ``n`` rows, plausible and not: flags of every kind and shape, rewards of
    every dtype, text, objects, nested info, missing keys."""
    # Mostly plausible values, so that many batches are accepted and go through files.
    flag_kind = st.sampled_from(["bool"] * 12 + ["int", "float", "2d", "short"])

    def flags() -> Any:
        kind = draw(flag_kind)
        bits = np.array([draw(st.booleans()) for _ in range(n)])
        return {
            "bool": bits,
            "int": bits.astype(np.int64),
            "float": bits.astype(float),
            "2d": bits[:, None],
            "short": bits[: max(n - 1, 1)] if n > 1 else bits[:, None],
        }[kind]

    obs_kind = draw(
        st.sampled_from(["f32", "f64", "int", "str", "dict", "obj"] * 3 + ["nul", "bytes"])
    )
    obs: Any = {
        "f32": np.arange(n * 2, dtype=np.float32).reshape(n, 2),
        "f64": np.linspace(-1e300, 1e300, n),
        "int": np.arange(n, dtype=np.int16),
        "str": np.array([f"s{i}é" for i in range(n)]),
        "dict": {"a": np.arange(n), "b": {"c": np.ones((n, 1), np.float16)}},
        "obj": np.array([None] * n, dtype=object),
        "nul": np.array(["a\0b"] * n),
        "bytes": np.array([b"x"] * n),
    }[obs_kind]
    if obs_kind == "obj" and draw(st.booleans()):
        obs = np.array([f"t{i}" if i % 2 else None for i in range(n)], dtype=object)
    elif obs_kind == "obj" and draw(st.booleans()):
        obs = np.empty(n, dtype=object)
        obs[:] = [(i,) for i in range(n)]
    rew_dtype = draw(
        st.sampled_from([np.float64, np.float32, np.float16] * 3 + [np.int64, np.complex64])
    )
    rew_shape = draw(st.sampled_from([(n,), (n,), (n, 2)]))
    batch: dict[str, Any] = {
        "obs": obs,
        "act": np.arange(n),
        "rew": np.ones(rew_shape, rew_dtype),
        "terminated": flags(),
        "truncated": flags(),
    }
    if draw(st.booleans()):
        batch["done"] = flags()
    if draw(st.booleans()):
        batch["obs_next"] = np.arange(n, dtype=np.float64)
    info_kind = draw(st.sampled_from(["none", "num", "text"] * 3 + ["when", "void"]))
    if info_kind == "num":
        batch["info"] = {"t": np.arange(n), "u": {"v": np.full(n, np.nan)}}
    elif info_kind == "when":
        batch["info"] = {"t": np.arange(n).astype("datetime64[s]")}
    elif info_kind == "void":
        batch["info"] = {"t": np.zeros(n, dtype=[("a", "i4"), ("b", "f4")])}
    elif info_kind == "text":
        batch["info"] = {"t": np.array(["x"] * n, dtype=object)}
    for key in draw(st.lists(st.sampled_from(sorted(batch)), max_size=2, unique=True)):
        del batch[key]
    return batch


@settings(SETTINGS, max_examples=120)
@given(
    size=st.integers(1, 6),
    stored=st.integers(0, 6),
    prio=st.booleans(),
    data=st.data(),
)
def test_what_set_batch_accepts_saves_and_loads_back(
    tmp_path: Path, size: int, stored: int, prio: bool, data: Any
) -> None:
    if prio:
        buf: Any = PrioritizedReplayBuffer(size, alpha=0.6, beta=0.4)
    else:
        buf = ReplayBuffer(size)
    for t in range(min(stored, size)):
        buf.add(step(act=t))
    batch = data.draw(set_batch_input(size))
    before = buf.state_dict()
    try:
        buf.set_batch(Batch(batch))
    except (TypeError, ValueError, KeyError):
        assert_unchanged(buf, before)
        return
    state = buf.state_dict()
    # The flags are bools of one per slot, done is their OR, rew is float.
    if "terminated" in state["data"] and "truncated" in state["data"]:
        d = state["data"]
        np.testing.assert_array_equal(
            d["done"][: len(buf)], (d["terminated"] | d["truncated"])[: len(buf)]
        )
    # Through a state dict, a pickle and a file, the state comes back whole.
    again = type(buf).from_state(buf.config, state)
    assert_states_equal(again.state_dict(), state)
    assert_states_equal(pickle.loads(pickle.dumps(buf)).state_dict(), state)
    path = tmp_path / f"b{data.draw(st.integers(0, 10**9))}.h5"
    buf.save_hdf5(str(path))
    loaded = type(buf).load_hdf5(str(path))
    assert_states_equal(loaded.state_dict(), state)


def test_set_batch_refusals_name_the_key() -> None:
    buf = ReplayBuffer(3)
    buf.add(step())
    ok = dict(
        obs=np.zeros((3, 2)), act=np.zeros(3, np.int64), rew=np.zeros(3),
        terminated=np.zeros(3, bool), truncated=np.zeros(3, bool),
    )  # fmt: skip
    before = buf.state_dict()
    cases: list[tuple[dict[str, Any], type[Exception], str]] = [
        ({"terminated": np.zeros(3, np.int64)}, TypeError, "'terminated' must hold bools"),
        ({"truncated": np.zeros((3, 1), bool)}, ValueError, "'truncated' must be one flag"),
        ({"rew": np.zeros(3, np.int64)}, TypeError, "'rew' must hold floats"),
        ({"rew": np.zeros((3, 2))}, ValueError, "'rew' must have shape"),
        ({"obs": np.array([b"a", b"b", b"c"])}, TypeError, "key 'obs': bytes"),
        ({"obs": np.array(["a\0", "b\0c", "d"])}, TypeError, "key 'obs': a string containing"),
    ]
    for change, error, message in cases:
        with pytest.raises(error, match=message):
            buf.set_batch(Batch({**ok, **change}))
        assert_unchanged(buf, before)
    with pytest.raises(ValueError, match=r"needs \['rew'\]"):
        buf.set_batch(Batch({k: v for k, v in ok.items() if k != "rew"}))
    assert_unchanged(buf, before)


# -- 5. smaller ones ------------------------------------------------------------------------


def test_bfloat16_and_float8_tensors_are_widened_exactly() -> None:
    torch = pytest.importorskip("torch")
    values = torch.tensor([1.5, -3.0e38, 1e-40, float("nan")], dtype=torch.float32)
    for dtype in (torch.bfloat16, torch.float8_e4m3fn, torch.float8_e5m2):
        t = values.to(dtype)
        buf = ReplayBuffer(4)
        buf.add(step(obs=t, info={"x": t}, rew=t[0]))
        want = t.float().numpy()
        assert buf.obs.dtype == np.float32 and buf.info.x.dtype == np.float32
        np.testing.assert_array_equal(buf.obs[0], want)
        np.testing.assert_array_equal(buf.info.x[0], want)
        assert buf.rew[0] == 1.5
        np.testing.assert_array_equal(Batch(a={"b": t}).to_numpy().a.b, want)
        assert Batch(a=t) == Batch(a=t.clone())
    buf = ReplayBuffer(4)
    buf.add(rows(1, obs=torch.zeros((1, 2), dtype=torch.bfloat16)), buffer_ids=[0])
    assert buf.obs.dtype == np.float32


def test_a_tensor_numpy_cannot_hold_is_refused_naming_the_key() -> None:
    torch = pytest.importorskip("torch")
    bad = torch.zeros(2, dtype=torch.bits8)
    buf = ReplayBuffer(4)
    buf.add(step())
    before = buf.state_dict()
    with pytest.raises(TypeError, match=r"key 'info/deep/x'.*bits8"):
        buf.add(step(info={"deep": {"x": bad}}))
    with pytest.raises(TypeError, match=r"key 'obs'.*bits8"):
        buf.add(step(obs=bad))
    assert_unchanged(buf, before)
    with pytest.raises(TypeError, match=r"key 'a\.b'"):
        Batch(a={"b": bad}).to_numpy()


def test_update_weight_takes_bfloat16_td_errors() -> None:
    torch = pytest.importorskip("torch")
    buf = PrioritizedReplayBuffer(4, alpha=1.0, beta=0.4)
    buf.add(step())
    buf.update_weight(np.array([0]), torch.tensor([2.0], dtype=torch.bfloat16))
    assert buf.weight[0] == 2.0 + EPS


@pytest.mark.parametrize(
    ("make", "name"),
    [
        (lambda: ReplayBuffer(size=2**63), "size"),
        (lambda: ReplayBuffer(size=MAX_SLOTS + 1), "size"),
        (lambda: PrioritizedReplayBuffer(2**64, alpha=0.6, beta=0.4), "size"),
        (lambda: VectorReplayBuffer(2**63, 4), "total_size"),
        (lambda: VectorReplayBuffer(MAX_SLOTS, 3), "total_size"),
        (lambda: VectorReplayBuffer(8, 2**40), "buffer_num"),
        (lambda: CachedReplayBuffer(ReplayBuffer(4), 2, 2**63), "max_episode_length"),
        (lambda: ComposedReplayBuffer(2**70), "capacities"),
        (lambda: ComposedReplayBuffer([MAX_SLOTS, MAX_SLOTS]), "add up"),
    ],
)
def test_capacities_beyond_the_limit_are_refused_naming_them(make: Any, name: str) -> None:
    with pytest.raises(ValueError, match=name):
        make()


def test_an_allocation_that_fails_names_the_size() -> None:
    with pytest.raises(MemoryError, match=str(2**47)):
        ReplayBuffer(2**47)  # 1 PiB of slot generations
    buf = ReplayBuffer(2**24)
    buf.add(step())
    before = buf.state_dict()
    # A column of 2**24 rows of 2**24 bytes: 256 TiB, more than any address space.
    with pytest.raises(MemoryError, match=r"key 'info/huge'.*16777216 rows"):
        buf.add(step(info={"huge": np.zeros(2**24, np.uint8)}))
    assert_unchanged(buf, before)  # refused before any slot was claimed


@SETTINGS
@given(
    caches=st.integers(1, 4),
    ids=st.lists(st.integers(-2, 6), min_size=1, max_size=5),
)
def test_cached_buffer_errors_show_the_callers_ids(caches: int, ids: list[int]) -> None:
    buf = CachedReplayBuffer(ReplayBuffer(8), caches, 3)
    n = len(ids)
    before = buf.state_dict()
    valid = all(0 <= i < caches for i in ids) and len(set(ids)) == n
    for count in (n, n + 1):
        try:
            buf.add(Batch(rows(count)), buffer_ids=ids)
        except (ValueError, IndexError) as exc:
            assert not (valid and count == n), exc
            assert str(ids) in str(exc) or f"[0, {caches})" in str(exc), exc
            internal = [i + 1 for i in ids]
            assert str(internal) not in str(exc) or internal == ids, exc
            assert_unchanged(buf, before)
            continue
        assert valid and count == n
        before = buf.state_dict()


@SETTINGS
@given(caps=st.lists(st.integers(1, 6), min_size=1, max_size=4), stack_num=st.integers(1, 8))
def test_a_stack_longer_than_a_lane_is_refused(caps: list[int], stack_num: int) -> None:
    if stack_num <= min(caps):
        assert BufferConfig(capacities=tuple(caps), stack_num=stack_num).stack_num == stack_num
        return
    with pytest.raises(ValueError, match=rf"stack_num \({stack_num}\).*{min(caps)}"):
        BufferConfig(capacities=tuple(caps), stack_num=stack_num)
    with pytest.raises(ValueError, match="stack_num"):
        ReplayBuffer(min(caps), stack_num=stack_num)


def _rss_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024
    raise OSError("no VmRSS")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/status")
def test_an_empty_min_tree_costs_no_memory() -> None:
    before = _rss_mib()
    buf = PrioritizedReplayBuffer(2**26, alpha=0.6, beta=0.4, weight_norm=False)
    # The trees are 2 GiB of float64 between them; untouched, they cost (almost) nothing.
    assert _rss_mib() - before < 256
    assert buf.weight.min() == math.inf
    buf.add(step())
    assert buf.weight.min() == 1.0 and buf.sample(2)[0].weight.tolist() == [1.0, 1.0]


@settings(max_examples=80, deadline=None, derandomize=True)
@given(
    size=st.integers(1, 70),
    writes=st.lists(
        st.tuples(st.integers(0, 69), st.sampled_from([0.0, 5e-324, 1e-300, 0.5, 1.0, 3.0, 1e300])),
        max_size=50,
    ),
    ranges=st.lists(st.tuples(st.integers(0, 70), st.integers(0, 70)), max_size=6),
)
def test_min_tree_with_zero_for_empty_matches_a_model(
    size: int, writes: list[tuple[int, float]], ranges: list[tuple[int, int]]
) -> None:
    tree, model = SegmentTree(size), np.zeros(size)
    for i, v in writes:
        if i < size:
            tree[i] = v
            model[i] = v

    def model_min(lo: int, hi: int) -> float:
        pos = model[lo:hi][model[lo:hi] > 0]
        return float(pos.min()) if pos.size else math.inf

    assert tree.min() == model_min(0, size)
    for a, b in ranges:
        lo, hi = min(a, b), max(a, b)
        if hi <= size:
            assert tree.min(lo, hi) == model_min(lo, hi)
    tree.clear()
    assert tree.min() == math.inf and not tree._min.any()


# -- values a file cannot hold --------------------------------------------------------------

UNSAVABLE = [
    (b"raw", "bytes"),
    (np.bytes_(b"raw"), "bytes"),
    (np.array([b"a", b"b"]), "bytes"),
    ("a\0b", "NUL"),
    ("\0", "NUL"),
    ("end\0", "NUL"),
    (np.array(["ok", "in\0side"]), "NUL"),
    (np.array(["x", b"y"], dtype=object), "bytes"),
    (np.array(["x", "y\0"], dtype=object), "NUL"),
    (np.datetime64("2020-01-01"), "dates and times"),
    (np.array(["2020-01-01"], dtype="datetime64[D]"), "dates and times"),
    (np.timedelta64(5, "s"), "dates and times"),
    (np.zeros(2, dtype=[("a", "i4")]), "structured"),
]


@pytest.mark.parametrize(("value", "why"), UNSAVABLE, ids=[repr(v)[:30] for v, _ in UNSAVABLE])
@pytest.mark.parametrize("where", ["obs", "info/x"])
@pytest.mark.parametrize("fast", [True, False])
def test_values_a_file_cannot_hold_are_refused_at_add(
    value: Any, why: str, where: str, fast: bool
) -> None:
    buf = ReplayBuffer(4)
    buf._writer.fast = fast
    buf.add(step(obs="text", info={"x": "text"}))  # object (text) columns, as str makes them
    before = buf.state_dict()
    changes = {"obs": value} if where == "obs" else {"obs": "text", "info": {"x": value}}
    payloads: list[Any] = [step(**changes)]
    if not (isinstance(value, str) and "\0" not in value.rstrip("\0")):
        # (A Batch makes a str a NumPy string, which drops trailing NULs: nothing to refuse.)
        payloads.append(Batch(step(**changes)))
    for payload in payloads:
        with pytest.raises(TypeError, match=f"key '{where}'.*{why}"):
            buf.add(payload)
    assert_unchanged(buf, before)


def test_plain_text_and_numbers_are_still_stored_and_saved(tmp_path: Path) -> None:
    buf = ReplayBuffer(4)
    for value in ("", "é", "a b", "long " * 20):
        buf.add(step(obs=value, info={"n": 1.5, "s": value}))
    path = tmp_path / "t.h5"
    buf.save_hdf5(str(path))
    loaded = ReplayBuffer.load_hdf5(str(path))
    assert loaded.obs.tolist() == ["", "é", "a b", "long " * 20]
    assert_states_equal(loaded.state_dict(), buf.state_dict())
