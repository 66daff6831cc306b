"""Shared buffers: writer processes (fork and spawn), a learner, a killed writer, /dev/shm."""

from __future__ import annotations

import multiprocessing as mp
import os
import pickle
import signal
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Callable

import numpy as np
import pytest

from _file_workers import EPISODE, add_count, add_forever, check_whole, row
from replaybuf import Batch, PrioritizedVectorReplayBuffer, ReplayBuffer, VectorReplayBuffer
from replaybuf.buffer.filebacked import RecoveryWarning


def _rows_are_whole(batch: Batch) -> None:
    """A sampled batch holds no torn row: every column agrees with the row's counter."""
    k = batch.act
    np.testing.assert_array_equal(batch.obs[:, 0], k)
    np.testing.assert_array_equal(batch.obs[:, -1], k)
    np.testing.assert_array_equal(batch.obs_next[:, 0], k + 1)
    np.testing.assert_array_equal(batch.rew, k)
    np.testing.assert_array_equal(batch.terminated, k % EPISODE == EPISODE - 1)


# A hang, not slowness, is what these bound: spawned writers import numpy and numba first.
HANG = 300.0


def _wait_for(what: str, predicate: Callable[[], bool], seconds: float = HANG) -> None:
    """Poll ``predicate`` until it holds; fail naming ``what`` after ``seconds`` (a hang)."""
    deadline = time.monotonic() + seconds
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.005)


@pytest.mark.parametrize("method", ["fork", "spawn"])
def test_writer_processes_and_a_learner_share_one_prioritized_buffer(method: str) -> None:
    count = 300
    buf = PrioritizedVectorReplayBuffer(3 * 200, 3, alpha=0.6, beta=0.4, storage="shared")
    folder = buf.path
    assert folder is not None and os.path.isdir(folder)
    ctx = mp.get_context(method)
    writers = [ctx.Process(target=add_count, args=(buf, lane, count)) for lane in (1, 2)]
    try:
        for w in writers:
            w.start()
        buf.add(Batch(**row(0, 0, 1)), buffer_ids=[0])  # the learner adds too
        updates = 0
        deadline = time.monotonic() + HANG
        while any(w.is_alive() for w in writers) and time.monotonic() < deadline:
            if len(buf) > 8:
                batch, idx = buf.sample(16)
                _rows_are_whole(batch)
                buf.update_weight(idx, np.full(16, 2.0 + updates % 3))
                updates += 1
            time.sleep(0.001)
        for w in writers:
            w.join(max(0.0, deadline - time.monotonic()))
            assert w.exitcode == 0
        # Every lane's writes reached the learner: each lane keeps its newest 200, whole.
        assert buf._lanes.lengths.tolist() == [1, 200, 200] and len(buf) == 1 + 2 * 200
        assert buf.act[buf.last_index].tolist() == [0, count - 1, count - 1]
        check_whole(buf)
        # New transitions entered at the maximum priority of the learner's updates.
        if updates:
            assert buf.sampler.max_prio >= 2.0
        stored = buf._lanes.stored_in_order()
        total = buf.weight.reduce()
        assert total == pytest.approx(buf.weight[stored].sum())
        # One global sum tree over the rows other processes wrote: give each lane a third
        # of the mass (lane 0's one row 200 times the priority of another row) and the
        # learner's draws follow it. Each lane's share of 3000 draws lies within 0.1 of
        # 1/3 but with probability <= 2 exp(-2 * 3000 * 0.1**2) = 1.8e-26 (Hoeffding; 5.3e-26
        # for any of the three), so this fails only for a broken tree (a lane whose rows are
        # missing or misweighted).
        lane = buf._lanes.lane_of(stored)
        td = np.where(lane == 0, 200.0 ** (1 / 0.6), 1.0)
        buf.update_weight(stored, td)
        mass = np.array([buf.weight[stored[lane == j]].sum() for j in range(3)])
        np.testing.assert_allclose(mass / mass.sum(), 1 / 3, rtol=1e-3)
        _, idx = buf.sample(3000)
        share = np.bincount(buf._lanes.lane_of(idx), minlength=3) / 3000
        assert np.all(np.abs(share - 1 / 3) < 0.1), share
    finally:
        for w in writers:
            if w.is_alive():
                w.kill()
                w.join()
        buf.close()
    assert not os.path.exists(folder)


