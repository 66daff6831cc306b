"""``prefetch``: batches prepared in a thread are the batches plain calls would have drawn.

What is exactly equal, and tested so: with the same seed and no write in
between, a prefetcher of depth ``d`` hands out the batches of a plain loop
that draws batch ``k + d`` when it hands out batch ``k`` (the first ``d``
up front). That loop makes the same draws from the same generator against
the same priorities (the consumer's updates happen at the same points), so
indices, importance weights, every gathered leaf and the final state are
bit-identical on one machine. Without updates the loop is just ``n`` plain
calls in a row.

No test waits for a thread by sleeping: the worker is held with events, and
threads are joined (with generous bounds that only a hang would reach).
"""

from __future__ import annotations

import gc
import threading
from collections import deque
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from _state import assert_states_equal
from replaybuf import (
    Batch,
    HERReplayBuffer,
    MinSize,
    MixedReplay,
    PrioritizedReplayBuffer,
    PrioritizedVectorReplayBuffer,
    ReplayBuffer,
    SampleToInsertRatio,
    VectorReplayBuffer,
)
from replaybuf.buffer.plans import BufferPlan
from replaybuf.buffer.prefetch import Prefetcher
from replaybuf.core import readahead
from replaybuf.sampling.stamps import stamp_of

HANG = 120.0  # seconds: only a thread that never ends takes this long


def fill(
    buf: Any, steps: int, lanes: int = 1, frame: tuple[int, ...] = (3,), seed: int = 0
) -> None:
    """Episodes of random lengths, one row per lane per step; obs names (step, lane)."""
    rng = np.random.default_rng(seed)
    for t in range(steps):
        obs = np.stack([np.full(frame, t * 10 + j, dtype=np.float32) for j in range(lanes)])
        data = {
            "obs": obs,
            "act": rng.integers(0, 4, lanes),
            "rew": rng.random(lanes),
            "terminated": rng.random(lanes) < 0.1,
            "truncated": rng.random(lanes) < 0.05,
            "obs_next": obs + 0.5,
        }
        if lanes == 1 and buf.buffer_num == 1:
            buf.add({k: v[0] for k, v in data.items()})
        else:
            buf.add(data, buffer_ids=list(range(lanes)))


def assert_same(a: Batch, b: Batch, where: str = "batch") -> None:
    assert sorted(a.__dict__) == sorted(b.__dict__), where
    for key, value in a.__dict__.items():
        other = b.__dict__[key]
        if isinstance(value, Batch):
            assert isinstance(other, Batch), f"{where}.{key}"
            assert_same(value, other, f"{where}.{key}")
        else:
            assert isinstance(other, np.ndarray) and value.dtype == other.dtype, f"{where}.{key}"
            np.testing.assert_array_equal(value, other, err_msg=f"{where}.{key}")


def scheduled(sample: Callable[[], Any], depth: int) -> Iterator[Any]:
    """The plain loop a prefetcher of ``depth`` equals: draw k + depth when handing out k."""
    pending = deque(sample() for _ in range(depth))
    while True:
        pending.append(sample())
        yield pending.popleft()


def worker_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name.startswith("replaybuf-prefetch")]


@pytest.fixture(autouse=True)
def no_thread_left_behind() -> Iterator[None]:
    before = set(worker_threads())
    yield
    gc.collect()
    for thread in set(worker_threads()) - before:
        thread.join(HANG)
        assert not thread.is_alive(), f"{thread.name} still runs after its test"


def pair(make: Callable[[], Any], fill_args: dict[str, Any]) -> tuple[Any, Any]:
    a, b = make(), make()
    fill(a, **fill_args)
    fill(b, **fill_args)
    return a, b


# -- the same draws as plain calls ---------------------------------------------------------------

