"""Rate limiters (``replaybuf.limiter``): Reverb's rules, waits, timeouts, threads and processes.

The single-thread tests drive a limiter with ``timeout=0`` calls and
``can_sample``/``can_insert``, and check each step against the rule written
out in :func:`_allowed` (Reverb's, with the first-row admission of a call of
many rows). The thread tests run a writer and a sampler for real; the process
test shares one ``storage="shared"`` buffer between processes.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import pickle
import re
import tempfile
import threading
import time
from typing import Any

import numpy as np
import pytest

import replaybuf
from replaybuf import (
    Batch,
    CachedReplayBuffer,
    ComposedReplayBuffer,
    MinSize,
    PrioritizedVectorReplayBuffer,
    RateLimiter,
    ReplayBuffer,
    ReplayBufferManager,
    SampleToInsertRatio,
    VectorReplayBuffer,
)


def _row(t: int, done: bool = False) -> Batch:
    return Batch(obs=float(t), act=0, rew=1.0, terminated=done, truncated=False)


def _rows(ts: np.ndarray) -> Batch:
    n = len(ts)
    return Batch(
        obs=ts.astype(float),
        act=np.zeros(n, dtype=np.int64),
        rew=np.ones(n),
        terminated=np.zeros(n, dtype=bool),
        truncated=np.zeros(n, dtype=bool),
    )


def _allowed(limiter: RateLimiter, size: int) -> tuple[bool, bool]:
    """``(sample allowed, add allowed)`` by the rule, from the limiter's own counts."""
    stats = limiter.stats()
    diff = stats["earned"] - stats["samples"]
    sample = size >= stats["min_size_to_sample"] and diff - 1 >= stats["min_diff"]
    insert = size + 1 <= stats["min_size_to_sample"] or (
        diff + stats["samples_per_insert"] <= stats["max_diff"]
    )
    return bool(sample), bool(insert)


# -- settings ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "error", "words"),
    [
        ((0.0, 10, 5.0), ValueError, "samples_per_insert"),
        ((math.nan, 10, 5.0), ValueError, "samples_per_insert"),
        (("2", 10, 5.0), TypeError, "samples_per_insert"),
        ((1.0, 0, 5.0), ValueError, "min_size_to_sample"),
        ((1.0, 2.5, 5.0), TypeError, "min_size_to_sample"),
        ((1.0, True, 5.0), TypeError, "min_size_to_sample"),
        ((4.0, 10, 3.0), ValueError, "2 * max(1, samples_per_insert)"),
        ((1.0, 10, (11.0, 20.0)), ValueError, "no sample would ever be allowed"),
        ((1.0, 10, (0.0, 1.0)), ValueError, "at least"),
        ((1.0, 10, (0.0, 1.0, 2.0)), ValueError, "(min_diff, max_diff)"),
        ((1.0, 10, math.inf), ValueError, "finite"),
    ],
)
def test_bad_settings_are_refused_naming_them(args: tuple, error: type, words: str) -> None:
    with pytest.raises(error, match=re.escape(words)):
        SampleToInsertRatio(*args)


def test_min_size_settings_and_the_base_class() -> None:
    with pytest.raises(ValueError, match="n must be >= 1"):
        MinSize(0)
    with pytest.raises(TypeError, match="abstract"):
        RateLimiter()
    limiter = MinSize(5)
    limiter.min_size_to_sample = 3  # the same setting as n
    assert limiter.n == 3
    with pytest.raises(AttributeError, match="no setting 'samples_per_insert'"):
        limiter.samples_per_insert = 2.0  # type: ignore[attr-defined]
    with pytest.raises(TypeError, match="not both"):
        limiter.set(n=2, min_size_to_sample=2)


def test_a_scalar_error_buffer_is_a_band_around_the_offset() -> None:
    limiter = SampleToInsertRatio(2.0, 10, error_buffer=3.0)
    assert (limiter.min_diff, limiter.max_diff) == (2.0 * 10 - 3.0, 2.0 * 10 + 3.0)
    ranged = SampleToInsertRatio(2.0, 10, error_buffer=(-5.0, 40.0))
    assert ranged.error_buffer == (-5.0, 40.0)
    assert (ranged.min_diff, ranged.max_diff) == (-5.0, 40.0)