def test_a_priority_update_for_a_slot_another_process_rewrote_is_ignored() -> None:
    buf = PrioritizedVectorReplayBuffer(2 * 4, 2, alpha=0.6, beta=0.4, storage="shared")
    try:
        for k in range(4):
            buf.add(Batch(**row(k, 1, 1)), buffer_ids=[1])
        _, idx = buf.sample(4)
        ctx = mp.get_context("fork")
        w = ctx.Process(target=add_count, args=(buf, 1, 4))  # rewrites every slot of lane 1
        w.start()
        w.join(30)
        assert w.exitcode == 0
        before = buf.weight[idx].copy()
        buf.update_weight(idx, np.full(4, 50.0))
        assert buf.stale_updates == 4
        np.testing.assert_array_equal(buf.weight[idx], before)
    finally:
        buf.close()


def test_a_writer_killed_mid_add_leaves_the_others_and_the_learner_working() -> None:
    buf = VectorReplayBuffer(2 * 100, 2, storage="shared")
    folder = buf.path
    ctx = mp.get_context("fork")
    victim = ctx.Process(target=add_forever, args=(buf, 1, 0))
    try:
        victim.start()
        # Kill it once it has written (at some moment, likely inside an add, holding the lock).
        _wait_for("the victim's first rows", lambda: int(buf._lanes.lengths[1]) >= 20)
        os.kill(victim.pid, signal.SIGKILL)  # type: ignore[arg-type]
        victim.join(HANG)
        assert victim.exitcode == -signal.SIGKILL
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RecoveryWarning)
            other = ctx.Process(target=add_count, args=(buf, 0, 150))
            other.start()
            other.join(HANG)
            assert other.exitcode == 0
            batch, _ = buf.sample(64)
        _rows_are_whole(batch)
        check_whole(buf)
        assert int(buf._lanes.lengths[0]) == 100 and int(buf._lanes.lengths[1]) > 0
        for found in buf.recoveries:
            assert found.operation == "add" and found.dropped <= 1
    finally:
        if victim.is_alive():
            victim.kill()
        buf.close()
    assert not os.path.exists(folder)  # type: ignore[arg-type]


def test_a_full_dev_shm_is_a_clear_error_and_nothing_is_lost() -> None:
    buf = ReplayBuffer(1 << 20, storage="shared")
    folder = buf.path
    try:
        buf.add(Batch(**row(0, 0)))
        huge = row(1, 0)
        huge["big"] = np.zeros(1 << 22, dtype=np.float64)  # 2**20 rows of 32 MiB: 32 TiB
        with pytest.raises(MemoryError, match=r"no room in .*'columns/big'"):
            buf.add(Batch(**huge))
        assert len(buf) == 1 and "big" not in buf._storage
        buf.add(Batch(**row(1, 0)))
        assert buf.act[:2].tolist() == [0, 1]
    finally:
        buf.close()
    assert not os.path.exists(folder)  # type: ignore[arg-type]


def test_a_closed_handle_refuses_and_the_last_one_removes_the_memory() -> None:
    buf = ReplayBuffer(8, storage="shared")
    folder = buf.path
    buf.add(Batch(**row(0, 0)))
    import pickle

    other = pickle.loads(pickle.dumps(buf))  # a second handle, as a spawned process gets
    assert other.path == folder and len(other) == 1
    buf.close()
    assert os.path.isdir(folder)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="closed"):
        buf.add(Batch(**row(1, 0)))
    other.add(Batch(**row(1, 0)))
    assert len(other) == 2
    with other:
        pass  # a context manager closes the handle
    assert not os.path.exists(folder)  # type: ignore[arg-type]


