"""The compiled add path accepts nothing the planning path refuses and writes the same state.

Two buffers get the same random sequence of adds, valid and not, as Batches
or plain dicts: one with the compiled path, compiling every layout at its
first add (``COMPILE_AFTER = 1``), one with it switched off, so every add
takes the planning path. After every add, both raised the same error (type
and message) or none, and their whole states are equal.
"""

from __future__ import annotations

import collections
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from _state import assert_states_equal
from replaybuf import (
    Batch,
    PrioritizedReplayBuffer,
    PrioritizedVectorReplayBuffer,
    ReplayBuffer,
    VectorReplayBuffer,
)
from replaybuf.buffer import layouts
from replaybuf.core import commit

FACES = {
    "plain": lambda: ReplayBuffer(5, random_seed=1),
    "prio": lambda: PrioritizedReplayBuffer(5, alpha=0.5, beta=0.5),
    "vector": lambda: VectorReplayBuffer(9, 3),
    "prio_vector": lambda: PrioritizedVectorReplayBuffer(9, 3, alpha=0.5, beta=0.5),
    # obs_next is dropped rather than stored: the fast paths drop it too.
    "plain_no_next": lambda: ReplayBuffer(5, ignore_obs_next=True, stack_num=2),
    "vector_no_next": lambda: VectorReplayBuffer(9, 3, ignore_obs_next=True),
}

# One transition's value of each key, in the forms users pass (some refused).
_SCALAR_FLAGS = [
    False,
    True,
    np.array(False),
    np.array(True),
    np.bool_(True),
    0,
    np.int64(1),
    "yes",
    1.5,
]
_SCALAR_REWARDS = [
    1.0,
    -2.5,
    np.array(0.5),
    np.float32(2.0),
    np.float64(-1.5),
    3,
    True,
    np.array([1.0, 2.0]),
    "r",
]
# Numbers at the edges of float32/float16 columns: overflow (refused), underflow and
# rounding (accepted), NaN and infinities (stored as given).
_EDGE_FLOATS = [1e300, -3.5e38, 3.4e38, 1e-50, 1e-40, float("nan"), float("inf"), 7e4, 65519.0]
_SCALAR_ACTS = [0, 7, np.array(3), np.int8(2), 2**40, 1.5, np.array([1, 2]), None]
_OBS = [
    np.zeros(2, np.float32),
    np.ones(2, np.float64),
    np.arange(2, dtype=np.int64),
    np.zeros(3, np.float32),
    np.zeros((2, 1), np.float32),
    [1.0, 2.0],
    5,
    np.zeros(2, np.float16),
    np.array([1e300, 0.0]),
    np.array([1e-50, -3.5e38]),
    np.array([np.nan, -np.inf]),
    np.array([7e4, 1.0]),
]
_INFOS = [
    {},
    {"t": 1},
    {"t": 2.5},
    {"u": 1},
    Batch(),
    {"t": np.array([1, 2])},
    None,
    {"t": np.float32(1.0)},
    {"t": np.float16(1.0)},
    {"t": 1e300},
    {"t": 7e4},
    {"t": 70000},
    {"t": "text"},
    {"t": "a\0b"},
    {"t": b"bytes"},
]


def _single(draw: Any, usual: dict[str, Any]) -> dict[str, Any]:
    """Mostly the ``usual`` layout with new values, sometimes anything."""
    if draw(st.integers(0, 3)):
        data = dict(usual)
        # Outside a narrow column's range sometimes: the compiled commit refuses those.
        data["act"] = draw(st.integers(0, 5) | st.integers(-300, 300))
        data["rew"] = draw(st.floats(-3, 3) | st.sampled_from(_EDGE_FLOATS))
        if draw(st.integers(0, 4)) == 0:
            data["obs"] = np.full(2, draw(st.sampled_from(_EDGE_FLOATS)))
        data["terminated"] = draw(st.booleans())
        return data
    data = {
        "obs": draw(st.sampled_from(_OBS)),
        "act": draw(st.sampled_from(_SCALAR_ACTS)),
        "rew": draw(st.sampled_from(_SCALAR_REWARDS + _EDGE_FLOATS)),
        "terminated": draw(st.sampled_from(_SCALAR_FLAGS)),
        "truncated": draw(st.sampled_from(_SCALAR_FLAGS[:4])),
    }
    if draw(st.booleans()):
        data["obs_next"] = draw(st.sampled_from(_OBS))
    info = draw(st.sampled_from(_INFOS))
    if info is not None:
        data["info"] = info
    if draw(st.integers(0, 9)) == 0:
        del data[draw(st.sampled_from(sorted(data)))]
    if draw(st.integers(0, 9)) == 0:
        data["done"] = True  # ignored: done is computed
    return data


