"""replaybuf.ray on a real local Ray cluster: layout, exact global sampling, writers, updates.

One cluster per module (started and shut down here, loopback only). The
statistical tests use fixed seeds; their chi-square thresholds are checked
to reject a sharded sampler with per-shard-local priorities and equal
per-shard counts.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Iterator

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from _ray_local import local_ray  # noqa: E402
from replaybuf import (  # noqa: E402
    Batch,
    MinSize,
    PrioritizedVectorReplayBuffer,
    SampleToInsertRatio,
    VectorReplayBuffer,
)
from replaybuf.ray import DistributedReplayBuffer  # noqa: E402

# A bound on what would otherwise be a hang (Ray's calls take seconds on a loaded machine).
HANG = 300.0


@pytest.fixture(scope="module", autouse=True)
def cluster() -> Iterator[None]:
    # The writer tasks below are defined here: Ray's workers get them by value.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    with local_ray():
        yield


def steps(lanes: np.ndarray, t: int) -> Batch:
    """One transition per lane; ``obs`` encodes (lane, step) so rows can be told apart."""
    n = len(lanes)
    return Batch(
        obs=lanes * 1000 + t,
        act=np.zeros(n, dtype=np.int64),
        rew=np.ones(n),
        terminated=np.zeros(n, dtype=bool),
        truncated=(np.full(n, t % 7 == 6)),
        obs_next=lanes * 1000 + t + 1,
    )


def fill(buf: object, fills: dict[int, int], start: int = 0) -> None:
    """Add ``fills[lane]`` steps to each lane (lanes added together while they have steps)."""
    for t in range(max(fills.values())):
        lanes = np.array([j for j, n in fills.items() if n > t])
        buf.add(steps(lanes, start + t), buffer_ids=lanes)  # type: ignore[attr-defined]


# -- construction -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"num_shards": 5}, ValueError, "num_shards"),
        ({"num_shards": 0}, ValueError, "num_shards"),
        ({"prioritized": True}, TypeError, "alpha and beta"),
        ({"alpha": 0.6, "beta": 0.4}, ValueError, "prioritized=True"),
        ({"stack_num": 0}, ValueError, "stack_num"),
        ({"frobnicate": 1}, TypeError, "frobnicate"),
        ({"weight_norm": False}, TypeError, "weight_norm"),
        ({"max_restarts": -2}, ValueError, "max_restarts"),
        ({"shard_options": {"max_restarts": 3}}, ValueError, "max_restarts"),
        ({"add_batch_rows": 0}, ValueError, "add_batch_rows"),
    ],
)
def test_bad_arguments_are_refused(
    kwargs: dict[str, object], error: type[Exception], match: str
) -> None:
    args: dict[str, object] = {"total_size": 40, "buffer_num": 4, "num_shards": 2}
    args.update(kwargs)
    with pytest.raises(error, match=match):
        DistributedReplayBuffer(**args)  # type: ignore[arg-type]


def test_lanes_are_dealt_to_shards_in_contiguous_ranges() -> None:
    buf = DistributedReplayBuffer(50, buffer_num=5, num_shards=2)
    try:
        assert buf.lane_start.tolist() == [0, 3, 5]
        assert buf.offsets.tolist() == [0, 30, 50]
        assert buf.shard_of_lane([0, 2, 3, 4]).tolist() == [0, 0, 1, 1]
        assert len(buf.sample(8)[1]) == 0  # nothing stored: nothing drawn, as in one buffer
        fill(buf, dict.fromkeys(range(5), 4))
        assert len(buf.sample(-1)[1]) == 0 and len(buf.sample(0)[1]) == 20
        assert len(buf) == 20
        # global index = lane * lane_size + position, as in one VectorReplayBuffer
        assert buf.get([0, 31, 43]).obs.tolist() == [0, 3001, 4003]
        assert [s["transitions"] for s in buf.stats()] == [12, 8]
    finally:
        buf.close()
    for shard in buf.shards:  # close() ended every shard actor (ray.kill lands soon after)
        deadline = time.monotonic() + HANG
        with pytest.raises(ray.exceptions.RayActorError):
            while time.monotonic() < deadline:
                ray.get(shard.status.remote(), timeout=HANG)
                time.sleep(0.05)


# -- one shard is one buffer ----------------------------------------------------------------------


@pytest.mark.parametrize("weight_norm", [True, False])
def test_one_shard_samples_and_weighs_as_one_prioritized_buffer(weight_norm: bool) -> None:
    kwargs = {"alpha": 0.7, "beta": 0.5, "weight_norm": weight_norm, "random_seed": 3}
    dist = DistributedReplayBuffer(48, 4, 1, prioritized=True, **kwargs)  # type: ignore[arg-type]
    ref = PrioritizedVectorReplayBuffer(48, 4, **kwargs)  # type: ignore[arg-type]
    try:
        fills = {0: 12, 1: 5, 2: 9, 3: 15}  # lane 3 wraps around
        fill(dist, fills)
        fill(ref, fills)
        for round_ in range(3):
            got, got_idx = dist.sample(32)
            want, want_idx = ref.sample(32)
            np.testing.assert_array_equal(got_idx, want_idx)
            np.testing.assert_array_equal(got.obs, want.obs)
            np.testing.assert_allclose(got.weight, want.weight, rtol=1e-12, atol=0)
            td = np.linspace(0.1, 3.0, 32) * (round_ + 1)
            dist.update_weight(got_idx, td)
            ref.update_weight(want_idx, td)
    finally:
        dist.close()


def test_one_shard_samples_as_one_uniform_buffer() -> None:
    dist = DistributedReplayBuffer(30, 3, 1, random_seed=11)
    ref = VectorReplayBuffer(30, 3, random_seed=11)
    try:
        fill(dist, {0: 4, 1: 10, 2: 13})
        fill(ref, {0: 4, 1: 10, 2: 13})
        for _ in range(2):
            got, got_idx = dist.sample(20)
            want, want_idx = ref.sample(20)
            np.testing.assert_array_equal(got_idx, want_idx)
            np.testing.assert_array_equal(got.obs_next, want.obs_next)
            assert got.obs.flags.writeable  # a batch of the learner's own, as one buffer's
        _, got_order = dist.sample(None)
        _, want_order = ref.sample(None)
        np.testing.assert_array_equal(got_order, want_order)
        nstep, _ = dist.sample_nstep(0, n_step=3, gamma=0.9)
        want_nstep, _ = ref.sample_nstep(0, n_step=3, gamma=0.9)
        np.testing.assert_allclose(nstep.returns, want_nstep.returns)
    finally:
        dist.close()


# -- exact global sampling ----------------------------------------------------------------------

FILLS = {0: 10, 1: 10, 2: 2, 3: 3}  # shards of 20 and 5 transitions
DRAWS = 30_000


def chi_square(counts: np.ndarray, expected: np.ndarray) -> float:
    """Pearson's statistic over the cells expected to be hit."""
    keep = expected > 0
    assert counts[~keep].sum() == 0, "a slot that holds nothing (or priority 0) was drawn"
    return float((((counts - expected) ** 2)[keep] / expected[keep]).sum())