def test_a_failed_setting_change_changes_nothing() -> None:
    buf = ReplayBuffer(20, rate_limiter=SampleToInsertRatio(2.0, 5, 4.0))
    limiter = buf.rate_limiter
    assert limiter is not None
    before = limiter.stats()
    with pytest.raises(ValueError, match="2 \\* max"):
        limiter.set(samples_per_insert=8.0)  # the band (+-4) is narrower than 2 * 8
    with pytest.raises(ValueError, match="more than the buffer holds"):
        limiter.min_size_to_sample = 21
    with pytest.raises(TypeError, match="no settings \\['ratio'\\]"):
        limiter.set(ratio=1.0)
    assert limiter.stats() == before


# -- binding -----------------------------------------------------------------------------------


def test_the_limiter_given_is_the_buffers_and_serves_only_one() -> None:
    limiter = SampleToInsertRatio(1.0, 2, 2.0)
    buf = ReplayBuffer(10, rate_limiter=limiter)
    assert buf.rate_limiter is limiter and limiter.bound
    with pytest.raises(ValueError, match="already limits another buffer"):
        ReplayBuffer(10, rate_limiter=limiter)
    with pytest.raises(TypeError, match="rate_limiter must be"):
        ReplayBuffer(10, rate_limiter=object())  # type: ignore[arg-type]
    assert ReplayBuffer(10).rate_limiter is None


def test_a_limiter_that_cannot_fit_is_refused_and_stays_free() -> None:
    limiter = MinSize(50)
    with pytest.raises(ValueError, match="min_size_to_sample = 50 is more than the buffer holds"):
        ReplayBuffer(20, rate_limiter=limiter)
    assert not limiter.bound
    assert ReplayBuffer(50, rate_limiter=limiter).rate_limiter is limiter


def test_every_face_takes_a_limiter() -> None:
    def fn(achieved: Any, desired: Any) -> np.ndarray:
        return np.zeros(len(achieved))

    faces = [
        ReplayBuffer(8, rate_limiter=MinSize(1)),
        VectorReplayBuffer(8, 2, rate_limiter=MinSize(1)),
        replaybuf.PrioritizedReplayBuffer(8, 0.6, 0.4, rate_limiter=MinSize(1)),
        PrioritizedVectorReplayBuffer(8, 2, 0.6, 0.4, rate_limiter=MinSize(1)),
        replaybuf.HERReplayBuffer(8, fn, horizon=3, rate_limiter=MinSize(1)),
        replaybuf.HERVectorReplayBuffer(8, 2, fn, horizon=3, rate_limiter=MinSize(1)),
        ReplayBufferManager([ReplayBuffer(4), ReplayBuffer(4)], rate_limiter=MinSize(1)),
        replaybuf.PrioritizedReplayBufferManager(
            [replaybuf.PrioritizedReplayBuffer(4, 0.6, 0.4)] * 2, rate_limiter=MinSize(1)
        ),
        replaybuf.HERReplayBufferManager(
            [replaybuf.HERReplayBuffer(4, fn, horizon=3)] * 2, rate_limiter=MinSize(1)
        ),
        CachedReplayBuffer(ReplayBuffer(8), 2, 4, rate_limiter=MinSize(1)),
        ComposedReplayBuffer([4, 4], rate_limiter=MinSize(1)),
    ]
    for buf in faces:
        assert isinstance(buf.rate_limiter, MinSize), type(buf).__name__


def test_lane_buffers_with_limiters_are_refused() -> None:
    with pytest.raises(ValueError, match="buffer_list\\[1\\] has a rate limiter"):
        ReplayBufferManager([ReplayBuffer(4), ReplayBuffer(4, rate_limiter=MinSize(1))])
    with pytest.raises(ValueError, match="main_buffer has a rate limiter"):
        CachedReplayBuffer(ReplayBuffer(8, rate_limiter=MinSize(1)), 2, 4)


# -- the rule, step by step ----------------------------------------------------------------------