def _rows(draw: Any, n: int, usual: dict[str, Any]) -> dict[str, Any]:
    """Mostly the ``usual`` layout with new values, sometimes anything."""
    if draw(st.integers(0, 3)):
        return {k: (v[:n] if isinstance(v, np.ndarray) else v) for k, v in usual.items()} | {
            "rew": np.full(n, draw(st.floats(-3, 3) | st.sampled_from(_EDGE_FLOATS))),
            "terminated": np.array([draw(st.booleans()) for _ in range(n)]),
        }
    rows = n if draw(st.integers(0, 5)) else n + 1  # sometimes the wrong row count
    kinds = draw(st.sampled_from(["bool", "int", "list", "float"]))
    flags: Any = {
        "bool": np.zeros(rows, bool),
        "int": np.zeros(rows, np.int64),
        "list": [False] * rows,
        "float": np.zeros(rows),
    }[kinds]
    term = flags.copy() if hasattr(flags, "copy") else list(flags)
    if draw(st.booleans()) and kinds == "bool":
        term[0] = True
    rew_dtype = draw(st.sampled_from([np.float64, np.float32, np.int64]))
    obs_dtype = draw(st.sampled_from([np.float32, np.float64, np.int16, np.float16]))
    scale = draw(st.sampled_from([1, 1, 1, *_EDGE_FLOATS]))
    with np.errstate(all="ignore"):
        obs = np.ones((rows, 2), obs_dtype) * draw(st.integers(-3, 3))
        if obs.dtype.kind == "f":
            obs = obs * np.array(scale, obs_dtype)
        rew = np.ones(rows, rew_dtype) * (
            draw(st.sampled_from([1, *_EDGE_FLOATS])) if rew_dtype != np.int64 else 1
        )
    data: dict[str, Any] = {
        "obs": obs,
        "act": np.arange(rows, dtype=draw(st.sampled_from([np.int64, np.int32, np.float64]))),
        "rew": rew.astype(rew_dtype) if rew_dtype == np.int64 else rew,
        "terminated": term,
        "truncated": np.zeros(rows, bool),
        "info": draw(
            st.sampled_from(
                [{}, {"t": np.arange(rows)}, np.array([{}] * rows, dtype=object), {"t": 1}]
            )
        ),
    }
    if draw(st.integers(0, 9)) == 0:
        del data[draw(st.sampled_from(sorted(data)))]
    return data


def _outcome(buf: Any, data: dict[str, Any], ids: Any) -> Any:
    try:
        result = buf.add(data, buffer_ids=ids)
    except Exception as exc:  # the comparison is the point
        return type(exc), str(exc)
    return [repr(np.asarray(part).tolist()) for part in result]  # repr: NaN equals NaN


_USUAL_ONE = {
    "obs": np.zeros(2, np.float32),
    "act": 0,
    "rew": 0.0,
    "terminated": False,
    "truncated": False,
    "obs_next": np.ones(2, np.float32),
    "info": {"t": 1},
}
# Narrow columns (int32 actions, float32 rewards), which later Python ints and floats
# may not fit.
_USUAL_NARROW = {
    "obs": np.zeros(2, np.float32),
    "act": np.int32(0),
    "rew": np.float32(0.0),
    "terminated": False,
    "truncated": False,
    "info": {"t": np.int16(1)},
}
_USUAL_ROWS = {
    "obs": np.zeros((3, 2), np.float32),
    "act": np.arange(3),
    "rew": np.zeros(3),
    "terminated": np.zeros(3, bool),
    "truncated": np.zeros(3, bool),
    "info": {"t": np.arange(3)},
}
_taken: collections.Counter[tuple[str, bool]] = collections.Counter()


