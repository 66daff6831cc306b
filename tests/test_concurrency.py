"""The concurrency contract, with real threads: no lost rows, no torn rows, no half-updated tree.

Every row written here is self-describing: ``obs``, ``act``, ``rew`` and
``info.tag`` all derive from one id, so a torn row (fields of two different
writes) shows as a disagreement between them. The kernels release the GIL,
so without the buffer's lock these tests do fail (rows lost or read as zeros).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from replaybuf import (
    Batch,
    PrioritizedReplayBuffer,
    PrioritizedVectorReplayBuffer,
    ReplayBuffer,
    VectorReplayBuffer,
)

WIDTH = 64  # obs width: wide enough that a copy takes a while


def _row(ident: int) -> dict[str, Any]:
    return dict(
        obs=np.full(WIDTH, ident, dtype=np.float64),
        act=ident,
        rew=float(ident),
        terminated=ident % 7 == 6,
        truncated=False,
        obs_next=np.full(WIDTH, ident + 0.5, dtype=np.float64),
        info={"tag": ident * 3},
    )


def _rows(idents: np.ndarray) -> Batch:
    return Batch(
        obs=np.repeat(idents[:, None].astype(np.float64), WIDTH, axis=1),
        act=idents,
        rew=idents.astype(np.float64),
        terminated=idents % 7 == 6,
        truncated=np.zeros(idents.size, dtype=bool),
        obs_next=np.repeat(idents[:, None] + 0.5, WIDTH, axis=1),
        info={"tag": idents * 3},
    )


def _assert_whole(batch: Batch) -> None:
    """Every row's fields come from one write."""
    act = np.asarray(batch.act)
    np.testing.assert_array_equal(batch.obs, np.repeat(act[:, None], WIDTH, axis=1).astype(float))
    np.testing.assert_array_equal(batch.obs_next, batch.obs + 0.5)
    np.testing.assert_array_equal(batch.rew, act.astype(float))
    np.testing.assert_array_equal(batch.info.tag, act * 3)
    np.testing.assert_array_equal(batch.terminated, act % 7 == 6)


def _run(workers: list[Callable[[], None]]) -> None:
    errors: list[BaseException] = []
    barrier = threading.Barrier(len(workers))

    def wrap(fn: Callable[[], None]) -> Callable[[], None]:
        def run() -> None:
            try:
                barrier.wait()
                fn()
            except BaseException as exc:  # reported below, in the test's thread
                errors.append(exc)

        return run

    threads = [threading.Thread(target=wrap(fn)) for fn in workers]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not any(t.is_alive() for t in threads), "a worker hung"
    if errors:
        raise errors[0]


def test_threads_adding_to_one_plain_buffer_lose_no_row() -> None:
    per_thread, threads = 1500, 4
    buf = ReplayBuffer(per_thread * threads)

    def writer(k: int) -> Callable[[], None]:
        return lambda: [buf.add(_row(k * per_thread + i)) for i in range(per_thread)]

    _run([writer(k) for k in range(threads)])
    assert len(buf) == per_thread * threads
    everything = buf[:]
    _assert_whole(everything)
    assert sorted(everything.act.tolist()) == list(range(per_thread * threads))


def test_lane_writers_and_a_sampler_see_only_whole_rows() -> None:
    lanes, steps = 4, 600
    buf = VectorReplayBuffer(lanes * steps, lanes)
    done = threading.Event()
    seen = [0]

    def writer(lane: int) -> Callable[[], None]:
        def run() -> None:
            for i in range(steps):
                ident = np.array([lane * steps + i])
                buf.add(_rows(ident), buffer_ids=[lane])

        return run

    def sampler() -> None:
        while not done.is_set() or seen[0] == 0:
            batch, indices = buf.sample(64)
            if indices.size:
                _assert_whole(batch)
                seen[0] += 1

    writers = [writer(j) for j in range(lanes)]

    def writers_then_stop() -> None:
        _run(writers)
        done.set()

    _run([writers_then_stop, sampler])
    assert len(buf) == lanes * steps and seen[0] > 0
    for lane, view in enumerate(buf.buffers):
        acts = view[:].act
        assert acts.tolist() == list(range(lane * steps, (lane + 1) * steps))  # in order