def test_reverbs_rule_step_by_step() -> None:
    # samples_per_insert 2, min size 3, error buffer 2: the band is [4, 8] around 6.
    limiter = SampleToInsertRatio(2.0, 3, error_buffer=2.0)
    buf = ReplayBuffer(100, rate_limiter=limiter)
    assert (limiter.can_sample(), limiter.can_insert()) == (False, True)
    with pytest.raises(TimeoutError, match="min_size_to_sample is 3"):
        buf.sample(1, timeout=0)
    for t in range(4):  # three fill the minimum size, the fourth takes the diff to 8
        buf.add(_row(t), timeout=0)
    assert (limiter.inserts, limiter.diff) == (4, 8.0)
    with pytest.raises(TimeoutError, match="waits for 2 more sampled rows"):
        buf.add(_row(4), timeout=0)
    assert len(buf) == 4 and limiter.insert_timeouts == 1
    buf.sample(1, timeout=0)
    assert (limiter.can_sample(), limiter.can_insert()) == (True, False)
    buf.sample(2, timeout=0)
    assert limiter.diff == 5.0 and limiter.can_insert()
    buf.sample(1, timeout=0)  # the diff reaches the band's lower end
    assert limiter.diff == 4.0 and not limiter.can_sample()
    with pytest.raises(TimeoutError, match="waits for 1 more added rows"):
        buf.sample(1, timeout=0)
    assert limiter.samples == 4


def test_a_call_of_many_rows_goes_in_on_its_first_row() -> None:
    limiter = SampleToInsertRatio(1.0, 4, error_buffer=2.0)  # band [2, 6]
    buf = VectorReplayBuffer(64, 4, rate_limiter=limiter)
    buf.add(_rows(np.arange(4)), timeout=0)  # fills the minimum size: diff 4
    buf.add(_rows(np.arange(4, 8)), timeout=0)  # its first row fits (5 <= 6): diff 8
    assert limiter.diff == 8.0 and limiter.max_diff == 6.0
    assert limiter.diff <= limiter.max_diff + limiter.samples_per_insert * 3
    assert not limiter.can_insert()
    buf.sample(16, timeout=0)  # first row fits (7 >= 2): all 16 counted
    assert limiter.samples == 16 and limiter.diff == -8.0
    assert limiter.diff >= limiter.min_diff - 15
    assert (limiter.can_sample(), limiter.can_insert()) == (False, True)


def test_random_single_thread_runs_follow_the_rule() -> None:
    rng = np.random.default_rng(3)
    for trial in range(20):
        spi = float(rng.choice([0.5, 1.0, 2.0, 3.0]))
        min_size = int(rng.integers(1, 20))
        eb = float(max(1.0, spi) + rng.integers(0, 10))
        limiter = SampleToInsertRatio(spi, min_size, eb)
        buf = VectorReplayBuffer(400, 4, rate_limiter=limiter)
        for _ in range(150):
            size = len(buf)
            may_sample, may_insert = _allowed(limiter, size)
            before = limiter.stats()
            if rng.random() < 0.5:
                rows = int(rng.integers(1, 5))
                ids = rng.choice(4, size=rows, replace=False)
                try:
                    buf.add(_rows(np.arange(rows)), buffer_ids=ids, timeout=0)
                    assert may_insert, (trial, before)
                    assert limiter.inserts == before["inserts"] + rows
                    assert limiter.stats()["earned"] == before["earned"] + spi * rows
                except TimeoutError:
                    assert not may_insert, (trial, before)
                    assert len(buf) == size and limiter.inserts == before["inserts"]
            else:
                batch = int(rng.integers(1, 6))
                try:
                    _, idx = buf.sample(batch, timeout=0)
                    assert may_sample, (trial, before)
                    assert len(idx) == batch and limiter.samples == before["samples"] + batch
                except TimeoutError:
                    assert not may_sample, (trial, before)
                    assert limiter.samples == before["samples"]


# -- what is counted -------------------------------------------------------------------------------


def _ready_buffer() -> tuple[ReplayBuffer, RateLimiter]:
    limiter = MinSize(3)
    buf = ReplayBuffer(50, rate_limiter=limiter)
    for t in range(6):
        buf.add(_row(t, done=t % 3 == 2))
    return buf, limiter