@contextmanager
def _compiled_at_once() -> Iterator[None]:
    """Compile every layout at its first add, and count how often each compiled entry
    took an add (True) or passed it on (False)."""
    saved = commit.entry
    after = layouts.COMPILE_AFTER

    class Counted:
        """An entry, counting its real calls (not the dry runs that compile it)."""

        def __init__(self, name: str, dispatcher: Any) -> None:
            self.name, self.dispatcher = name, dispatcher

        def __getattr__(self, attr: str) -> Any:
            return getattr(self.dispatcher, attr)

        def __call__(self, *args: Any) -> Any:
            dry = args[0][commit.kernels().D_VAL] == 0
            try:
                result = self.dispatcher(*args)
            except TypeError:
                _taken[(self.name, False)] += 1
                raise
            if not dry:
                ok = args[1][0, 0] >= 0 if self.name == "add_one" else result == 0
                _taken[(self.name, bool(ok))] += 1
            return result

    def counted(one: bool, kinds: tuple[str, ...]) -> Any:
        return Counted("add_one" if one else "add_rows", saved(one, kinds))

    commit.entry = counted  # type: ignore[assignment]
    layouts.COMPILE_AFTER = 1
    try:
        yield
    finally:
        layouts.COMPILE_AFTER = after
        commit.entry = saved  # type: ignore[assignment]


def test_compiled_path_matches_the_planning_path() -> None:
    _taken.clear()
    with _compiled_at_once():
        _compare_paths()
    # The comparison means something only if both paths were really taken.
    assert _taken[("add_one", True)] > 20 and _taken[("add_rows", True)] > 20, _taken
    assert _taken[("add_rows", False)] > 5, _taken


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("act", 2**31),  # int32 column
        ("act", -(2**31) - 1),
        ("rew", 1e300),  # float32 column: overflows
        ("rew", -3.5e38),
        ("obs_f32", 1e39),
        ("small", 2**31),  # int32 column, nested
    ],
)
def test_the_compiled_commit_refuses_what_the_planning_path_refuses(key: str, value: Any) -> None:
    """Values of the compiled types that do not fit a narrower column: refused as by the
    planning path (same error), nothing written; fitting neighbours are compiled adds."""

    def row(**changes: Any) -> dict[str, Any]:
        base = {
            "obs": np.zeros(2, np.float32),
            "act": np.int32(1),
            "rew": np.float32(0.5),
            "terminated": False,
            "truncated": False,
            "info": {"obs_f32": np.float32(1), "small": np.int32(4)},
        }
        data = {**base, **changes}
        if key in ("obs_f32", "small"):
            data["info"] = {**base["info"], key: changes.get("value", base["info"][key])}
        return data  # fmt: skip

    _taken.clear()
    with _compiled_at_once():
        fast, general = ReplayBuffer(6), ReplayBuffer(6)
        general._writer.fast = False
        usual: dict[str, Any] = (
            {"act": 2, "rew": 0.25}
            if key in ("act", "rew")
            else {"value": {"obs_f32": 7.5}.get(key, 7)}
        )
        for buf in (fast, general):
            buf.add(row())  # the columns' dtypes come from this first add
            buf.add(row(**usual))  # planned, then compiled for Python scalars
            buf.add(row(**usual))
        assert _taken[("add_one", True)] == 1, _taken
        bad = row(**{**usual, **({key: value} if key in ("act", "rew") else {"value": value})})
        errors = []
        for buf in (fast, general):
            before = buf.state_dict()
            with pytest.raises((TypeError, ValueError)) as info:
                buf.add(bad)
            errors.append((info.type, str(info.value)))
            assert_states_equal(buf.state_dict(), before)
        assert errors[0] == errors[1]
        assert _taken[("add_one", False)] == 1, _taken  # the kernel refused, then the plan