@pytest.mark.parametrize("threads", [2, 3])
def test_prioritized_writers_sampler_and_updater_keep_the_tree_whole(threads: int) -> None:
    lanes = threads
    buf = PrioritizedVectorReplayBuffer(lanes * 200, lanes, alpha=0.7, beta=0.5)
    stop = threading.Event()

    def writer(lane: int) -> Callable[[], None]:
        def run() -> None:
            for i in range(1500):  # overwrites each lane several times
                buf.add(_rows(np.array([lane * 10_000 + i])), buffer_ids=[lane])

        return run

    def learner() -> None:
        local = np.random.default_rng(1)
        while not stop.is_set():
            batch, indices = buf.sample(32)
            if indices.size == 0:
                continue
            _assert_whole(batch)
            assert np.all(batch.weight > 0) and np.all(batch.weight <= 1.0)
            buf.update_weight(indices, local.random(indices.size) * 5)

    def writers_then_stop() -> None:
        _run([writer(j) for j in range(lanes)])
        stop.set()

    _run([writers_then_stop, learner])
    tree = buf.weight
    leaves = tree[np.arange(buf.maxsize)]
    stored = np.zeros(buf.maxsize, dtype=bool)
    stored[buf.stored_indices()] = True
    assert (leaves[stored] > 0).all() and (leaves[~stored] == 0).all()
    assert tree.reduce() == pytest.approx(leaves.sum(), rel=1e-9)
    assert tree.min() == leaves[stored].min()


def test_a_sampler_thread_beside_a_writer_of_frames() -> None:
    buf = ReplayBuffer(500, stack_num=4, ignore_obs_next=True)
    stop = threading.Event()

    def writer() -> None:
        for t in range(3000):
            buf.add(
                dict(
                    obs=np.full((32, 32), t % 256, np.uint8),
                    act=t,
                    rew=0.0,
                    terminated=t % 50 == 49,
                    truncated=False,
                )
            )
        stop.set()

    def sampler() -> None:
        while not stop.is_set():
            batch, indices = buf.sample(16)
            if indices.size == 0:
                continue
            # The newest frame of each stack is the sampled transition's own.
            np.testing.assert_array_equal(batch.obs[:, -1, 0, 0], batch.act % 256)
            assert (batch.obs[:, :, 0, 0] == batch.obs[:, :, -1, -1]).all()  # no half frame

    _run([writer, sampler])


# -- stale priority updates ----------------------------------------------------------------


def _prio(size: int = 8) -> PrioritizedReplayBuffer:
    buf = PrioritizedReplayBuffer(size, alpha=1.0, beta=0.5)
    for i in range(size):
        buf.add(_row(i))
    return buf


def test_an_update_for_a_rewritten_slot_is_ignored_and_counted() -> None:
    buf = _prio()
    _, indices = buf.sample(6)
    sampled = sorted(set(indices.tolist()))
    buf.add(_row(100))  # overwrites slot 0, the oldest
    buf.add(_row(101))  # and slot 1
    before = buf.weight[np.arange(8)].copy()
    buf.update_weight(indices, np.full(indices.size, 7.0))
    after = buf.weight[np.arange(8)]
    rewritten = {0, 1}
    stale = [k for k, slot in enumerate(indices) if slot in rewritten]
    for slot in range(8):
        if slot in rewritten or slot not in sampled:
            assert after[slot] == before[slot], slot  # new transitions keep their priority
        else:
            assert after[slot] == pytest.approx(7.0 + np.finfo(np.float32).eps)
    assert buf.stale_updates == len(stale)


def test_explicit_generations_and_bare_indices() -> None:
    buf = _prio()
    slots = np.array([2, 3])
    gens = buf.generations(slots)
    buf.add(_row(200))
    buf.add(_row(201))
    buf.add(_row(202))  # rewrites slot 2, not slot 3
    buf.update_weight(slots, np.array([4.0, 4.0]), generation=gens)
    assert buf.weight[2] == buf.weight[0] and buf.weight[3] == pytest.approx(4.0, rel=1e-6)
    assert buf.stale_updates == 1
    # Indices made by hand carry no generations: they are applied as given.
    buf.update_weight(np.array([2]), np.array([9.0]))
    assert buf.weight[2] == pytest.approx(9.0, rel=1e-6)
    with pytest.raises(ValueError, match="generations"):
        buf.update_weight(slots, np.ones(2), generation=[1])


