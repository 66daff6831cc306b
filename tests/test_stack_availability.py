"""Frame stacks: sample_avail's incremental index and the rebuilt obs_next, against definitions."""

from __future__ import annotations

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from replaybuf import ReplayBuffer, VectorReplayBuffer
from replaybuf.core.backing import RamBacking
from replaybuf.core.generators import Streams


def _stack_by_prev(buf: ReplayBuffer, slot: int, stack_num: int) -> list[int]:
    """The stack at ``slot`` by the definition: ``stack_num - 1`` steps of ``prev``."""
    stack = [slot]
    for _ in range(stack_num - 1):
        stack.insert(0, int(buf.prev(stack[0])))
    return stack


@settings(max_examples=150, deadline=None)
@given(
    lanes=st.integers(1, 3),
    cap=st.integers(1, 8),
    stack_num=st.integers(2, 5),
    steps=st.lists(
        st.tuples(
            st.permutations(range(3)),
            st.integers(1, 3),
            st.lists(st.booleans(), min_size=3, max_size=3),
        ),
        max_size=40,
    ),
)
def test_available_matches_definition(
    lanes: int, cap: int, stack_num: int, steps: list[tuple[list[int], int, list[bool]]]
) -> None:
    assume(stack_num <= cap)  # a stack longer than a lane is refused
    if lanes == 1:
        buf: ReplayBuffer = ReplayBuffer(cap, stack_num=stack_num, sample_avail=True)
    else:
        buf = VectorReplayBuffer(lanes * cap, lanes, stack_num=stack_num, sample_avail=True)
    for t, (perm, count, ends) in enumerate(steps):
        ids = [i for i in perm if i < lanes][: max(1, min(count, lanes))]
        k = len(ids)
        rows = dict(
            obs=np.full((k, 1), t),
            act=np.zeros(k, dtype=np.int64),
            rew=np.ones(k),
            terminated=np.array(ends[:k]),
            truncated=np.zeros(k, dtype=bool),
        )
        if lanes == 1:
            buf.add({key: value[0] for key, value in rows.items()})
        else:
            buf.add(rows, buffer_ids=ids)
    # available: the stack_num - 1 predecessors (by prev) are distinct slots
    expected = np.array(
        [
            slot
            for slot in buf.stored_indices()
            if len(set(_stack_by_prev(buf, int(slot), stack_num))) == stack_num
        ],
        dtype=np.int64,
    )
    assert np.array_equal(buf.sample_indices(0), expected)
    # nothing was drawn yet: the buffer's generator is a fresh RandomState(seed)
    drawn = buf.sample_indices(25)
    rng = np.random.RandomState(42)
    reference = rng.choice(expected, 25) if expected.size else np.zeros(0, dtype=np.int64)
    assert np.array_equal(drawn, reference)
    assert sorted(buf.sample_indices(None).tolist()) == sorted(expected.tolist())


@settings(max_examples=100, deadline=None)
@given(
    lanes=st.integers(1, 3),
    cap=st.integers(1, 8),
    stack_num=st.integers(2, 4),
    ends=st.lists(st.booleans(), max_size=40),
)
def test_obs_next_stack_is_the_stack_at_next(
    lanes: int, cap: int, stack_num: int, ends: list[bool]
) -> None:
    assume(stack_num <= cap)  # a stack longer than a lane is refused
    buf = VectorReplayBuffer(lanes * cap, lanes, stack_num=stack_num, ignore_obs_next=True)
    for t, end in enumerate(ends):
        lane = t % lanes
        buf.add(
            dict(
                obs=np.array([[t, -t]]),
                act=np.zeros(1, dtype=np.int64),
                rew=np.ones(1),
                terminated=np.array([end]),
                truncated=np.zeros(1, dtype=bool),
            ),
            buffer_ids=[lane],
        )
    slots = buf.sample_indices(0)
    if slots.size == 0:
        return
    batch = buf[slots]
    expected = buf.get(buf.next(slots), "obs")
    assert batch.obs_next.shape == (slots.size, stack_num, 2)
    assert np.array_equal(batch.obs_next, expected)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**32 - 1),
    fills=st.lists(st.integers(0, 2**33), min_size=1, max_size=6),
    sizes=st.lists(st.integers(0, 300), min_size=1, max_size=6),
)
def test_compiled_streams_equal_numpy_random_state(
    seed: int, fills: list[int], sizes: list[int]
) -> None:
    streams = Streams(seed, 2, RamBacking())
    reference = [np.random.RandomState(seed), np.random.RandomState(seed)]
    for n, size in zip(fills, sizes, strict=False):
        if n >= 1:
            drawn = streams.integers(n, size, stream=1)
            assert np.array_equal(drawn, reference[1].randint(0, n, size))
        assert np.array_equal(streams.uniform(size, stream=0), reference[0].random_sample(size))
    lengths = np.array([fills[0] % 50 + 1, 7, 0, 30])
    offset = np.array([0, 100, 200, 300])
    lanes = Streams(seed, 5, RamBacking())
    main, per_lane = np.random.RandomState(seed), [np.random.RandomState(seed) for _ in range(4)]
    for size in sizes:
        picked = main.choice(4, size, p=lengths / lengths.sum())
        counts = np.bincount(picked, minlength=4)
        expected = [
            per_lane[j].randint(0, lengths[j], counts[j]) + offset[j] for j in range(4) if counts[j]
        ]
        got = lanes.lanes_then_slots(lengths, offset, size)
        assert np.array_equal(got, np.concatenate(expected) if expected else np.zeros(0))


def test_a_frame_stacked_buffer_stores_each_frame_once() -> None:
    size, frame = 500, (84, 84)
    buf = ReplayBuffer(size, stack_num=4, ignore_obs_next=True)
    rng = np.random.default_rng(0)
    for t in range(size):
        buf.add(
            dict(
                obs=rng.integers(0, 255, frame, dtype=np.uint8),
                act=0,
                rew=1.0,
                terminated=t % 50 == 49,
                truncated=False,
            )
        )
    scalars = 8 + 8 + 3  # act (int64), rew (float64), terminated/truncated/done (bool)
    per_transition = buf.nbytes / size
    assert per_transition <= 1.1 * (84 * 84 + scalars)
    batch, _ = buf.sample(32)
    assert batch.obs.shape == (32, 4, 84, 84) and batch.obs.dtype == np.uint8