def test_every_sampling_call_counts_the_rows_it_returns() -> None:
    buf, limiter = _ready_buffer()
    buf.sample_indices(5)
    assert limiter.samples == 5
    buf.sample_nstep(4, n_step=2, gamma=0.9)
    assert limiter.samples == 9
    seq, _ = buf.sample_sequences(3, length=2)
    assert seq.obs.shape == (3, 2) and limiter.samples == 12  # a sequence is one sample
    buf.sample(0)  # every stored transition
    buf.sample(None)
    assert limiter.samples == 12 + 2 * len(buf)
    buf.sample(-1)  # none
    buf.sample_sequences(0, length=2)
    assert limiter.samples == 12 + 2 * len(buf)


def test_what_a_limiter_does_not_hold_back() -> None:
    buf = ReplayBuffer(50, rate_limiter=MinSize(10))
    for t in range(4):
        buf.add(_row(t))
    limiter = buf.rate_limiter
    assert limiter is not None and not limiter.can_sample()
    # Nothing sampled: nothing to wait for.
    assert len(buf.sample(-1, timeout=0)[1]) == 0
    assert len(buf.sample_sequences(0, length=2, timeout=0)[1]) == 0
    # Epochs and lane views are not limited (nor counted).
    assert sorted(int(i) for _, idx in buf.iter_batches(2) for i in idx) == [0, 1, 2, 3]
    assert len(buf.buffers[0].sample(3, timeout=0)[1]) == 3
    assert limiter.samples == 0 and limiter.sample_timeouts == 0


def test_reset_counts_again_and_keeps_the_waiting_statistics() -> None:
    buf, limiter = _ready_buffer()
    buf.sample(4)
    buf.reset()
    with pytest.raises(TimeoutError):
        buf.sample(1, timeout=0)
    assert (limiter.inserts, limiter.samples, limiter.sample_timeouts) == (0, 0, 1)
    buf.reset()
    assert limiter.sample_timeouts == 1 and limiter.sample_waits == 1


def test_stats_agree_with_the_properties() -> None:
    limiter = SampleToInsertRatio(2.0, 2, 3.0)
    buf = ReplayBuffer(20, rate_limiter=limiter)
    for t in range(3):
        buf.add(_row(t))
    buf.sample(3)
    stats = limiter.stats()
    for name in ("inserts", "samples", "insert_waits", "sample_waits", "min_size_to_sample"):
        assert stats[name] == getattr(limiter, name), name
    assert stats["diff"] == limiter.diff == 2.0 * 3 - 3
    assert stats["kind"] == "SampleToInsertRatio"
    assert repr(limiter) == (
        "SampleToInsertRatio(samples_per_insert=2.0, min_size_to_sample=2, error_buffer=3.0)"
    )


# -- timeouts ------------------------------------------------------------------------------------


def test_a_timed_out_sample_changes_nothing() -> None:
    limiter = SampleToInsertRatio(1.0, 2, 2.0)
    buf = ReplayBuffer(20, rate_limiter=limiter)
    twin = ReplayBuffer(20)
    for t in range(3):
        buf.add(_row(t))
        twin.add(_row(t))
    buf.sample(3)  # the diff reaches the band's lower end, 0
    twin.sample(3)
    state = buf.state_dict()
    start = time.monotonic()
    with pytest.raises(TimeoutError, match=r"no sample allowed in .*: sampling is ahead") as err:
        buf.sample(4, timeout=0.05)
    assert time.monotonic() - start >= 0.05
    assert "3 rows sampled for 3 added" in str(err.value)
    after = buf.state_dict()
    np.testing.assert_equal(after["rng"], state["rng"])
    assert limiter.samples == 3 and limiter.sample_timeouts == 1
    assert limiter.sample_wait_seconds >= 0.05
    # The generator did not move: the next sample is the one the twin draws.
    buf.add(_row(3))
    twin.add(_row(3))
    np.testing.assert_array_equal(buf.sample(2)[1], twin.sample(2)[1])


