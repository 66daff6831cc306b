"""The add fast path accepts nothing the general plan refuses and writes exactly the same state.

Two buffers get the same random sequence of adds, valid and not: one with
the fast path (the default), one with it switched off, so every add takes
the general plan. After every add, both raised the same error (type and
message) or none, and their whole states are equal.
"""

from __future__ import annotations

import collections
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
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
from replaybuf.buffer import writing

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
        data["act"] = draw(st.integers(0, 5))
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
        result = buf.add(Batch(data) if isinstance(data, dict) else data, buffer_ids=ids)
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
def _counting_fast_paths() -> Iterator[None]:
    """Count how often each fast path took an add (True) or passed it on (False)."""
    saved = {
        name: getattr(writing.LaneWriter, name) for name in ("_add_one_fast", "_add_rows_fast")
    }

    def counted(name: str) -> Any:
        def run(self: Any, *args: Any) -> Any:
            result = saved[name](self, *args)
            if self.fast:
                _taken[(name, result is not None)] += 1
            return result

        return run

    for name in saved:
        setattr(writing.LaneWriter, name, counted(name))
    try:
        yield
    finally:
        for name, fn in saved.items():
            setattr(writing.LaneWriter, name, fn)


def test_fast_path_matches_the_general_plan() -> None:
    _taken.clear()
    with _counting_fast_paths():
        _compare_paths()
    # The comparison means something only if both paths were really taken.
    for name in ("_add_one_fast", "_add_rows_fast"):
        assert _taken[(name, True)] > 20 and _taken[(name, False)] > 20, _taken


@settings(max_examples=150, deadline=None, derandomize=True)
@given(face=st.sampled_from(sorted(FACES)), data=st.data())
def _compare_paths(face: str, data: Any) -> None:
    fast, general = FACES[face](), FACES[face]()
    general._writer.fast = False
    vector = "vector" in face
    for _ in range(data.draw(st.integers(1, 12))):
        if vector:
            ids = data.draw(st.sampled_from([None, [0, 1, 2], [2, 0], [1], [0, 0], [3]]))
            n = 3 if ids is None else len(ids)
            payload = _rows(data.draw, n, _USUAL_ROWS)
            if ids is not None:
                ids = np.array(ids, dtype=np.int64) if data.draw(st.booleans()) else ids
        else:
            ids = data.draw(st.sampled_from([None, None, None, [0]]))
            payload = _single(data.draw, _USUAL_ONE)
            if ids is not None:
                payload = {
                    k: (Batch.stack([v]) if isinstance(v, dict | Batch) else np.asarray([v]))
                    for k, v in payload.items()
                }
        if "no_next" in face and "obs" in payload and data.draw(st.booleans()):
            payload = {**payload, "obs_next": payload["obs"]}  # dropped by both paths
        try:
            batch_a, batch_b = Batch(payload), Batch(payload)
        except (TypeError, ValueError):
            continue  # not even a Batch
        a = _outcome(fast, batch_a, ids)
        b = _outcome(general, batch_b, ids)
        assert a == b, (payload, ids)
        assert_states_equal(fast.state_dict(), general.state_dict())


def test_numpy_scalar_flags_and_rewards_take_the_fast_path() -> None:
    """What ``env.step`` gives (np.bool_, np.float64/np.float32) is one-transition fast."""
    _taken.clear()
    with _counting_fast_paths():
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
    assert _taken[("_add_one_fast", True)] == 15  # all but each buffer's first add