def chi_square_limit(cells: int) -> float:
    """A critical value at about p = 1e-4 (Wilson-Hilferty) for ``cells - 1`` dof."""
    dof = cells - 1
    z = 3.72
    return dof * (1 - 2 / (9 * dof) + z * np.sqrt(2 / (9 * dof))) ** 3


def priorities_of(buf: DistributedReplayBuffer) -> tuple[np.ndarray, np.ndarray]:
    """Give every stored slot a distinct TD error; the slots and their priority ** alpha."""
    _, every = buf.sample(0)
    slots = np.sort(np.asarray(every))
    rng = np.random.default_rng(5)
    td = rng.uniform(0.05, 4.0, slots.size)
    td[slots >= buf.offsets[1]] *= 3.0  # the smaller shard holds the larger priorities
    buf.update_weight(slots, td)
    return slots, (np.abs(td) + np.finfo(np.float32).eps) ** 0.8


def draw_counts(buf: DistributedReplayBuffer, batch: int = 1000) -> tuple[np.ndarray, list]:
    counts = np.zeros(buf.maxsize)
    batches = []
    for _ in range(DRAWS // batch):
        sampled, idx = buf.sample(batch)
        counts += np.bincount(idx, minlength=buf.maxsize)
        batches.append((sampled, idx))
    return counts, batches


def test_prioritized_sharded_distribution_matches_one_buffer() -> None:
    buf = DistributedReplayBuffer(
        40, 4, 2, prioritized=True, alpha=0.8, beta=0.6, weight_norm=False, random_seed=1
    )
    try:
        fill(buf, FILLS)
        slots, prio = priorities_of(buf)
        expected = np.zeros(buf.maxsize)
        expected[slots] = DRAWS * prio / prio.sum()
        counts, batches = draw_counts(buf)
        stat, limit = chi_square(counts, expected), chi_square_limit(slots.size)
        assert stat < limit, (stat, limit)
        # Weights as one buffer: (p / global min p) ** -beta, from the global minimum.
        p_of = np.zeros(buf.maxsize)
        p_of[slots] = prio
        sampled, idx = batches[0]
        np.testing.assert_allclose(sampled.weight, (p_of[idx] / prio.min()) ** -0.6, rtol=1e-6)

        # The negative check: local priorities with equal per-shard counts (what
        # independent shards behind a load balancer give) fail the same test.
        local = np.zeros(buf.maxsize)
        for k, shard in enumerate(buf.shards):
            for _ in range(DRAWS // 3000):
                _, got, _, _ = ray.get(shard.sample.remote("sample", 1000, {}))
                local += np.bincount(got + buf.offsets[k], minlength=buf.maxsize)
        scaled = expected * local.sum() / DRAWS
        assert chi_square(local, scaled) > 10 * limit
    finally:
        buf.close()


def test_uniform_sharded_distribution_matches_one_buffer() -> None:
    buf = DistributedReplayBuffer(40, 4, 2, random_seed=2)
    try:
        fill(buf, FILLS)
        _, every = buf.sample(0)
        expected = np.zeros(buf.maxsize)
        expected[np.asarray(every)] = DRAWS / len(every)
        counts, batches = draw_counts(buf)
        stat, limit = chi_square(counts, expected), chi_square_limit(len(every))
        assert stat < limit, (stat, limit)
        # Rows of different shards are mixed within a batch (one buffer's rows are exchangeable).
        owner = np.searchsorted(buf.offsets, batches[0][1], side="right") - 1
        assert (np.diff(owner) != 0).sum() > 100
    finally:
        buf.close()


def test_weight_norm_and_updates_of_rewritten_slots() -> None:
    buf = DistributedReplayBuffer(16, 4, 2, prioritized=True, alpha=1.0, beta=0.5, random_seed=4)
    try:
        fill(buf, dict.fromkeys(range(4), 4))  # every lane full
        _, every = buf.sample(0)
        slots = np.sort(np.asarray(every))
        td = np.where(slots < buf.offsets[1], 1.0, 4.0)  # shard 1 has four times the priority
        buf.update_weight(slots, td)
        sampled, idx = buf.sample(200)
        owner = np.searchsorted(buf.offsets, idx, side="right") - 1
        assert set(owner.tolist()) == {0, 1}
        # weight = (p / min p of the batch) ** -beta: 1 on shard 0's rows, 0.5 on shard 1's
        np.testing.assert_allclose(sampled.weight[owner == 0], 1.0, rtol=1e-6)
        np.testing.assert_allclose(sampled.weight[owner == 1], 0.5, rtol=1e-6)
        # and the shards' share of rows follows their total priority (1 : 4)
        assert 0.1 < (owner == 0).mean() < 0.3

        # An update for a slot rewritten since it was sampled is skipped by its shard.
        _, idx = buf.sample(64)
        fill(buf, {3: 4}, start=4)  # lane 3 (shard 1) is rewritten
        buf.update_weight(idx, np.full(64, 50.0))
        rewritten = np.asarray(idx) >= 12
        assert rewritten.any() and (~rewritten).any()
        assert buf.stale_updates == int(rewritten.sum())
        assert buf.get(np.arange(12, 16)).obs.tolist() == [3004, 3005, 3006, 3007]
        prio = np.zeros(16)
        for k, shard in enumerate(buf.shards):
            _, got, _, p = ray.get(shard.sample.remote("sample", 0, {}))
            prio[got + buf.offsets[k]] = p
        # the sampled slots not rewritten got 50; the new transitions did not
        sampled_slots = np.unique(np.asarray(idx)[~rewritten])
        np.testing.assert_allclose(prio[sampled_slots], 50.0 + np.finfo(np.float32).eps, rtol=1e-6)
        assert not np.isclose(prio[12:], 50.0 + np.finfo(np.float32).eps).any()
    finally:
        buf.close()


def test_nstep_and_sequences_over_shards() -> None:
    buf = DistributedReplayBuffer(80, 4, 2, prioritized=True, alpha=0.6, beta=0.4, random_seed=8)
    try:
        fill(buf, dict.fromkeys(range(4), 14))
        nstep, _ = buf.sample_nstep(64, n_step=3, gamma=0.5)
        assert nstep.returns.shape == (64,) and nstep.weight.shape == (64,)
        # a window ends at the truncation every 7 steps (t % 7 == 6) and bootstraps there
        t = nstep.obs % 1000
        left = 6 - t % 7
        m = np.minimum(left + 1, 3)
        np.testing.assert_allclose(nstep.returns, (1 - 0.5**m) / 0.5)
        np.testing.assert_allclose(nstep.bootstrap_discount, 0.5**m)
        seq, starts = buf.sample_sequences(16, length=4, pad=False)
        assert seq.obs.shape == (16, 4)
        np.testing.assert_array_equal(np.diff(seq.obs, axis=1), 1)  # never crosses a lane
        buf.update_weight(starts, np.ones((16, 4)))
        buf.flush()
    finally:
        buf.close()


# -- writers --------------------------------------------------------------------------------------


@ray.remote(num_cpus=0)
def write_lanes(buf: DistributedReplayBuffer, lanes: list[int], count: int) -> int:
    ids = np.array(lanes)
    for t in range(count):
        buf.add(steps(ids, t), buffer_ids=ids)
        assert len(buf._in_flight) <= buf._max_in_flight  # back-pressure: a bounded number
    buf.flush()
    return count * len(lanes)


def test_writer_actors_add_through_the_handle_with_bounded_calls_in_flight() -> None:
    buf = DistributedReplayBuffer(80, 4, 2, add_batch_rows=2, max_adds_in_flight=2, random_seed=9)
    try:
        # writer 0's lanes span both shards; writer 1's lanes are on shard 1
        jobs = [write_lanes.remote(buf, [1, 2], 15), write_lanes.remote(buf, [3], 20)]
        assert sum(ray.get(jobs)) == 30 + 20
        fill(buf, {0: 9})  # and the learner's own handle adds too
        assert len(buf) == 59
        expected = {0: 9, 1: 15, 2: 15, 3: 20}
        slots = np.concatenate([lane * 20 + np.arange(n) for lane, n in expected.items()])
        want = np.concatenate([lane * 1000 + np.arange(n) for lane, n in expected.items()])
        assert buf.get(slots).obs.tolist() == want.tolist()
    finally:
        buf.close()


@ray.remote(num_cpus=0)
class Writer:
    """An actor that adds rows through its handle and then waits (never flushing)."""

    def __init__(self, buf: DistributedReplayBuffer) -> None:
        self.buf = buf

    def add(self, lanes: list[int], count: int, start: int = 0) -> int:
        ids = np.array(lanes)
        for t in range(start, start + count):
            self.buf.add(steps(ids, t), buffer_ids=ids)
        return count * len(ids)

    def flush(self) -> None:
        self.buf.flush()


def _stored(shards: tuple[object, ...]) -> int:
    """Transitions the shards hold, asked of them directly (``len`` would send this
    handle's own buffered rows first)."""
    statuses = ray.get([shard.status.remote() for shard in shards])  # type: ignore[attr-defined]
    return sum(status["transitions"] for status in statuses)


def _wait_for(what: object, count: int, timeout: float = 60.0) -> int:
    """Poll ``what()`` until it reaches ``count`` (a generous bound: the machine may be busy)."""
    deadline = time.monotonic() + timeout
    while (got := what()) < count and time.monotonic() < deadline:  # type: ignore[operator]
        time.sleep(0.05)
    return got  # type: ignore[no-any-return]


def test_rows_a_writer_leaves_buffered_reach_the_shards_after_max_add_delay() -> None:
    buf = DistributedReplayBuffer(80, 4, 2, add_batch_rows=64, random_seed=3)  # delay 0.05 s
    try:
        writer = Writer.remote(buf)
        # 3 rows for each shard, far fewer than a batch, and the actor never flushes
        assert ray.get(writer.add.remote([1, 3], 3)) == 6
        assert _wait_for(lambda: len(buf), 6) == 6
        ray.get(writer.add.remote([0], 2, start=3))  # the actor's timer keeps working
        assert _wait_for(lambda: len(buf), 8) == 8
        got = buf.get(np.array([20, 21, 22, 60, 61, 62, 0, 1]))
        assert got.obs.tolist() == [1000, 1001, 1002, 3000, 3001, 3002, 3, 4]
        # The learner's own handle: its buffered rows go out without len/sample/flush.
        fill(buf, {2: 2}, start=10)
        assert _wait_for(lambda: _stored(buf.shards), 10) == 10
        timer = buf._linger
        assert timer is not None and timer._thread.daemon and timer._thread.is_alive()
    finally:
        buf.close()
    timer._thread.join(10)
    assert not timer._thread.is_alive()  # close() ends the timer


def test_without_max_add_delay_rows_wait_for_a_batch_or_flush() -> None:
    buf = DistributedReplayBuffer(80, 4, 2, add_batch_rows=64, max_add_delay=None)
    try:
        writer = Writer.remote(buf)
        assert ray.get(writer.add.remote([1], 3)) == 3
        time.sleep(1.0)
        assert len(buf) == 0  # nothing sends them: they are in the actor's handle
        ray.get(writer.flush.remote())
        assert len(buf) == 3
        fill(buf, {0: 2})
        assert buf._linger is None  # no timer was started
    finally:
        buf.close()
    with pytest.raises(ValueError, match="max_add_delay"):
        DistributedReplayBuffer(40, 4, 2, max_add_delay=-1.0)
    with pytest.raises(TypeError, match="max_add_delay"):
        DistributedReplayBuffer(40, 4, 2, max_add_delay="soon")  # type: ignore[arg-type]


def test_a_dropped_handle_ends_its_timer() -> None:
    import gc

    buf = DistributedReplayBuffer(40, 4, 2, add_batch_rows=64)
    shards = buf.shards
    try:
        fill(buf, {0: 1, 3: 1})
        assert _wait_for(lambda: _stored(shards), 2) == 2
        assert buf._linger is not None
        thread = buf._linger._thread
        del buf
        gc.collect()
        thread.join(10)  # it holds its handle weakly and notices within a second
        assert not thread.is_alive()
    finally:
        for shard in shards:
            ray.kill(shard, no_restart=True)


def test_add_checks_ids_now_and_a_shard_refusal_names_the_shard() -> None:
    buf = DistributedReplayBuffer(40, 4, 2, add_batch_rows=1)
    try:
        with pytest.raises(IndexError, match="buffer id 4"):
            buf.add(steps(np.array([0, 4]), 0), buffer_ids=[0, 4])
        with pytest.raises(IndexError, match="2 rows for 3 buffer ids"):
            buf.add(steps(np.array([0, 1]), 0), buffer_ids=[0, 1, 2])
        with pytest.raises(ValueError, match="repeat"):
            buf.add(steps(np.array([1, 1]), 0), buffer_ids=[1, 1])
        buf.add(steps(np.array([2, 3]), 0), buffer_ids=[2, 3])
        bad = steps(np.array([2, 3]), 1)
        bad.obs = np.zeros((2, 5))  # a different shape from the stored column's
        buf.add(bad, buffer_ids=[2, 3])
        with pytest.raises(ValueError, match="shard 1 refused add 1 of 1"):
            buf.flush()
        assert len(buf) == 2  # the refused add stored nothing
    finally:
        buf.close()


# -- rate limiting over all shards --------------------------------------------------------------


def test_rate_limiter_counts_inserts_and_samples_over_all_shards() -> None:
    limiter = SampleToInsertRatio(samples_per_insert=2.0, min_size_to_sample=16, error_buffer=24.0)
    buf = DistributedReplayBuffer(
        400, 4, 2, add_batch_rows=4, max_adds_in_flight=2, rate_limiter=limiter
    )
    try:
        with pytest.raises(TimeoutError, match="min_size_to_sample"):
            buf.sample(8, timeout=0.2)
        assert buf.rate_limiter is not None
        assert buf.rate_limiter.stats()["samples"] == 0  # the refused sample counted nothing
        # two writers, one per shard, want 100 rows each; the learner holds them back
        jobs = [write_lanes.remote(buf, [0, 1], 50), write_lanes.remote(buf, [2, 3], 50)]
        # The learner starts once the writers are held back (past the minimum size, at the
        # top of the band), so they waited at least once whatever the scheduler does.
        deadline = time.monotonic() + HANG
        while buf.rate_limiter.stats()["size"] < 16 or buf.rate_limiter.can_insert():
            assert not ray.wait(jobs, num_returns=1, timeout=0)[0], ray.get(jobs)
            assert time.monotonic() < deadline, "the writers did not fill the band"
            time.sleep(0.01)
        while len(ray.wait(jobs, num_returns=2, timeout=0)[0]) < 2:
            with contextlib.suppress(TimeoutError):
                buf.sample(8, timeout=1.0)
        assert ray.get(jobs) == [100, 100]
        stats = buf.rate_limiter.stats()
        assert stats["inserts"] == 200 and stats["size"] == 200 == len(buf)
        assert stats["insert_waits"] > 0  # the writers had to wait for the learner
        # samples = 2 * inserts - diff, the diff kept in 32 +- 24 (give or take one
        # 8-row sample below and one 4-row chunk above)
        assert 400 - 56 - 2 * 3 <= stats["samples"] <= 400 - 8 + 7
        buf.rate_limiter.set(samples_per_insert=1.0)  # settings change while running
        assert buf.rate_limiter.stats()["samples_per_insert"] == 1.0
    finally:
        buf.close()


def test_rate_limiter_is_checked_before_any_shard_starts() -> None:
    with pytest.raises(ValueError, match="more than the buffer holds"):
        DistributedReplayBuffer(40, 4, 2, rate_limiter=MinSize(41))
    with pytest.raises(TypeError, match="rate_limiter"):
        DistributedReplayBuffer(40, 4, 2, rate_limiter=3)  # type: ignore[arg-type]
