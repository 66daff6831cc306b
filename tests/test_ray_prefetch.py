"""``DistributedReplayBuffer.prefetch`` on a real local Ray cluster.

What is exactly equal: with the same seed and no add or priority update in
between, the shards' masses do not move, so a prefetcher's per-shard counts,
permutations and the shards' own draws are those of plain ``sample`` calls.
With updates the masses a draw uses are stale by a bounded number of batches;
the chi-square tests (fixed seeds, thresholds at p = 1e-10) check that the
distribution is still the global one, and that it follows a change of
priorities within the documented number of batches.
"""

from __future__ import annotations

import gc
import sys
import threading
from collections.abc import Iterator

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from _ray_local import local_ray  # noqa: E402
from replaybuf import Batch, MinSize  # noqa: E402
from replaybuf.ray import DistributedReplayBuffer  # noqa: E402

HANG = 300.0


@pytest.fixture(scope="module", autouse=True)
def cluster() -> Iterator[None]:
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    with local_ray():
        yield


def workers() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("replaybuf-prefetch-ray")]


@pytest.fixture(autouse=True)
def no_thread_left_behind() -> Iterator[None]:
    before = set(workers())
    yield
    gc.collect()
    for thread in set(workers()) - before:
        thread.join(HANG)
        assert not thread.is_alive(), f"{thread.name} still runs after its test"