def test_a_timed_out_add_changes_nothing() -> None:
    limiter = SampleToInsertRatio(1.0, 2, 2.0)  # band [0, 4]
    buf = ReplayBuffer(20, rate_limiter=limiter)
    for t in range(4):
        buf.add(_row(t))
    state = buf.state_dict()
    with pytest.raises(TimeoutError, match="no add allowed"):
        buf.add(_row(99), timeout=0.02)
    after = buf.state_dict()
    assert len(buf) == 4 and limiter.inserts == 4 and limiter.insert_timeouts == 1
    np.testing.assert_equal(after["data"], state["data"])
    np.testing.assert_equal(after["lanes"], state["lanes"])


@pytest.mark.parametrize("limiter", [None, MinSize(1)])
def test_bad_timeouts_are_refused_before_anything_is_done(limiter: RateLimiter | None) -> None:
    buf = ReplayBuffer(10, rate_limiter=limiter)
    buf.add(_row(0))
    for bad, error in ((-1.0, ValueError), (math.nan, ValueError), ("1", TypeError)):
        with pytest.raises(error, match="timeout"):
            buf.add(_row(1), timeout=bad)
        with pytest.raises(error, match="timeout"):
            buf.sample(1, timeout=bad)
    assert len(buf) == 1
    assert limiter is None or (limiter.inserts, limiter.samples) == (1, 0)


# -- waiting threads -------------------------------------------------------------------------------


def _in_thread(call: Any) -> tuple[threading.Thread, dict[str, Any]]:
    out: dict[str, Any] = {}

    def run() -> None:
        try:
            out["value"] = call()
        except BaseException as exc:  # reported by the test
            out["error"] = exc

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread, out


# Bounds on what would otherwise be a hang; a loaded machine may take seconds for a step.
HANG = 300.0


def _wait_until_waiting(limiter: RateLimiter, thread: threading.Thread) -> None:
    """Return once ``thread``'s call waits in ``limiter`` (it counts itself in ``_waiters``)."""
    deadline = time.monotonic() + HANG
    while limiter._waiters == 0 and thread.is_alive() and time.monotonic() < deadline:
        time.sleep(0.001)
    assert limiter._waiters > 0, "the call did not wait"


def test_lowering_min_size_unblocks_a_waiting_sample() -> None:
    limiter = MinSize(5)
    buf = ReplayBuffer(20, rate_limiter=limiter)
    for t in range(2):
        buf.add(_row(t))
    thread, out = _in_thread(lambda: buf.sample(3, timeout=HANG))
    _wait_until_waiting(limiter, thread)
    limiter.n = 2
    thread.join(HANG)
    assert not thread.is_alive() and "error" not in out
    assert len(out["value"][1]) == 3 and limiter.sample_waits == 1


def test_widening_the_error_buffer_unblocks_a_waiting_add() -> None:
    limiter = SampleToInsertRatio(1.0, 2, 2.0)  # band [0, 4]
    buf = ReplayBuffer(20, rate_limiter=limiter)
    for t in range(4):
        buf.add(_row(t))
    thread, out = _in_thread(lambda: buf.add(_row(4)))
    _wait_until_waiting(limiter, thread)
    limiter.error_buffer = 3.0
    thread.join(HANG)
    assert not thread.is_alive() and "error" not in out
    assert len(buf) == 5 and limiter.insert_waits == 1


def test_a_waiting_sample_goes_when_another_thread_adds() -> None:
    limiter = SampleToInsertRatio(1.0, 2, 2.0)
    buf = ReplayBuffer(20, rate_limiter=limiter)
    thread, out = _in_thread(lambda: buf.sample(1, timeout=HANG))
    _wait_until_waiting(limiter, thread)
    buf.add(_row(0))
    time.sleep(0.02)
    assert thread.is_alive()  # one row is not the minimum size
    buf.add(_row(1))
    thread.join(HANG)
    assert "error" not in out and limiter.sample_waits == 1
    assert 0 < limiter.sample_wait_seconds < HANG