@settings(max_examples=150, deadline=None, derandomize=True)
@given(face=st.sampled_from(sorted(FACES)), data=st.data())
def _compare_paths(face: str, data: Any) -> None:
    fast, general = FACES[face](), FACES[face]()
    general._writer.fast = False
    vector = "vector" in face
    usual = data.draw(st.sampled_from([_USUAL_ONE, _USUAL_NARROW]))
    for _ in range(data.draw(st.integers(1, 16))):
        if vector:
            ids = data.draw(st.sampled_from([None, [0, 1, 2], [2, 0], [1], [0, 0], [3]]))
            n = 3 if ids is None else len(ids)
            payload = _rows(data.draw, n, _USUAL_ROWS)
            if ids is not None:
                ids = np.array(ids, dtype=np.int64) if data.draw(st.booleans()) else ids
        else:
            ids = data.draw(st.sampled_from([None, None, None, [0]]))
            payload = _single(data.draw, usual)
            if ids is not None:
                payload = {
                    k: (Batch.stack([v]) if isinstance(v, dict | Batch) else np.asarray([v]))
                    for k, v in payload.items()
                }
        if "no_next" in face and "obs" in payload and data.draw(st.booleans()):
            payload = {**payload, "obs_next": payload["obs"]}  # dropped by both paths
        if data.draw(st.booleans()):
            try:
                batch_a, batch_b = Batch(payload), Batch(payload)
            except (TypeError, ValueError):
                continue  # not even a Batch
        else:
            batch_a, batch_b = dict(payload), dict(payload)
        a = _outcome(fast, batch_a, ids)
        b = _outcome(general, batch_b, ids)
        assert a == b, (payload, ids)
        assert_states_equal(fast.state_dict(), general.state_dict())


def test_numpy_scalar_flags_and_rewards_take_the_compiled_path() -> None:
    """What ``env.step`` gives (np.bool_, np.float64/np.float32) takes the compiled path."""
    _taken.clear()
    with _compiled_at_once():
        for rew in (np.float64(0.25), np.float32(-2.0), np.float64(1e300)):
            fast, general = ReplayBuffer(4), ReplayBuffer(4)
            general._writer.fast = False
            for t in range(6):
                row = {"obs": np.full(2, t, np.float32), "act": 1, "rew": rew,
                       "terminated": np.bool_(t == 2), "truncated": np.bool_(False)}  # fmt: skip
                out_a, out_b = fast.add(row), general.add(row)
                for a, b in zip(out_a, out_b, strict=True):
                    np.testing.assert_array_equal(a, b)
            for key in ("obs", "rew", "terminated", "done"):
                np.testing.assert_array_equal(getattr(fast, key), getattr(general, key))
    assert _taken[("add_one", True)] == 15  # all but each buffer's first add


def test_spec_style_input_takes_the_compiled_path_as_dict_and_batch() -> None:
    """``info`` as the spec writes it (``{}``, rows of ``{}``) does not leave the compiled path,
    and a dict is stored exactly as the Batch made of it."""
    _taken.clear()
    with _compiled_at_once():
        one = [ReplayBuffer(8), ReplayBuffer(8)]
        rows = [VectorReplayBuffer(12, 3), VectorReplayBuffer(12, 3)]
        for t in range(5):
            step = {"obs": np.full(2, t, np.float32), "act": t, "rew": 1.0,
                    "terminated": t == 3, "truncated": False, "info": {}}  # fmt: skip
            one[0].add(step)
            one[1].add(Batch(step))
            vec = {"obs": np.full((3, 2), t, np.float32), "act": np.arange(3), "rew": np.ones(3),
                   "terminated": np.array([t == 3] * 3), "truncated": np.zeros(3, bool),
                   "info": np.array([{}] * 3, dtype=object)}  # fmt: skip
            rows[0].add(vec, buffer_ids=[0, 1, 2])
            rows[1].add(Batch(vec), buffer_ids=np.arange(3))
        for a, b in (one, rows):
            assert_states_equal(a.state_dict(), b.state_dict())
            assert isinstance(a.info, Batch) and not a.info.keys()
    assert _taken[("add_one", True)] == 8 and _taken[("add_rows", True)] == 8, _taken