def filled(seed: int, prioritized: bool = True, steps: int = 40) -> DistributedReplayBuffer:
    """4 lanes over 2 shards (lanes 0-1 long, 2-3 short), rows named (lane, step)."""
    kw = {"alpha": 0.8, "beta": 0.6, "weight_norm": False} if prioritized else {}
    buf = DistributedReplayBuffer(4 * 50, 4, 2, prioritized=prioritized, random_seed=seed, **kw)
    for t in range(steps):
        lanes = np.array([0, 1] + ([2, 3] if t < steps // 4 else []))
        n = len(lanes)
        buf.add(
            Batch(
                obs=lanes * 1000 + t,
                act=np.zeros(n, dtype=np.int64),
                rew=np.ones(n),
                terminated=np.full(n, t % 9 == 8),
                truncated=np.zeros(n, dtype=bool),
            ),
            buffer_ids=lanes,
        )
    buf.flush()
    return buf


def give_priorities(buf: DistributedReplayBuffer, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """A TD error for every stored slot (the short shard's larger); slots, priority ** alpha."""
    _, every = buf.sample(0)
    slots = np.sort(np.asarray(every))
    td = np.random.default_rng(seed).uniform(0.05, 4.0, slots.size)
    td[slots >= buf.offsets[1]] *= 3.0
    buf.update_weight(slots, td)
    buf.flush()
    return slots, (td + np.finfo(np.float32).eps) ** 0.8


def chi_square(counts: np.ndarray, expected: np.ndarray) -> float:
    keep = expected > 0
    assert counts[~keep].sum() == 0, "a slot that holds nothing was drawn"
    return float((((counts - expected) ** 2)[keep] / expected[keep]).sum())


def chi_square_limit(cells: int, z: float = 6.4) -> float:
    """A critical value at about p = 1e-10 (Wilson-Hilferty) for ``cells - 1`` dof: which
    masses a draw uses after an update depends on the threads' timing, so the draws that
    follow are not one fixed sequence and a false alarm must be that unlikely."""
    dof = cells - 1
    return dof * (1 - 2 / (9 * dof) + z * np.sqrt(2 / (9 * dof))) ** 3


def assert_same(a: Batch, b: Batch, where: str) -> None:
    assert sorted(a.__dict__) == sorted(b.__dict__), where
    for key, value in a.__dict__.items():
        np.testing.assert_array_equal(value, b.__dict__[key], err_msg=f"{where}.{key}")


@pytest.mark.parametrize(
    ("method", "kwargs", "per_call"),
    [
        ("sample", {}, 1),
        ("sample", {}, 3),
        ("sample_nstep", {"n_step": 3, "gamma": 0.9}, 1),
        ("sample_sequences", {"length": 4, "burn_in": 1}, 2),
    ],
)
def test_prefetched_batches_are_the_plain_calls_batches(
    method: str, kwargs: dict, per_call: int
) -> None:
    buf, ref = filled(7), filled(7)
    try:
        give_priorities(buf, 1)
        give_priorities(ref, 1)
        depth = 3
        prefetch = buf.prefetch(32, depth, method=method, batches_per_call=per_call, **kwargs)
        with prefetch as batches:
            for k in range(8):
                batch, idx = next(batches)
                want, want_idx = getattr(ref, method)(32, **kwargs)
                np.testing.assert_array_equal(idx, want_idx, err_msg=f"batch {k}")
                assert_same(batch, want, f"batch {k}")
        # The prefetcher drew depth batches it never handed out, and the rest of their group.
        drawn = -(-(8 + depth) // per_call) * per_call
        for _ in range(drawn - 8):
            getattr(ref, method)(32, **kwargs)
        # Priority updates with those very indices land the same way on both.
        buf.update_weight(idx, np.ones(idx.shape[0]))
        ref.update_weight(want_idx, np.ones(idx.shape[0]))
        buf.flush()
        ref.flush()
        after, after_idx = buf.sample(16)
        want, want_idx = ref.sample(16)
        np.testing.assert_array_equal(after_idx, want_idx)
        np.testing.assert_array_equal(after.weight, want.weight)
    finally:
        buf.close()
        ref.close()


@pytest.mark.parametrize("per_call", [1, 3])
def test_the_prefetched_distribution_is_the_global_one_and_follows_updates(
    per_call: int,
) -> None:
    buf = filled(3)
    try:
        slots, prio = give_priorities(buf, 2)
        depth, size, n = 4, 500, 40
        expected = np.zeros(buf.maxsize)
        expected[slots] = n * size * prio / prio.sum()
        # New priorities the consumer sets after batch n - 1: the large ones move shard.
        flipped = np.where(slots >= buf.offsets[1], 0.05, 4.0) * np.linspace(1, 2, slots.size)
        after = np.zeros(buf.maxsize)
        new_prio = (flipped + np.finfo(np.float32).eps) ** 0.8
        late = 2 * (depth + per_call)  # from here on the shards' shares follow it too
        after[slots] = n * size * new_prio / new_prio.sum()
        before_counts = np.zeros(buf.maxsize)
        after_counts = np.zeros(buf.maxsize)
        with buf.prefetch(size, depth, batches_per_call=per_call) as batches:
            for _ in range(n):
                _, idx = next(batches)
                before_counts += np.bincount(idx, minlength=buf.maxsize)
            buf.update_weight(slots, flipped)  # after receiving batch n - 1
            for _ in range(late - 1):
                next(batches)
            for _ in range(n):
                _, idx = next(batches)
                after_counts += np.bincount(idx, minlength=buf.maxsize)
        limit = chi_square_limit(slots.size)
        assert chi_square(before_counts, expected) < limit
        assert chi_square(after_counts, after) < limit
        # The test tells the distributions apart: the old one fails on the new draws.
        assert chi_square(after_counts, expected) > 10 * limit
    finally:
        buf.close()


def test_uniform_prefetch_mixes_the_shards_rows_as_one_buffer() -> None:
    buf = filled(4, prioritized=False)
    try:
        _, every = buf.sample(0)
        n, size = 30, 500
        expected = np.zeros(buf.maxsize)
        expected[np.asarray(every)] = n * size / len(every)
        counts = np.zeros(buf.maxsize)
        with buf.prefetch(size, 2) as batches:
            for _ in range(n):
                batch, idx = next(batches)
                counts += np.bincount(idx, minlength=buf.maxsize)
                # obs names (lane, step): the row is the slot's transition
                lane, step = idx // 50, idx % 50
                np.testing.assert_array_equal(batch.obs, lane * 1000 + step)
        assert chi_square(counts, expected) < chi_square_limit(len(every))
        owner = np.searchsorted(buf.offsets, idx, side="right") - 1
        assert (np.diff(owner) != 0).sum() > 50  # rows of the two shards interleaved
    finally:
        buf.close()


def test_adds_during_prefetch_reach_later_batches() -> None:
    buf = filled(5, prioritized=False, steps=8)
    try:
        with buf.prefetch(64, 2) as batches:
            next(batches)
            lanes = np.array([2, 3])
            for t in range(8, 40):  # lanes 2 and 3 (shard 1) grow
                buf.add(
                    Batch(
                        obs=lanes * 1000 + t,
                        act=[0, 0],
                        rew=[1.0, 1.0],
                        terminated=[False, False],
                        truncated=[False, False],
                    ),
                    buffer_ids=lanes,
                )
            buf.flush()
            seen = set()
            for _ in range(20):
                batch, _ = next(batches)
                seen |= set(batch.obs.tolist())
        assert any(o % 1000 >= 8 and o >= 2000 for o in seen)  # rows added meanwhile
    finally:
        buf.close()


def test_the_limiter_admits_each_prefetched_batch_and_next_times_out() -> None:
    buf = DistributedReplayBuffer(100, 2, 2, random_seed=0, rate_limiter=MinSize(10))
    try:
        lanes = np.array([0, 1])

        def add(t: int) -> None:
            buf.add(
                Batch(
                    obs=[t, t],
                    act=[0, 0],
                    rew=[1.0, 1.0],
                    terminated=[False, False],
                    truncated=[False, False],
                ),
                buffer_ids=lanes,
            )

        for t in range(2):
            add(t)
        buf.flush()
        with buf.prefetch(4, 3, timeout=0.05) as batches:
            with pytest.raises(TimeoutError):
                next(batches)
            for t in range(2, 6):
                add(t)
            buf.flush()
            _, idx = next(batches)
            assert len(idx) == 4
            stats = buf.rate_limiter.stats()  # type: ignore[union-attr]
            # The batch handed out and the ones drawn ahead, each counted when drawn.
            assert stats["samples"] == 4 * 4 and stats["sample_timeouts"] == 1
    finally:
        buf.close()


def test_close_stops_the_worker_and_bad_arguments_start_nothing() -> None:
    buf = filled(6, steps=10)
    try:
        batches = buf.prefetch(8, 2)
        (thread,) = set(workers())
        next(batches)
        batches.close()
        assert not thread.is_alive()
        with pytest.raises(StopIteration):
            next(batches)
        count = threading.active_count()
        with pytest.raises(ValueError, match="batch_size >= 1"):
            buf.prefetch(0)
        with pytest.raises(TypeError, match="needs the arguments"):
            buf.prefetch(4, method="sample_nstep")
        with pytest.raises(ValueError, match="depth must be >= 1"):
            buf.prefetch(4, 0)
        with pytest.raises(ValueError, match="batches_per_call must be at least 1"):
            buf.prefetch(4, batches_per_call=0)
        assert threading.active_count() == count
        dropped = buf.prefetch(8, 2)
        next(dropped)
        (thread,) = set(workers())
        del dropped
        gc.collect()
        thread.join(HANG)
        assert not thread.is_alive()
    finally:
        buf.close()
    with pytest.raises(RuntimeError, match="closed"):
        buf.prefetch(4)
