"""Frame stacks: sample_avail's incremental index and the rebuilt obs_next, against definitions."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from replaybuf import ReplayBuffer, VectorReplayBuffer
from replaybuf._lazy import kernels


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
    order = buf._lanes.stored_in_order()
    expected = kernels().stack_available(order, stack_num, *buf._nav_args())
    assert np.array_equal(buf.sample_indices(0), expected)
    # every available slot really has stack_num distinct frames
    for slot in expected:
        stack = buf._stack_slots(np.array([slot]))[0]
        assert len(set(stack.tolist())) == stack_num
    state = buf._rng.get_state()
    drawn = buf.sample_indices(25)
    buf._rng.set_state(state)
    reference = buf._rng.choice(expected, 25) if expected.size else np.zeros(0, dtype=np.int64)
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
