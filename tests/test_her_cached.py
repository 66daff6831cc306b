"""HERReplayBuffer / HERVectorReplayBuffer relabelling and CachedReplayBuffer commits."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from replaybuf import (
    Batch,
    CachedReplayBuffer,
    HERReplayBuffer,
    HERVectorReplayBuffer,
    ReplayBuffer,
    ReplayBufferManager,
)

GOAL = 1000


def reward_fn(achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
    return (achieved == desired).all(axis=-1).astype(np.float64)


def goal_obs(t: int, episode: int) -> dict[str, np.ndarray]:
    # achieved goals are unique per (episode, step), so a goal tells where it came from
    return {
        "observation": np.array([t]),
        "achieved_goal": np.array([episode * 100 + t]),
        "desired_goal": np.array([GOAL]),
    }


def fill_her(buf: HERReplayBuffer, lengths: list[int], lanes: int = 1) -> None:
    for lane in range(lanes):
        for ep, length in enumerate(lengths):
            episode = lane * 10 + ep
            for t in range(length):
                b = Batch(
                    obs=goal_obs(t, episode),
                    act=0,
                    rew=0.0,
                    terminated=t == length - 1,
                    truncated=False,
                    obs_next=goal_obs(t + 1, episode),
                )
                if lanes == 1:
                    buf.add(b)
                else:
                    buf.add(Batch.stack([b]), buffer_ids=[lane])


def check_relabelled(buf: HERReplayBuffer, batch: Batch, indices: np.ndarray) -> int:
    relabelled = 0
    for row, slot in enumerate(indices):
        goal = int(batch.obs.desired_goal[row, 0])
        assert int(batch.obs_next.desired_goal[row, 0]) == goal
        stored_episode, stored_t = divmod(int(buf.obs.achieved_goal[slot, 0]), 100)
        if goal == GOAL:
            assert batch.rew[row] == 0.0
            continue
        relabelled += 1
        episode, t = divmod(goal, 100)
        # achieved later (after this step) in the same episode; without stored
        # obs_next the step after an episode's last one is that last obs itself
        assert episode == stored_episode
        if not buf.options["ignore_obs_next"] or not batch.done[row]:
            assert t >= stored_t + 1
        else:
            assert t == stored_t
        achieved = int(batch.obs_next.achieved_goal[row, 0])
        assert batch.rew[row] == float(achieved == goal)
    return relabelled


@pytest.mark.parametrize("ignore_obs_next", [False, True])
def test_her_relabels_samples_not_storage(ignore_obs_next: bool) -> None:
    buf = HERReplayBuffer(100, reward_fn, horizon=20, future_k=4.0, ignore_obs_next=ignore_obs_next)
    fill_her(buf, [5, 8, 3, 6])
    before = buf.obs.desired_goal.copy(), buf.rew.copy()
    total = relabelled = 0
    for _ in range(50):
        batch, indices = buf.sample(16)
        relabelled += check_relabelled(buf, batch, indices)
        total += len(indices)
    assert np.array_equal(buf.obs.desired_goal, before[0])
    assert np.array_equal(buf.rew, before[1])
    assert (buf[np.arange(len(buf))].obs.desired_goal == GOAL).all()
    # about 1 - 1/future_k = 75% of the sampled episodes get a new goal
    assert 0.5 < relabelled / total < 0.95


def test_her_vector_lanes_and_isinstance() -> None:
    buf = HERVectorReplayBuffer(60, 3, reward_fn, horizon=10, future_k=8.0)
    assert isinstance(buf, ReplayBufferManager)
    fill_her(buf, [4, 6], lanes=3)
    for _ in range(20):
        batch, indices = buf.sample(12)
        check_relabelled(buf, batch, indices)


def test_her_requires_goal_observations() -> None:
    buf = HERReplayBuffer(10, reward_fn, horizon=5)
    with pytest.raises(ValueError, match="achieved_goal"):
        buf.add(Batch(obs={"observation": [1]}, act=0, rew=0.0, terminated=False, truncated=False))
    assert len(buf) == 0
    with pytest.raises(ValueError, match="stack_num"):
        HERReplayBuffer(10, reward_fn, horizon=5, stack_num=2)
    with pytest.raises(ValueError, match="future_k"):
        HERReplayBuffer(10, reward_fn, horizon=5, future_k=0.5)
    with pytest.raises(TypeError, match="compute_reward_fn"):
        HERReplayBuffer(10, "not callable", horizon=5)  # type: ignore[arg-type]


def test_her_hdf5_needs_reward_fn_back(tmp_path: object) -> None:
    import pathlib

    path = pathlib.Path(str(tmp_path)) / "her.h5"
    buf = HERReplayBuffer(50, reward_fn, horizon=10)
    fill_her(buf, [5, 5])
    buf.save_hdf5(str(path))
    loaded = HERReplayBuffer.load_hdf5(str(path), compute_reward_fn=reward_fn)
    assert (loaded.horizon, loaded.future_k) == (10, 8.0)
    assert np.array_equal(loaded.obs.achieved_goal, buf.obs.achieved_goal)
    batch, indices = loaded.sample(8)
    check_relabelled(loaded, batch, indices)
    bare = HERReplayBuffer.load_hdf5(str(path))
    with pytest.raises(RuntimeError, match="compute_reward_fn"):
        bare.sample(4)


def step(i: int, done: bool) -> Batch:
    return Batch(
        obs=np.array([[i]]),
        act=np.array([0]),
        rew=np.array([1.0]),
        terminated=np.array([done]),
        truncated=np.array([False]),
        obs_next=np.array([[i + 1]]),
    )


def test_cached_commits_whole_episodes() -> None:
    buf = CachedReplayBuffer(ReplayBuffer(6), cached_buffer_num=2, max_episode_length=4)
    assert str(buf.subbuffer_edges) == "[ 0  6 10 14]"
    idx, rew, length, start = buf.add(Batch.cat([step(0, False), step(100, False)]))
    assert idx.tolist() == [6, 10] and rew.tolist() == [0.0, 0.0]
    idx, rew, length, start = buf.add(step(1, True), buffer_ids=[0])
    # committed to the main lane: slots 0..1
    assert idx.tolist() == [1] and start.tolist() == [0]
    assert rew.tolist() == [2.0] and length.tolist() == [2]
    assert len(buf.main_buffer) == 2 and len(buf.cached_buffers[0]) == 0
    assert buf.obs[:2, 0].tolist() == [0, 1]
    assert buf.done[:2].tolist() == [False, True]
    assert buf.unfinished_index().tolist() == [10]
    # the other cache continues
    buf.add(step(101, False), buffer_ids=[1])
    idx, rew, length, start = buf.add(step(102, True), buffer_ids=[1])
    assert idx.tolist() == [4] and start.tolist() == [2] and length.tolist() == [3]
    assert buf.obs[2:5, 0].tolist() == [100, 101, 102]
    assert buf.prev(np.array([2, 3, 4])).tolist() == [2, 2, 3]
    assert buf.next(np.array([0, 1, 2])).tolist() == [1, 1, 3]
    with pytest.raises(IndexError, match="out of range"):
        buf.add(step(0, False), buffer_ids=[2])
    with pytest.raises(TypeError):
        CachedReplayBuffer(buf, 1, 3)  # type: ignore[arg-type]


@settings(max_examples=40, deadline=None)
@given(
    main_size=st.integers(1, 8),
    episodes=st.lists(st.tuples(st.integers(0, 1), st.integers(1, 5)), min_size=1, max_size=8),
)
def test_cached_main_lane_matches_model(main_size: int, episodes: list[tuple[int, int]]) -> None:
    buf = CachedReplayBuffer(ReplayBuffer(main_size), cached_buffer_num=2, max_episode_length=5)
    committed: list[int] = []
    counter = 0
    for cache, length in episodes:
        for t in range(length):
            counter += 1
            buf.add(step(counter, t == length - 1), buffer_ids=[cache])
        committed.extend(range(counter - length + 1, counter + 1))
    main = buf.main_buffer
    stored = main[:].obs[:, 0].tolist()
    assert stored == committed[-main_size:]
    assert len(main) == min(len(committed), main_size)


def test_lane_views_read_but_refuse_writes() -> None:
    from replaybuf import PrioritizedVectorReplayBuffer, VectorReplayBuffer

    for buf in (
        VectorReplayBuffer(8, 2, stack_num=2, sample_avail=True),
        PrioritizedVectorReplayBuffer(8, 2, alpha=0.6, beta=0.4),
    ):
        for t in range(5):
            buf.add(
                dict(
                    obs=np.array([[t], [10 + t]]),
                    act=np.zeros(2, dtype=np.int64),
                    rew=np.ones(2),
                    terminated=np.array([t == 2, False]),
                    truncated=np.zeros(2, dtype=bool),
                )
            )
        lane = buf.buffers[1]
        newest_frames = np.asarray(lane[:].obs).reshape(4, -1)[:, -1]  # stacked or not
        assert len(lane) == 4 and newest_frames.tolist() == [11, 12, 13, 14]
        # slot 0 holds the newest (14), slot 1 the oldest (11): prev stops at the oldest
        assert lane.prev(np.array([0, 1])).tolist() == [3, 1]
        with pytest.raises(TypeError, match="read-only"):
            lane.add(dict(obs=[0], act=0, rew=0.0, terminated=False, truncated=False))
        with pytest.raises(TypeError, match="read-only"):
            lane.reset()
        assert len(buf) == 8