def test_changing_the_ratio_applies_to_the_rows_added_after() -> None:
    limiter = SampleToInsertRatio(1.0, 2, 4.0)
    buf = ReplayBuffer(50, rate_limiter=limiter)
    for t in range(4):
        buf.add(_row(t))
    assert limiter.diff == 4.0
    limiter.samples_per_insert = 3.0
    assert limiter.diff == 4.0  # what was earned stays
    assert (limiter.min_diff, limiter.max_diff) == (2.0 - 4.0, 2.0 + 4.0)  # the band stays
    buf.sample(5)
    buf.add(_row(4))
    assert limiter.diff == 4.0 - 5 + 3.0


def test_a_writer_and_a_sampler_hold_the_ratio() -> None:
    spi, min_size, eb, batch, rows = 4.0, 20, 16.0, 8, 4
    limiter = SampleToInsertRatio(spi, min_size, eb)
    buf = VectorReplayBuffer(2000, rows, rate_limiter=limiter)
    seen: list[dict[str, Any]] = []
    done = threading.Event()
    errors: list[BaseException] = []

    def write() -> None:
        try:
            for k in range(100):
                buf.add(_rows(np.arange(k * rows, (k + 1) * rows)), timeout=HANG)
                seen.append(limiter.stats())
        except BaseException as exc:  # reported by the test
            errors.append(exc)
        finally:
            done.set()  # the learner stops whatever happened here

    def learn() -> None:
        while True:
            try:
                buf.sample(batch, timeout=0.2)
            except TimeoutError:
                if done.is_set():
                    return
                continue
            seen.append(limiter.stats())

    writer = threading.Thread(target=write, daemon=True)
    writer.start()
    # The learner starts once the writer is held back, so the writer waited at least once
    # whatever the scheduler does after.
    _wait_until_waiting(limiter, writer)
    learner = threading.Thread(target=learn, daemon=True)
    learner.start()
    for thread in (writer, learner):
        thread.join(HANG)
    assert not errors, errors
    assert not any(thread.is_alive() for thread in (writer, learner))
    assert limiter.inserts == 400
    # Past the minimum size the diff never left the band by more than one call.
    for stats in seen:
        if stats["inserts"] >= min_size:
            diff = stats["diff"]
            assert limiter.min_diff - (batch - 1) <= diff <= limiter.max_diff + spi * (rows - 1)
    # At the end the learner took what the ratio allows (it stopped when nothing more was).
    final = limiter.stats()
    assert final["diff"] - 1 < limiter.min_diff
    assert abs(final["samples"] - spi * limiter.inserts) <= eb + batch + spi * min_size
    assert final["insert_waits"] > 0


# -- copies and files ------------------------------------------------------------------------


def test_a_limiter_is_not_pickled_with_its_buffer_and_copies_unbound() -> None:
    limiter = SampleToInsertRatio(2.0, 3, 4.0)
    buf = ReplayBuffer(10, rate_limiter=limiter)
    for t in range(3):
        buf.add(_row(t))
    copy = pickle.loads(pickle.dumps(buf))
    assert copy.rate_limiter is None and len(copy) == 3
    limiter.samples_per_insert = 3.0
    spec = pickle.loads(pickle.dumps(limiter))
    assert not spec.bound and repr(spec) == repr(limiter) and spec.inserts == 0


def test_load_hdf5_binds_a_limiter_whose_rows_count() -> None:
    pytest.importorskip("h5py")
    buf = ReplayBuffer(30)
    for t in range(12):
        buf.add(_row(t))
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "buf.h5")
        buf.save_hdf5(path)
        limiter = SampleToInsertRatio(2.0, 10, 4.0)
        loaded = ReplayBuffer.load_hdf5(path, rate_limiter=limiter)
        with pytest.raises(TypeError, match="rate_limiter must be"):
            ReplayBuffer.load_hdf5(path, rate_limiter="fast")  # type: ignore[arg-type]
    assert loaded.rate_limiter is limiter and len(loaded) == 12
    # The stored rows filled the minimum size: both sides may go on at once.
    assert limiter.can_sample() and limiter.can_insert()
    assert (limiter.inserts, limiter.diff) == (0, 2.0 * 10)


