"""The spec's VectorReplayBuffer and PrioritizedReplayBuffer examples (sections 6, 7, 10.2, 11)."""

from __future__ import annotations

import numpy as np
import pytest

from replaybuf import (
    Batch,
    PrioritizedReplayBuffer,
    PrioritizedVectorReplayBuffer,
    ReplayBuffer,
    ReplayBufferManager,
    VectorReplayBuffer,
)


def parallel(n: int, rew: list[float] | None = None) -> Batch:
    return Batch(
        obs=np.random.randn(n, 2),
        act=np.random.randint(0, 2, size=n),
        rew=np.random.random(n) if rew is None else np.array(rew),
        terminated=np.zeros(n, dtype=bool),
        truncated=np.zeros(n, dtype=bool),
        obs_next=np.random.randn(n, 2),
        info=np.array([{}] * n, dtype=object),
    )


def test_section_6() -> None:
    vec_buf = VectorReplayBuffer(total_size=100, buffer_num=4)
    assert vec_buf.maxsize == 100
    assert vec_buf.buffer_num == 4
    assert vec_buf.maxsize // vec_buf.buffer_num == 25
    assert str(vec_buf.subbuffer_edges) == "[  0  25  50  75 100]"

    parallel_batch = Batch(
        obs=np.array([[0.1, 0.2], [1.1, 1.2], [2.1, 2.2], [3.1, 3.2]]),
        act=np.array([0, 1, 0, 1]),
        rew=np.array([1.0, 2.0, 3.0, 4.0]),
        terminated=np.array([False, False, False, False]),
        truncated=np.array([False, False, False, False]),
        obs_next=np.array([[0.2, 0.3], [1.2, 1.3], [2.2, 2.3], [3.2, 3.3]]),
        info=np.array([{}, {}, {}, {}], dtype=object),
    )
    assert parallel_batch.obs.shape == (4, 2)
    indices, _, _, _ = vec_buf.add(parallel_batch, buffer_ids=[0, 1, 2, 3])
    assert str(indices) == "[ 0 25 50 75]"

    partial_batch = Batch(
        obs=np.array([[1.2, 1.3], [3.2, 3.3]]),
        act=np.array([0, 1]),
        rew=np.array([2.5, 4.5]),
        terminated=np.array([False, False]),
        truncated=np.array([False, False]),
        obs_next=np.array([[1.3, 1.4], [3.3, 3.4]]),
        info=np.array([{}, {}], dtype=object),
    )
    indices2, _, _, _ = vec_buf.add(partial_batch, buffer_ids=[1, 3])
    assert str(indices2) == "[26 76]"

    edges = vec_buf.subbuffer_edges
    assert [f"[{edges[i]}, {edges[i + 1]})" for i in range(4)] == [
        "[0, 25)",
        "[25, 50)",
        "[50, 75)",
        "[75, 100)",
    ]
    test_idx = np.array([24, 25, 49, 50])
    assert str(vec_buf.prev(test_idx)) == "[ 0 25 25 50]"
    assert str(vec_buf.next(test_idx)) == "[ 0 26 26 50]"

    for _ in range(10):
        vec_buf.add(parallel(4), buffer_ids=[0, 1, 2, 3])
    sampled, indices = vec_buf.sample(batch_size=16)
    assert len(sampled) == 16
    assert str(indices) == "[ 6  3 10  7  4  6  9 31 56 53 60 57 81 78 85 82]"


def test_section_7_prioritized() -> None:
    prio_buf = PrioritizedReplayBuffer(size=100, alpha=0.6, beta=0.4)
    for i in range(20):
        prio_buf.add(
            Batch(
                obs=np.array([i]),
                act=i % 4,
                rew=np.random.random(),
                terminated=False,
                truncated=False,
                obs_next=np.array([i + 1]),
                info={},
            )
        )
    batch, indices = prio_buf.sample(batch_size=8)
    assert len(batch) == 8
    assert indices.shape == (8,) and ((indices >= 0) & (indices < 20)).all()
    # The spec's indices came from NumPy's global generator; ours are seeded per buffer.
    assert str(batch.weight) == "[1. 1. 1. 1. 1. 1. 1. 1.]"
    fake_td_errors = np.random.random(len(indices)) * 10
    prio_buf.update_weight(indices, fake_td_errors)
    prio_buf.set_beta(0.6)
    # Documented intent (the reference prints the stale 0.4 here).
    assert f"Annealed beta to: {prio_buf.options['beta']}" == "Annealed beta to: 0.6"


def test_prioritized_sampling_reproducible() -> None:
    def run() -> np.ndarray:
        buf = PrioritizedReplayBuffer(size=100, alpha=0.6, beta=0.4, random_seed=3)
        for i in range(20):
            buf.add(Batch(obs=i, act=0, rew=0.0, terminated=False, truncated=False))
        return buf.sample(8)[1]

    assert np.array_equal(run(), run())


def test_section_10_2_edge_crossing() -> None:
    edge_buf = VectorReplayBuffer(total_size=20, buffer_num=2)
    assert str(edge_buf.subbuffer_edges) == "[ 0 10 20]"
    printed = []
    for i in range(12):
        batch = Batch(
            obs=np.array([[i]]),
            act=np.array([0]),
            rew=np.array([1.0]),
            terminated=np.array([i == 11]),
            truncated=np.array([False]),
            obs_next=np.array([[i + 1]]),
            info=np.array([{}], dtype=object),
        )
        idx, _, _, _ = edge_buf.add(batch, buffer_ids=[0])
        if i >= 10:
            printed.append(f"Step {i} added at index {idx[0]}")
    assert printed == ["Step 10 added at index 0", "Step 11 added at index 1"]
    episode_indices = edge_buf.get_buffer_indices(start=8, stop=2)
    assert str(episode_indices) == "[8 9 0 1]"


def test_section_11_buffer_ids() -> None:
    vec_demo = VectorReplayBuffer(total_size=100, buffer_num=4)
    data = parallel(4, rew=[1.0, 2.0, 3.0, 4.0])
    vec_demo.add(data)
    vec_demo.add(data, buffer_ids=[0, 1, 2, 3])
    assert len(vec_demo) == 8
    wrong_batch = parallel(2)
    with pytest.raises((IndexError, ValueError)) as info:
        vec_demo.add(wrong_batch, buffer_ids=[0, 1, 2, 3])
    assert info.type is IndexError
    assert len(vec_demo) == 8


def test_prioritized_vector_is_both() -> None:
    buf = PrioritizedVectorReplayBuffer(total_size=20, buffer_num=2, alpha=0.6, beta=0.4)
    assert isinstance(buf, PrioritizedReplayBuffer)
    assert isinstance(buf, ReplayBufferManager)
    assert isinstance(buf, ReplayBuffer)
    assert not isinstance(ReplayBuffer(3), ReplayBufferManager)