def test_updates_sampled_before_a_reset_are_stale() -> None:
    buf = _prio()
    _, indices = buf.sample(4)
    buf.reset()
    for i in range(8):
        buf.add(_row(300 + i))
    fresh = buf.weight[np.arange(8)].copy()
    buf.update_weight(indices, np.full(4, 11.0))
    np.testing.assert_array_equal(buf.weight[np.arange(8)], fresh)
    assert buf.stale_updates == 4


def test_a_concurrent_rewrite_between_sample_and_update_is_never_applied() -> None:
    buf = PrioritizedVectorReplayBuffer(64, 2, alpha=1.0, beta=0.4)
    for i in range(32):
        buf.add(_rows(np.array([i, 1000 + i])), buffer_ids=[0, 1])
    for round_ in range(200):
        _, indices = buf.sample(16)
        ident = np.array([5000 + round_ * 2, 5001 + round_ * 2])
        buf.add(_rows(ident), buffer_ids=[0, 1])  # rewrites two slots, maybe sampled ones
        rewritten = buf.last_index
        buf.update_weight(indices, np.full(16, 0.25))  # below the maximum priority, 1
        # A freshly written transition enters at the maximum priority and keeps it.
        assert buf.weight[rewritten].tolist() == [1.0, 1.0]
        fresh = np.setdiff1d(indices, rewritten)
        np.testing.assert_allclose(buf.weight[fresh], 0.25 + np.finfo(np.float32).eps)


# -- lane views stay true ------------------------------------------------------------------


def test_lane_views_taken_before_reset_and_new_keys_stay_true() -> None:
    buf = VectorReplayBuffer(12, 3, stack_num=2, sample_avail=True)
    views = buf.buffers
    buf.add(_rows(np.array([1, 2, 3])), buffer_ids=[0, 1, 2])
    assert [len(v) for v in views] == [1, 1, 1]
    buf.reset()
    assert [len(v) for v in views] == [0, 0, 0]
    assert views[1].sample(4)[1].size == 0
    rows = _rows(np.array([7, 8]))
    rows.info.extra = np.array([70, 80])  # a key that appears after the views were taken
    buf.add(rows, buffer_ids=[1, 2])
    buf.add(rows, buffer_ids=[1, 2])
    assert views[1][:].act.tolist() == [7, 7]
    assert views[2][:].info.extra.tolist() == [[80, 80], [80, 80]]  # stacked with obs
    # Availability follows the owner: stacks of two are complete from the second step on.
    assert views[1].sample_indices(0).tolist() == [1]
    with pytest.raises(TypeError, match="read-only"):
        views[0].add(_row(1))


def test_lane_views_follow_vector_rewards() -> None:
    buf = VectorReplayBuffer(8, 2)
    view = buf.buffers[0]
    rows = Batch(
        obs=np.zeros((2, 1)),
        act=np.zeros(2, dtype=np.int64),
        rew=np.ones((2, 3)),
        terminated=np.array([False, True]),
        truncated=np.zeros(2, dtype=bool),
    )
    _, ep_rew, _, _ = buf.add(rows, buffer_ids=[0, 1])
    assert ep_rew.tolist() == [[0.0] * 3, [1.0] * 3]
    assert view.state_dict()["lanes"]["ep_return"].tolist() == [[1.0, 1.0, 1.0]]


# -- keys a sampler owns -------------------------------------------------------------------


def test_a_column_named_weight_is_refused_by_a_prioritized_buffer() -> None:
    buf = PrioritizedReplayBuffer(4, alpha=0.6, beta=0.4)
    with pytest.raises(ValueError, match="'weight'"):
        buf.add(dict(_row(1), weight=0.3))
    assert len(buf) == 0
    plain = ReplayBuffer(4)
    plain.add(dict(_row(1), weight=0.3))  # a plain buffer has no such key of its own
    assert plain[0].weight == 0.3