FACES: dict[str, tuple[Callable[[], Any], dict[str, Any]]] = {
    "plain": (lambda: ReplayBuffer(64, random_seed=3), {"steps": 90}),
    "vector": (lambda: VectorReplayBuffer(60, 3, random_seed=3), {"steps": 30, "lanes": 3}),
    "stacked": (
        lambda: ReplayBuffer(64, stack_num=4, ignore_obs_next=True, random_seed=3),
        {"steps": 80, "frame": (2, 3)},
    ),
    "stacked_avail": (
        lambda: VectorReplayBuffer(48, 2, stack_num=3, sample_avail=True, random_seed=3),
        {"steps": 30, "lanes": 2},
    ),
    "prioritized": (
        lambda: PrioritizedVectorReplayBuffer(60, 2, alpha=0.6, beta=0.4, random_seed=3),
        {"steps": 40, "lanes": 2},
    ),
}
METHODS: dict[str, tuple[str, dict[str, Any]]] = {
    "sample": ("sample", {}),
    "nstep": ("sample_nstep", {"n_step": 3, "gamma": 0.9}),
    "sequences": ("sample_sequences", {"length": 4, "burn_in": 1}),
    "sequences_unpadded": ("sample_sequences", {"length": 3, "pad": False}),
}


@pytest.mark.parametrize("face", list(FACES))
@pytest.mark.parametrize("method", list(METHODS))
@pytest.mark.parametrize("depth", [1, 3])
def test_prefetched_batches_are_the_plain_calls_batches(face: str, method: str, depth: int) -> None:
    make, fill_args = FACES[face]
    name, kwargs = METHODS[method]
    buf, ref = pair(make, fill_args)
    with buf.prefetch(8, depth, method=name, **kwargs) as batches:
        for k in range(12):
            batch, idx = next(batches)
            want, want_idx = getattr(ref, name)(8, **kwargs)
            np.testing.assert_array_equal(idx, want_idx, err_msg=f"batch {k}")
            assert_same(batch, want, f"batch {k}")
    # The prefetcher drew depth batches more than it handed out; then the streams agree.
    for _ in range(depth):
        getattr(ref, name)(8, **kwargs)
    assert_states_equal(buf.state_dict(), ref.state_dict())


@pytest.mark.parametrize("method", ["sample", "nstep", "sequences"])
@pytest.mark.parametrize("depth", [1, 2, 4])
def test_priority_updates_reach_the_draws_depth_batches_later(method: str, depth: int) -> None:
    name, kwargs = METHODS[method]
    make, fill_args = FACES["prioritized"]
    buf, ref = pair(make, fill_args)
    plain = scheduled(lambda: getattr(ref, name)(6, **kwargs), depth)
    rng = np.random.default_rng(1)
    with buf.prefetch(6, depth, method=name, **kwargs) as batches:
        for k in range(25):
            batch, idx = next(batches)
            want, want_idx = next(plain)
            np.testing.assert_array_equal(idx, want_idx, err_msg=f"batch {k}")
            np.testing.assert_array_equal(batch.weight, want.weight, err_msg=f"batch {k}")
            assert_same(batch, want, f"batch {k}")
            shape = (6, kwargs["length"]) if name == "sample_sequences" else (6,)
            td = rng.random(shape) * 10
            buf.update_weight(idx, td)
            ref.update_weight(want_idx, td)
    assert_states_equal(buf.state_dict(), ref.state_dict())
    assert buf.stale_updates == ref.stale_updates == 0


def test_without_the_delay_the_draws_differ_so_the_schedule_is_what_is_tested() -> None:
    # The updates do change later draws: a loop that updates before drawing (no delay)
    # parts from the prefetcher's sequence, so equality above is not an accident.
    make, fill_args = FACES["prioritized"]
    buf, ref = pair(make, fill_args)
    rng = np.random.default_rng(1)
    differs = False
    with buf.prefetch(6, 2) as batches:
        for _ in range(25):
            batch, idx = next(batches)
            want, want_idx = ref.sample(6)
            differs |= not np.array_equal(batch.weight, want.weight)
            td = rng.random(6) * 10
            buf.update_weight(idx, td)
            ref.update_weight(want_idx, td)
    assert differs


