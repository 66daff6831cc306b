"""``extend(batch, buffer_id)``: many steps of one lane in one call, as that many adds.

Every test compares against the same steps added one at a time: the returns
and the whole state must be equal, and a refused call must change nothing.
"""

from __future__ import annotations

import os
import tempfile
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from _state import assert_states_equal
from replaybuf import (
    Batch,
    CachedReplayBuffer,
    MinSize,
    PrioritizedReplayBuffer,
    PrioritizedVectorReplayBuffer,
    ReplayBuffer,
    VectorReplayBuffer,
)

FACES = {
    "plain": lambda: ReplayBuffer(7, random_seed=3),
    "prio": lambda: PrioritizedReplayBuffer(7, alpha=0.6, beta=0.4),
    "vector": lambda: VectorReplayBuffer(12, 3),
    "prio_vector": lambda: PrioritizedVectorReplayBuffer(12, 3, alpha=0.6, beta=0.4),
    "stacked": lambda: ReplayBuffer(9, stack_num=3, ignore_obs_next=True, sample_avail=True),
    "cached": lambda: CachedReplayBuffer(ReplayBuffer(10), 2, 4),
}


def _steps(n: int, start: int, ends: list[bool], info: bool) -> dict[str, Any]:
    t = np.arange(start, start + n)
    data: dict[str, Any] = {
        "obs": np.stack([t, -t], axis=1).astype(np.float32),
        "act": t % 3,
        "rew": t * 0.5,
        "terminated": np.array(ends[:n], dtype=bool),
        "truncated": np.zeros(n, dtype=bool),
        "obs_next": np.stack([t + 1, -t - 1], axis=1).astype(np.float32),
    }
    if info:
        data["info"] = {"step": t.copy()}
    return data


def _row(data: dict[str, Any], r: int) -> dict[str, Any]:
    return {
        k: ({kk: vv[r : r + 1] for kk, vv in v.items()} if isinstance(v, dict) else v[r : r + 1])
        for k, v in data.items()
    }


def _one_by_one(buf: Any, data: dict[str, Any], lane: int) -> list[np.ndarray]:
    parts = [buf.add(_row(data, r), buffer_ids=[lane]) for r in range(len(data["rew"]))]
    return [np.concatenate([p[k] for p in parts]) for k in range(4)]


@settings(max_examples=60, deadline=None, derandomize=True)
@given(
    face=st.sampled_from(sorted(FACES)),
    calls=st.lists(
        st.tuples(st.integers(1, 12), st.integers(0, 2), st.lists(st.booleans(), min_size=12)),
        min_size=1,
        max_size=5,
    ),
    info=st.booleans(),
    as_batch=st.booleans(),
)
def test_extend_is_adding_the_steps_one_by_one(
    face: str, calls: list[tuple[int, int, list[bool]]], info: bool, as_batch: bool
) -> None:
    bulk, single = FACES[face](), FACES[face]()
    lanes = 2 if face == "cached" else bulk.buffer_num
    start = 0
    for n, lane, ends in calls:
        lane %= lanes
        data = _steps(n, start, ends, info)
        start += n
        got = bulk.extend(Batch(data) if as_batch else data, lane)
        want = _one_by_one(single, data, lane)
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a, b)
        assert_states_equal(bulk.state_dict(), single.state_dict())


def test_more_steps_than_the_lane_holds_keep_the_newest() -> None:
    bulk, single = VectorReplayBuffer(8, 2), VectorReplayBuffer(8, 2)
    ends = [i % 3 == 2 for i in range(11)]
    data = _steps(11, 0, ends, info=True)
    got = bulk.extend(data, buffer_id=1)
    want = _one_by_one(single, data, 1)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)
    assert_states_equal(bulk.state_dict(), single.state_dict())
    assert bulk.obs[4:8, 0].tolist() == [8, 9, 10, 7]  # the lane's ring holds steps 7..10


@pytest.mark.parametrize(
    ("change", "error"),
    [
        ({"act": np.array([0, 1, 2.5, 0])}, TypeError),  # a float action in an int column
        ({"terminated": np.zeros(3, bool)}, ValueError),  # too few flags
        ({"obs": np.zeros((4, 3), np.float32)}, ValueError),  # another shape
        ({"rew": np.array([1.0, 2.0, np.nan, 1e400])}, None),  # accepted: representable
    ],
)
def test_a_refused_extend_changes_nothing(change: dict[str, Any], error: Any) -> None:
    buf = ReplayBuffer(10)
    buf.extend(_steps(3, 0, [False, True, False], info=False))
    before = buf.state_dict()
    data = {**_steps(4, 3, [False] * 4, info=False), **change}
    if error is None:
        with np.errstate(over="ignore"):
            buf.extend(data)
        assert len(buf) == 7
        return
    with pytest.raises(error):
        buf.extend(data)
    assert_states_equal(buf.state_dict(), before)


def test_bad_buffer_ids_and_empty_extends() -> None:
    vec = VectorReplayBuffer(6, 2)
    data = _steps(2, 0, [False, False], info=False)
    with pytest.raises(IndexError, match="out of range"):
        vec.extend(data, buffer_id=2)
    with pytest.raises(TypeError, match="buffer_id must be an int"):
        vec.extend(data, buffer_id=1.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="leading dimension"):
        vec.extend({**data, "rew": 1.0}, buffer_id=0)
    idx, ep_rew, ep_len, ep_start = vec.extend(_steps(0, 0, [], info=False), buffer_id=1)
    assert idx.size == ep_rew.size == ep_len.size == ep_start.size == 0 and len(vec) == 0


def test_extend_counts_rows_for_the_rate_limiter() -> None:
    buf = ReplayBuffer(10, rate_limiter=MinSize(5))
    buf.extend(_steps(4, 0, [False] * 4, info=False))
    assert not buf.rate_limiter.can_sample()  # type: ignore[union-attr]
    buf.extend(_steps(2, 4, [False, True], info=False))
    assert buf.rate_limiter.inserts == 6  # type: ignore[union-attr]
    assert buf.rate_limiter.can_sample()  # type: ignore[union-attr]


def test_memory_mapped_extend_survives_close_and_open() -> None:
    folder = os.path.join(tempfile.mkdtemp(), "buf")
    disk = PrioritizedVectorReplayBuffer(20, 2, alpha=0.6, beta=0.4, storage="memmap", path=folder)
    ram = PrioritizedVectorReplayBuffer(20, 2, alpha=0.6, beta=0.4)
    try:
        for lane, n in ((0, 7), (1, 13), (0, 6)):
            data = _steps(n, 100 * lane, [i % 4 == 3 for i in range(n)], info=True)
            for buf in (disk, ram):
                buf.extend(data, lane)
        disk.close()
        again = PrioritizedVectorReplayBuffer.open(folder)
        assert_states_equal(again.state_dict(), ram.state_dict())
        again.close()
    finally:
        disk.close()  # again: closing twice is fine