def test_save_hdf5_of_a_buffer_being_written_is_a_consistent_snapshot(tmp_path: object) -> None:
    buf = PrioritizedVectorReplayBuffer(2 * 300, 2, alpha=0.6, beta=0.4, storage="shared")
    writer = mp.get_context("fork").Process(target=add_forever, args=(buf, 1, 0, True))
    try:
        for k in range(40):
            buf.add(Batch(**row(k, 0, 1)), buffer_ids=[0])
        writer.start()
        _wait_for("the writer's first rows", lambda: int(buf._lanes.lengths[1]) >= 50)
        # Snapshots until three distinct states are seen: each whole, none earlier than the
        # one before (how far the writer got in between is up to the scheduler).
        seen: list[int] = []
        deadline = time.monotonic() + HANG
        for i in range(10_000):
            target = os.path.join(str(tmp_path), f"snap{i % 2}.h5")
            buf.save_hdf5(target)
            snap = PrioritizedVectorReplayBuffer.load_hdf5(target)
            check_whole(snap)  # every row whole, pointers and statistics agree, priorities too
            assert int(snap._lanes.lengths[0]) == 40
            state = int(snap._lanes.lengths[1]) + int(snap.act[snap.last_index[1]])
            assert not seen or state >= seen[-1], (seen, state)  # never an earlier state
            if not seen or state > seen[-1]:
                seen.append(state)
            if len(seen) == 3 or time.monotonic() > deadline:
                break
            time.sleep(0.01)
        assert writer.is_alive()  # the writer was never stopped
        assert len(seen) == 3, seen  # the writer went on between snapshots
    finally:
        writer.kill()
        writer.join()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RecoveryWarning)
            buf.close()