def test_a_memory_mapped_buffer_keeps_its_limiter() -> None:
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "buf")
        limiter = SampleToInsertRatio(2.0, 3, 4.0)
        buf = ReplayBuffer(50, storage="memmap", path=path, rate_limiter=limiter)
        for t in range(5):
            buf.add(_row(t))
        buf.sample(2)
        expected = limiter.stats()
        buf.close()
        again = ReplayBuffer.open(path)
        try:
            kept = again.rate_limiter
            assert isinstance(kept, SampleToInsertRatio) and kept is not limiter
            assert kept.stats() == expected and (kept.inserts, kept.samples) == (5, 2)
            assert repr(kept) == repr(limiter)
            with pytest.raises(ValueError, match="already has a rate limiter"):
                again._bind_limiter(MinSize(1))
            kept.samples_per_insert = 1.0  # a setting written there stays
        finally:
            again.close()
        reopened = ReplayBuffer.open(path)
        try:
            assert reopened.rate_limiter is not None
            assert reopened.rate_limiter.samples_per_insert == 1.0
        finally:
            reopened.close()


def test_a_second_limiter_for_one_buffer_is_refused() -> None:
    buf = ReplayBuffer(10, rate_limiter=MinSize(1))
    with pytest.raises(ValueError, match="already has a rate limiter"):
        buf._bind_limiter(MinSize(2))


def test_the_tianshou_faces_pass_the_timeout() -> None:
    pytest.importorskip("tianshou")
    from replaybuf.tianshou import ReplayBuffer as TianshouReplayBuffer

    buf = TianshouReplayBuffer(10, rate_limiter=MinSize(2))
    buf.add(_row(0), timeout=0)
    with pytest.raises(TimeoutError):
        buf.sample(1, timeout=0)


# -- processes -------------------------------------------------------------------------------


def _writer_process(path: str, first: int, count: int) -> None:
    buf = ReplayBuffer.open(path)
    try:
        for t in range(first, first + count):
            buf.add(_row(t), timeout=HANG)
    finally:
        buf.close()


def _sampler_process(path: str, batch: int, total: int) -> None:
    """Samples until every row of the writers is in and the ratio allows no more."""
    buf = ReplayBuffer.open(path)
    limiter = buf.rate_limiter
    assert limiter is not None, "the reopened buffer lost its limiter"
    deadline = time.monotonic() + HANG
    try:
        while time.monotonic() < deadline:
            try:
                buf.sample(batch, timeout=0.05)
            except TimeoutError:
                if limiter.inserts >= total:
                    return
        raise SystemExit("the writers did not finish")
    finally:
        buf.close()


def test_two_writer_processes_and_a_sampler_process_hold_the_ratio() -> None:
    spi, min_size, eb, batch = 2.0, 20, 8.0, 4
    limiter = SampleToInsertRatio(spi, min_size, eb)
    buf = ReplayBuffer(1000, storage="shared", rate_limiter=limiter)
    path = buf.path
    context = multiprocessing.get_context("spawn")
    procs = [
        context.Process(target=_writer_process, args=(path, 0, 150)),
        context.Process(target=_writer_process, args=(path, 1000, 150)),
        context.Process(target=_sampler_process, args=(path, batch, 300)),
    ]
    try:
        deadline = time.monotonic() + HANG
        for proc in procs[:2]:
            proc.start()
        # The sampler starts once the writers are held back (past the minimum size, at
        # the top of the band), so they waited at least once whatever the scheduler does.
        while len(buf) < min_size or limiter.can_insert():
            assert all(p.is_alive() for p in procs[:2]), [p.exitcode for p in procs[:2]]
            assert time.monotonic() < deadline, "the writers did not fill the band"
            time.sleep(0.005)
        procs[2].start()
        for proc in procs:
            proc.join(max(0.0, deadline - time.monotonic()))
        assert [proc.exitcode for proc in procs] == [0, 0, 0]
        stats = limiter.stats()
        assert stats["inserts"] == 300 and len(buf) == 300
        # The sampler process sampled what the ratio allows, no more.
        assert limiter.min_diff - batch <= stats["diff"] < limiter.min_diff + 1
        assert stats["insert_waits"] > 0 and stats["sample_waits"] > 0
    finally:
        for proc in procs:
            if proc.is_alive():
                proc.kill()
                proc.join()
        buf.close()