def test_hindsight_buffers_are_sampled_whole_in_order() -> None:
    def reward(achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
        return (achieved == desired).all(axis=-1).astype(np.float64)

    def make() -> HERReplayBuffer:
        buf = HERReplayBuffer(50, reward, horizon=6, future_k=4.0, random_seed=5)
        for t in range(40):
            goal = {"observation": [t], "achieved_goal": [t], "desired_goal": [99]}
            nxt = {"observation": [t + 1], "achieved_goal": [t + 1], "desired_goal": [99]}
            buf.add(
                Batch(
                    obs=goal, act=0, rew=0.0, terminated=t % 9 == 8, truncated=False, obs_next=nxt
                )
            )
        return buf

    buf, ref = make(), make()
    with buf.prefetch(10, 3) as batches:
        for k in range(10):
            batch, idx = next(batches)
            want, want_idx = ref.sample(10)
            np.testing.assert_array_equal(idx, want_idx, err_msg=f"batch {k}")
            assert_same(batch, want, f"batch {k}")


def test_lane_views_and_memory_mapped_buffers_prefetch_too(tmp_path: Any) -> None:
    owner, ref = pair(lambda: VectorReplayBuffer(40, 2, random_seed=2), {"steps": 30, "lanes": 2})
    with owner.buffers[1].prefetch(5, 2) as batches:
        for _ in range(6):
            batch, idx = next(batches)
            want, want_idx = ref.buffers[1].sample(5)
            np.testing.assert_array_equal(idx, want_idx)
            assert_same(batch, want)
    files = ReplayBuffer(64, stack_num=2, random_seed=7, storage="memmap", path=str(tmp_path / "b"))
    try:
        ram = ReplayBuffer(64, stack_num=2, random_seed=7)
        fill(files, 70)
        fill(ram, 70)
        with files.prefetch(8, 3, method="sample_nstep", n_step=2, gamma=0.5) as batches:
            for _ in range(8):
                batch, idx = next(batches)
                want, want_idx = ram.sample_nstep(8, 2, 0.5)
                np.testing.assert_array_equal(idx, want_idx)
                assert_same(batch, want)
    finally:
        files.close()


def test_mixed_replay_prefetches_each_source_in_order() -> None:
    def sources() -> dict[str, Any]:
        demos = ReplayBuffer(50, random_seed=1)
        agent = PrioritizedReplayBuffer(50, alpha=0.6, beta=0.4, random_seed=2)
        fill(demos, 40, seed=1)
        fill(agent, 45, seed=2)
        return {"demos": demos, "agent": agent}

    mix = MixedReplay(sources(), {"demos": 1, "agent": 3})
    ref = MixedReplay(sources(), {"demos": 1, "agent": 3})
    plain = scheduled(lambda: ref.sample_nstep(8, 2, 0.9), 2)
    rng = np.random.default_rng(3)
    with mix.prefetch(8, 2, method="sample_nstep", n_step=2, gamma=0.9) as batches:
        for k in range(15):
            batch, idx = next(batches)
            want, want_idx = next(plain)
            np.testing.assert_array_equal(idx, want_idx, err_msg=f"batch {k}")
            np.testing.assert_array_equal(stamp_of(idx).generation, stamp_of(want_idx).generation)
            assert_same(batch, want, f"batch {k}")
            td = rng.random(8)
            mix.update_weight(idx, td)
            ref.update_weight(want_idx, td)
    for name in ("demos", "agent"):
        assert_states_equal(mix.sources[name].state_dict(), ref.sources[name].state_dict())


# -- writes between a draw and its gather --------------------------------------------------------


def labelled(capacity: int) -> PrioritizedReplayBuffer:
    """A buffer whose obs is the number of the add that wrote it (so a row names its write)."""
    return PrioritizedReplayBuffer(capacity, alpha=0.6, beta=0.4, random_seed=4)


def add_labelled(buf: PrioritizedReplayBuffer, label: int) -> None:
    buf.add(Batch(obs=float(label), act=0, rew=1.0, terminated=False, truncated=False))


def test_a_batch_drawn_before_a_write_is_drawn_again_with_its_copy() -> None:
    buf = labelled(8)
    labels = 0
    for _ in range(8):
        add_labelled(buf, labels)
        labels += 1
    plan = BufferPlan(buf, 8, "sample", {}, None)
    token = plan.draw(True)
    drawn = token.indices.copy()
    for _ in range(8):  # every slot rewritten between the draw and the gather
        add_labelled(buf, labels)
        labels += 1
    batch, idx = plan.gather(token)
    # The rows are the current transitions, and the indices carry their generations:
    # what a sample right now would give, not the rows of one moment under the stamps
    # of another.
    assert (batch.obs >= 8).all()
    np.testing.assert_array_equal(stamp_of(idx).generation, buf.generations(idx))
    assert stamp_of(idx).clock == int(buf._lanes.clock[0])
    # Without the redraw the token's stamps would have named the old transitions.
    assert (stamp_of(token.indices).generation != buf.generations(drawn)).all()
    buf.update_weight(idx, np.ones(8))
    assert buf.stale_updates == 0


class Gated:
    """A plan whose gathers (and, with ``hold_hints``, hints) wait for the test's permits."""

    def __init__(self, plan: Any, hold_hints: bool = False) -> None:
        self.plan = plan
        self.gathers = threading.Semaphore(0)
        self.hints = threading.Semaphore(0) if hold_hints else None
        self.fail: set[int] = set()
        self.started = threading.Semaphore(0)  # released as each gather begins
        self.hinting = threading.Semaphore(0)  # released as each hint begins
        self.count = 0

    def release(self, n: int = 1) -> None:
        self.gathers.release(n)

    def draw(self, wait: bool) -> Any:
        return self.plan.draw(wait)

    def hint(self, token: Any) -> None:
        self.hinting.release()
        if self.hints is not None:
            self.hints.acquire()
        self.plan.hint(token)

    def gather(self, token: Any) -> Any:
        k = self.count  # one worker: gathers never overlap
        self.count += 1
        self.started.release()
        self.gathers.acquire()
        if k in self.fail:
            raise RuntimeError(f"gather {k} failed")
        return self.plan.gather(token)


def test_batches_gathered_after_writes_see_the_buffer_between_two_writes() -> None:
    buf = labelled(6)
    labels = 0
    for _ in range(6):
        add_labelled(buf, labels)
        labels += 1
    gated = Gated(BufferPlan(buf, 6, "sample", {}, None))
    with Prefetcher(gated, 3) as batches:
        for _ in range(10):
            gated.release()
            batch, idx = next(batches)
            # Every row is the transition its stamp names (the slot's generation then).
            stamp = stamp_of(idx)
            assert stamp is not None
            for row, slot in enumerate(idx.tolist()):
                # slot s was written by add s, s + 6, s + 12, ...: generation g -> add s + 6(g-1)
                assert batch.obs[row] == slot + 6 * (int(stamp.generation[row]) - 1)
            for _ in range(3):
                add_labelled(buf, labels)
                labels += 1
            buf.update_weight(idx, np.ones(6))
        gated.release(10)  # let the prepared ones finish (or be dropped) at close


# -- stopping, errors, the rate limiter ----------------------------------------------------------


def test_close_stops_the_worker_and_ends_iteration() -> None:
    buf = ReplayBuffer(20)
    fill(buf, 10)
    batches = buf.prefetch(4, 2)
    (thread,) = set(worker_threads())
    next(batches)
    batches.close()
    assert not thread.is_alive() and batches.closed
    with pytest.raises(StopIteration):
        next(batches)
    batches.close()  # again: nothing to do
    with buf.prefetch(4) as other:
        assert len(list(zip(range(3), other, strict=False))) == 3
    assert other.closed


def test_a_dropped_prefetcher_stops_its_thread_when_collected() -> None:
    buf = ReplayBuffer(20)
    fill(buf, 10)
    batches = buf.prefetch(4, 3)
    next(batches)
    (thread,) = set(worker_threads())
    del batches
    gc.collect()
    thread.join(HANG)
    assert not thread.is_alive()
    buf.sample(4)  # the buffer goes on


def test_close_from_another_thread_wakes_a_waiting_next() -> None:
    buf = ReplayBuffer(20)
    fill(buf, 10)
    gated = Gated(BufferPlan(buf, 4, "sample", {}, None), hold_hints=True)
    batches = Prefetcher(gated, 1)  # job 0 drawn; the worker holds it, in its hint
    outcome: list[str] = []

    def consume() -> None:
        try:
            next(batches)  # draws job 1 ahead, then waits for job 0
            outcome.append("batch")
        except StopIteration:
            outcome.append("stopped")

    gated.hinting.acquire()  # the worker took job 0 and is held in its hint
    consumer = threading.Thread(target=consume)
    consumer.start()
    while batches._queue.qsize() < 1:  # job 1 queued behind the held job 0
        threading.Event().wait(0.001)
    closer = threading.Thread(target=batches.close)
    closer.start()
    while batches._queue.qsize() < 2:  # close() queued the stop behind job 1
        threading.Event().wait(0.001)
    gated.hints.release(2)  # type: ignore[union-attr]
    try:
        closer.join(HANG)
        consumer.join(HANG)
    finally:
        gated.release(2)  # were a gather reached, it must not hold the worker for ever
    assert not closer.is_alive() and not consumer.is_alive()
    # The worker met the stop before gathering job 0: close() gave it up, next() stopped.
    assert outcome == ["stopped"] and gated.count == 0


def test_a_workers_exception_is_raised_by_next_and_iteration_goes_on() -> None:
    buf = ReplayBuffer(20, random_seed=1)
    ref = ReplayBuffer(20, random_seed=1)
    fill(buf, 15)
    fill(ref, 15)
    gated = Gated(BufferPlan(buf, 4, "sample", {}, None))
    gated.fail = {1}
    gated.release(100)
    with Prefetcher(gated, 2) as batches:
        _, idx = next(batches)
        np.testing.assert_array_equal(idx, ref.sample(4)[1])
        with pytest.raises(RuntimeError, match="gather 1 failed"):
            next(batches)
        ref.sample(4)  # the failed batch's draw
        _, idx = next(batches)
        np.testing.assert_array_equal(idx, ref.sample(4)[1])


def test_a_real_gather_error_reaches_the_consumer() -> None:
    calls = {"n": 0}

    def reward(achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
        calls["n"] += 1
        if calls["n"] == 2:
            raise ArithmeticError("the reward function broke")
        return np.zeros(len(achieved))

    buf = HERReplayBuffer(50, reward, horizon=4, future_k=8.0)
    # Ten episodes: a batch of 16 relabels (so calls the function) unless it comes from
    # one episode alone, which has odds 10 * 0.1**16.
    for t in range(40):
        goal = {"observation": [t], "achieved_goal": [t], "desired_goal": [0]}
        buf.add(
            Batch(obs=goal, act=0, rew=0.0, terminated=t % 4 == 3, truncated=False, obs_next=goal)
        )
    with buf.prefetch(16, 1) as batches:
        next(batches)
        with pytest.raises(ArithmeticError, match="broke"):
            next(batches)
        next(batches)


def test_draw_errors_are_raised_by_next_and_change_nothing() -> None:
    buf = ReplayBuffer(20, random_seed=2)
    ref = ReplayBuffer(20, random_seed=2)
    with buf.prefetch(4, 2, method="sample_nstep", n_step=2, gamma=0.9) as batches:
        with pytest.raises(ValueError, match="holds no transitions"):
            next(batches)
        fill(buf, 12)
        fill(ref, 12)
        _, idx = next(batches)  # drawn now; the next ones are drawn ahead again
        np.testing.assert_array_equal(idx, ref.sample_nstep(4, 2, 0.9)[1])
    seq = ReplayBuffer(20)
    for t in range(6):
        seq.add(Batch(obs=t, act=0, rew=0.0, terminated=t % 2 == 1, truncated=False))
    with seq.prefetch(2, 2, method="sample_sequences", length=4, pad=False) as batches:
        with pytest.raises(ValueError, match="4 steps left"):
            next(batches)


def test_the_rate_limiter_admits_each_batch_when_drawn_and_next_times_out() -> None:
    buf = ReplayBuffer(50, rate_limiter=MinSize(10))
    fill(buf, 5)
    with buf.prefetch(4, 3, timeout=0.01) as batches:  # made at once: drawing ahead never waits
        with pytest.raises(TimeoutError, match="min_size_to_sample"):
            next(batches)
        with pytest.raises(TimeoutError):
            next(batches)  # still usable, still nothing to sample
        limiter = buf.rate_limiter
        assert limiter is not None
        assert limiter.samples == 0 and limiter.sample_timeouts == 2
        fill(buf, 5, seed=1)
        next(batches)
        # The one handed out (drawn at next) and three drawn ahead.
        assert limiter.samples == 4 * 4
        assert limiter.sample_timeouts == 2


def test_a_ratio_limiter_holds_the_prefetcher_to_its_rate() -> None:
    limiter = SampleToInsertRatio(samples_per_insert=1.0, min_size_to_sample=4, error_buffer=100.0)
    buf = ReplayBuffer(200, rate_limiter=limiter)
    fill(buf, 20)
    with buf.prefetch(4, 2, timeout=0.01) as batches:
        handed = 0
        while True:
            try:
                next(batches)
            except TimeoutError:
                break
            handed += 1
            assert handed < 100, "the limiter never held the learner back"
        # The diff stays within the band, draws ahead included (each within one call).
        assert limiter.diff >= limiter.min_diff - 3
        fill(buf, 8, seed=2)  # earns 8 more samples: two more batches
        next(batches)


def test_prefetch_refuses_bad_arguments_before_starting_anything() -> None:
    buf = ReplayBuffer(10)
    before = threading.active_count()
    with pytest.raises(ValueError, match="batch_size >= 1"):
        buf.prefetch(0)
    with pytest.raises(TypeError, match="batch_size must be an int"):
        buf.prefetch(None)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="depth must be >= 1"):
        buf.prefetch(4, 0)
    with pytest.raises(TypeError, match="depth must be an int"):
        buf.prefetch(4, 2.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="method must be one of"):
        buf.prefetch(4, method="iter_batches")
    with pytest.raises(TypeError, match="needs the arguments \\['gamma'\\]"):
        buf.prefetch(4, method="sample_nstep", n_step=3)
    with pytest.raises(TypeError, match="takes no arguments \\['n_step'\\]"):
        buf.prefetch(4, n_step=3)
    with pytest.raises(ValueError, match="gamma must lie in"):
        buf.prefetch(4, method="sample_nstep", n_step=3, gamma=2.0)
    with pytest.raises(ValueError, match="burn_in"):
        buf.prefetch(4, method="sample_sequences", length=3, burn_in=3)
    with pytest.raises(ValueError, match="timeout"):
        buf.prefetch(4, timeout=-1)
    her = HERReplayBuffer(10, lambda a, d: np.zeros(len(a)), horizon=3)
    with pytest.raises(NotImplementedError, match="transforms"):
        her.prefetch(4, method="sample_nstep", n_step=2, gamma=0.9)
    mix = MixedReplay({"a": buf}, {"a": 1})
    with pytest.raises(ValueError, match="batch_size >= 1"):
        mix.prefetch(-1)
    assert threading.active_count() == before


# -- read-ahead ----------------------------------------------------------------------------------


def test_row_runs_cover_each_slots_rows_merged() -> None:
    lo, hi = readahead.row_runs(np.array([9, 2, 3, 30, 2]), before=1, after=2, total=32)
    assert lo.tolist() == [1, 8, 29] and hi.tolist() == [6, 12, 32]
    lo, hi = readahead.row_runs(np.array([], dtype=np.int64), 0, 1, 10)
    assert lo.size == hi.size == 0


def test_page_runs_are_aligned_and_merge_shared_pages() -> None:
    page = readahead.PAGE
    base = 10 * page
    starts, lengths = readahead.page_runs(base, 8, np.array([0, 10]), np.array([2, 11]))
    assert starts.tolist() == [base] and lengths.tolist() == [page]  # both in page 10
    rows = page // 2  # two rows per page
    starts, lengths = readahead.page_runs(base, rows, np.array([1, 9]), np.array([3, 10]))
    assert starts.tolist() == [base, base + 4 * page]
    assert lengths.tolist() == [2 * page, page]
    assert all(s % page == 0 and n % page == 0 for s, n in zip(starts, lengths, strict=True))


def test_will_need_hints_a_memory_mapped_buffers_columns_and_changes_nothing(tmp_path: Any) -> None:
    buf = ReplayBuffer(500, storage="memmap", path=str(tmp_path / "hinted"))
    try:
        fill(buf, 400, frame=(84, 84))
        before = buf.state_dict()
        lo, hi = readahead.row_runs(np.array([5, 200, 390]), 0, 1, buf.maxsize)
        issued = readahead.will_need((col for _, col in buf._storage.leaves()), lo, hi)
        if readahead.advisor() is not None:
            assert issued >= 3 * 2  # obs and obs_next: one run per row range at least
        assert_states_equal(buf.state_dict(), before)
    finally:
        buf.close()