def test_a_process_that_exits_without_closing_leaves_nothing_in_dev_shm() -> None:
    code = (
        "from replaybuf import ReplayBuffer, Batch\n"
        "buf = ReplayBuffer(1000, storage='shared')\n"
        "buf.add(Batch(obs=1.0, act=0, rew=0.0, terminated=False, truncated=False))\n"
        "print(buf.path)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    folder = out.stdout.strip()
    assert folder.startswith(("/dev/shm/", "/tmp/")) and "replaybuf-" in folder
    assert not os.path.exists(folder)


def test_buffers_left_by_processes_that_all_died_are_swept() -> None:
    from replaybuf.core.filebacking import sweep_orphans

    code = (
        "import os, signal\n"
        "from replaybuf import ReplayBuffer\n"
        "buf = ReplayBuffer(100, storage='shared')\n"
        "print(buf.path, flush=True)\n"
        "os.kill(os.getpid(), signal.SIGKILL)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    orphan = out.stdout.strip()
    assert out.returncode == -signal.SIGKILL and os.path.isdir(orphan)
    live = ReplayBuffer(10, storage="shared")
    try:
        old = time.time() - 3600
        for root in (orphan, live.path):
            os.utime(root, (old, old))  # both look old: only the one nobody holds goes
        assert orphan in sweep_orphans(os.path.dirname(orphan))
        assert not os.path.exists(orphan)
        assert os.path.isdir(live.path)  # type: ignore[arg-type]
        live.add(Batch(**row(0, 0)))
    finally:
        live.close()


def _fds_into(folder: str) -> list[str]:
    out = []
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue  # the descriptor listdir itself used
        if target.startswith(folder):
            out.append(target)
    return out


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="needs /proc")
def test_a_buffer_dropped_without_close_frees_its_memory_and_descriptors() -> None:
    import gc

    buf = PrioritizedVectorReplayBuffer(2 * 16, 2, alpha=0.6, beta=0.4, storage="shared")
    folder = buf.path
    assert folder is not None
    for k in range(5):
        buf.add(Batch(**row(k, 1, 1)), buffer_ids=[1])
    _, idx = buf.sample(4)
    buf.update_weight(idx, np.ones(4))
    assert _fds_into(folder)
    del buf, idx
    gc.collect()
    assert not os.path.exists(folder)
    assert _fds_into(folder) == []  # the lock files and every mapping's descriptor
    with open("/proc/self/maps") as fh:
        assert folder not in fh.read()  # unmapped: the memory is the kernel's again


def test_a_closed_handle_keeps_its_views_readable_and_the_last_view_frees_the_memory() -> None:
    import gc

    buf = ReplayBuffer(8, storage="shared")
    folder = buf.path
    assert folder is not None
    for k in range(3):
        buf.add(Batch(**row(k, 0)))
    view = buf.act
    buf.close()
    assert not os.path.exists(folder)  # the files are gone ...
    assert view[:3].tolist() == [0, 1, 2]  # ... their pages stay mapped while a view lives
    view[3] = 9  # and writable: the memory is this process's until the view goes
    assert int(view[3]) == 9
    del view, buf
    gc.collect()
    if os.path.exists("/proc/self/maps"):
        with open("/proc/self/maps") as fh:
            assert folder not in fh.read()


def test_a_process_that_drops_a_buffer_in_a_reference_cycle_leaves_nothing() -> None:
    code = (
        "import gc\n"
        "from replaybuf import ReplayBuffer, Batch\n"
        "gc.disable()  # collected only by the finalizer at exit\n"
        "buf = ReplayBuffer(100, storage='shared')\n"
        "buf.add(Batch(obs=1.0, act=0, rew=0.0, terminated=False, truncated=False))\n"
        "print(buf.path)\n"
        "cycle = [buf]\n"
        "cycle.append(cycle)\n"
        "del buf, cycle\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    folder = out.stdout.strip()
    assert "replaybuf-" in folder and not os.path.exists(folder)


def test_a_shared_buffer_locks_with_a_robust_mutex_in_its_memory() -> None:
    """No system call per add: the cross-process lock is a mutex in the buffer's memory."""
    from replaybuf.core import robustmutex
    from replaybuf.core.processlock import MutexLock

    if not robustmutex.available():
        pytest.skip("this C library has no robust process-shared mutexes")
    buf = ReplayBuffer(50, storage="shared")
    try:
        assert isinstance(buf._lock, MutexLock)
        assert "sync/mutex" in buf._backing
        other = pickle.loads(pickle.dumps(buf))  # a second handle, as a spawned process gets
        try:
            assert isinstance(other._lock, MutexLock)
            # The same mutex: while one handle holds it, the other waits.
            other._lock.acquire()
            taken = threading.Event()

            def take() -> None:
                with buf._lock:
                    taken.set()

            waiter = threading.Thread(target=take)
            waiter.start()
            time.sleep(0.2)
            assert not taken.is_set()
            other._lock.release()
            waiter.join(HANG)
            assert taken.is_set()
            other.add(row(0, 0))
            assert len(buf) == 1
        finally:
            other.close()
    finally:
        buf.close()


def _die_holding_the_lock(buf: ReplayBuffer) -> None:
    buf._lock.acquire()
    os._exit(5)  # as kill -9 would: the lock is never let go


def _die_inside_a_commit(buf: ReplayBuffer) -> None:
    from replaybuf.core import commit

    cell = np.array([10**9, 0], dtype=np.int64)
    commit.crash_countdown(cell)
    writer = buf._writer.inner
    for layout in (*writer._one.values(), *writer._rows.values()):
        layout.desc = layout.desc_locking = None  # descriptors made from now on count down
    k = int(buf.act[buf._lanes.lane_order(0)][-1]) + 1
    buf.add(row(k, 0))
    steps = 10**9 - int(cell[0])  # the points of one compiled add where a process may die
    assert steps > 10
    cell[0] = steps - 2  # in the next add, after the journal says "add in flight"
    buf.add(row(k + 1, 0))
    os._exit(3)


@pytest.mark.parametrize("where", ["holding the lock", "inside a commit"])
def test_a_process_that_dies_holding_the_lock_is_taken_over(where: str) -> None:
    """Dead holders never wedge the buffer: the next taker gets the lock and rolls back."""
    from replaybuf.core.commit_kernels import CRASH_EXIT

    buf = ReplayBuffer(40, storage="shared")
    try:
        for k in range(100):  # past the layout's compile: the commit takes the lock itself
            buf.add(row(k, 0))
        ctx = mp.get_context("fork")
        if where == "holding the lock":
            child = ctx.Process(target=_die_holding_the_lock, args=(buf,))
            status = 5
        else:
            child = ctx.Process(target=_die_inside_a_commit, args=(buf,))
            status = CRASH_EXIT
        child.start()
        child.join(HANG)
        assert child.exitcode == status
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RecoveryWarning)
            # The first taker is a compiled add (the commit finds the mutex's holder dead);
            # the child's last add is rolled back, its one before stays.
            start = 100 if where == "holding the lock" else 101
            for k in range(start, start + 30):
                buf.add(row(k, 0))
        check_whole(buf)
        assert len(buf) == 40
        if where == "inside a commit":
            assert [r.operation for r in buf.recoveries] == ["add"]
    finally:
        buf.close()


@pytest.mark.parametrize("lanes", [1, 8])
def test_adds_of_a_layout_compiled_earlier_take_the_commit_that_locks_itself(lanes: int) -> None:
    """A layout compiled for another buffer is ready at the first add of a new one, whose
    journal is made then: the commit still finds the epoch it expects, every time after."""
    taken = []
    for _ in range(2):
        buf = PrioritizedVectorReplayBuffer(
            64 * lanes, lanes, alpha=0.6, beta=0.4, storage="shared"
        )
        fast = buf.__dict__["_fast_add"]
        went: list[bool] = []

        def counting(data: object, ids: object, fast: Callable = fast, went: list = went) -> object:
            result = fast(data, ids)
            went.append(result is not None)
            return result

        buf.__dict__["_fast_add"] = counting
        try:
            for k in range(200):
                parts = [row(k, j, 1) for j in range(lanes)]
                step = {
                    key: np.concatenate([p[key] for p in parts])
                    for key in parts[0]
                    if key != "info"
                }
                step["info"] = {"lane": np.arange(lanes)}
                buf.add(step, buffer_ids=np.arange(lanes))
            check_whole(buf)
        finally:
            buf.close()
        taken.append(sum(went[100:]))
    assert taken == [100, 100]


@pytest.mark.parametrize("storage", ["ram", "shared"])
def test_cached_adds_of_a_compiled_layout_go_to_their_cache_and_move_at_the_end(
    storage: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A cached buffer's ids name caches (lanes 1..n): the commit that locks itself must not
    take them as lanes, and an episode's end moves it to the main lane."""
    from replaybuf import CachedReplayBuffer
    from replaybuf.buffer import layouts

    monkeypatch.setattr(layouts, "COMPILE_AFTER", 1)
    buf = CachedReplayBuffer(ReplayBuffer(100), 2, 30, storage=storage)
    try:
        for k in range(12):
            for cache in (0, 1):
                step = row(100 * cache + k, cache, 1)
                step["terminated"] = np.array([k == 11 and cache == 1])
                buf.add(step, buffer_ids=[cache])
        lanes = buf._lanes
        main = buf.act[lanes.lane_order(0)]
        np.testing.assert_array_equal(main, 100 + np.arange(12))  # cache 1's whole episode
        np.testing.assert_array_equal(buf.act[lanes.lane_order(1)], np.arange(12))  # cache 0
        assert lanes.lane_order(2).size == 0
    finally:
        if storage == "shared":
            buf.close()
