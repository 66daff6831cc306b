"""Compressed columns in memory-mapped and shared storage (issue 23, part 3).

The arenas and index rows live in the buffer's files: a reopened directory and
other processes read the same frames, several writer processes share one
buffer, a writer killed anywhere (in the compiled commit, while an arena grows
or while a wrapped lane's records are moved) leaves frames that read back
exactly, and a damaged directory is refused naming the column.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import shutil
import signal
import tempfile
import warnings
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

pytest.importorskip("lz4")

from replaybuf import BufferFileError, ReplayBuffer, VectorReplayBuffer
from replaybuf.buffer import layouts
from replaybuf.buffer.filebacked import RecoveryWarning
from replaybuf.core import compressed
from replaybuf.core.compressed import CompressedColumn

SIDE = 24
HANG = 300.0  # bounds a hang (spawned processes import numba first), never a speed


NOISE_FROM = 60


def image(k: int, lane: int = 0) -> np.ndarray:
    """Frame ``k`` of ``lane``: noise (stored raw) every third frame and from frame
    ``NOISE_FROM`` on (so a full lane's records outgrow its arena), else a picture."""
    if k % 3 == 0 or k >= NOISE_FROM:
        return np.random.default_rng(k * 31 + lane).integers(0, 256, (SIDE, SIDE), np.uint8)
    out = np.full((SIDE, SIDE), 30 + lane, dtype=np.uint8)
    out[:, k % SIDE] = 200
    out[(k // 2) % SIDE, :] = k % 251
    return out


def step(k: int, lane: int = 0) -> dict[str, Any]:
    return {
        "obs": image(k, lane),
        "act": np.int64(k),
        "rew": float(k),
        "terminated": k % 11 == 10,
        "truncated": False,
    }


def check_frames(buf: Any) -> None:
    """Every stored frame is the one its counter (``act``) says, lane by lane."""
    lanes = buf._lanes
    for lane in range(lanes.num):
        order = lanes.lane_order(lane)
        if not order.size:
            continue
        ks = buf.act[order]
        np.testing.assert_array_equal(np.diff(ks), 1)
        got = buf.obs[order]
        for k, frame in zip(ks.tolist(), got, strict=True):
            np.testing.assert_array_equal(frame, image(k, lane), err_msg=f"lane {lane} k {k}")


@pytest.fixture
def folder() -> Iterator[str]:
    root = tempfile.mkdtemp(prefix="replaybuf-test-compressed-", dir=_scratch())
    try:
        yield os.path.join(root, "buf")
    finally:
        shutil.rmtree(root, ignore_errors=True)


def _scratch() -> str | None:
    return "/dev/shm" if os.path.isdir("/dev/shm") else None


@pytest.fixture(autouse=True)
def small_arenas(monkeypatch: pytest.MonkeyPatch) -> None:
    """Arenas start tiny, so that adds grow them, wrapped and not."""
    monkeypatch.setattr(compressed, "MIN_ARENA", 16)
    monkeypatch.setattr(compressed, "FIRST_RATIO", 10**6)


@pytest.mark.parametrize("compile_after", [1, 64])
def test_a_memory_mapped_compressed_buffer_reads_as_its_twin_and_reopens(
    folder: str, compile_after: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(layouts, "COMPILE_AFTER", compile_after)
    buf = ReplayBuffer(
        40, stack_num=3, ignore_obs_next=True, compress="lz4", storage="memmap", path=folder
    )
    twin = ReplayBuffer(40, stack_num=3, ignore_obs_next=True)
    for k in range(130):
        buf.add(step(k))
        twin.add(step(k))
    assert isinstance(buf._storage.tree["obs"], CompressedColumn)
    check_frames(buf)
    _, sampled = buf.sample(16)
    idx = np.array(sorted(set(sampled.tolist())))
    np.testing.assert_array_equal(buf[idx].obs, twin[idx].obs)
    np.testing.assert_array_equal(buf[idx].obs_next, twin[idx].obs_next)
    buf.close()
    again = ReplayBuffer.open(folder)
    check_frames(again)
    for k in range(130, 200):  # adds after the reopen grow and wrap the arena again
        again.add(step(k))
        twin.add(step(k))
    check_frames(again)
    idx = again.stored_indices()
    np.testing.assert_array_equal(again[idx].obs, twin[idx].obs)
    np.testing.assert_array_equal(again[idx].obs_next, twin[idx].obs_next)
    again.close()


def _writer(buf: Any, lane: int, first: int, count: int) -> None:
    for k in range(first, first + count):
        buf.add({key: np.asarray(v)[None] for key, v in step(k, lane).items()}, buffer_ids=[lane])


@pytest.mark.parametrize("method", ["fork", "spawn"])
def test_writer_processes_share_a_compressed_buffer(method: str) -> None:
    buf = VectorReplayBuffer(3 * 30, 3, stack_num=2, compress="lz4", storage="shared")
    ctx = mp.get_context(method)
    # Two writers on lanes 1 and 2, and this process on lane 0 and on lane 2 after them.
    writers = [ctx.Process(target=_writer, args=(buf, lane, 0, 70)) for lane in (1, 2)]
    try:
        for w in writers:
            w.start()
        _writer(buf, 0, 0, 50)
        for w in writers:
            w.join(HANG)
            assert w.exitcode == 0
        check_frames(buf)
        _writer(buf, 2, 70, 25)  # this process writes where another process's key frames are
        check_frames(buf)
        batch, idx = buf.sample(32)
        for frames, k, lane in zip(batch.obs, buf.act[idx], idx // 30, strict=True):
            np.testing.assert_array_equal(frames[-1], image(int(k), int(lane)))
    finally:
        for w in writers:
            if w.is_alive():
                w.kill()
        buf.close()


def _die_in_a_move(buf: Any, first: int) -> None:
    """Add until a wrapped lane's records are moved, and die half-way through the move."""

    def half(self: CompressedColumn) -> None:
        lane = int(self._moving[0]) - 1
        by, tail = int(self._moving[1]), int(self._moving[2])
        lo, hi = int(self.edges[lane]), int(self.edges[lane + 1])
        rows = self.index[lo:hi]
        moved = np.flatnonzero((rows[:, 1] > 0) & (rows[:, 0] < tail))[::2]
        rows[moved, 0] += by  # some records moved, their keys not yet: then killed
        os.kill(os.getpid(), signal.SIGKILL)

    CompressedColumn.finish_move = half  # type: ignore[method-assign]
    for k in range(first, first + 10_000):
        buf.add(step(k))


def test_a_writer_killed_while_moving_records_leaves_every_frame_readable(folder: str) -> None:
    buf = ReplayBuffer(30, compress="lz4", storage="memmap", path=folder, ignore_obs_next=True)
    for k in range(45):  # the lane wraps round
        buf.add(step(k))
    before = len(buf)
    child = mp.get_context("fork").Process(target=_die_in_a_move, args=(buf, 45))
    child.start()
    child.join(HANG)
    assert child.exitcode == -signal.SIGKILL
    column = buf._storage.tree["obs"]
    assert column._moving[0] != 0  # the child died inside a move
    check_frames(buf)  # this handle's next read (holding the lock) finishes the move first
    assert column._moving[0] == 0
    buf.close()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RecoveryWarning)
        again = ReplayBuffer.open(folder)
    assert len(again) >= before
    check_frames(again)
    k = int(again.act[again.stored_indices()].max()) + 1
    for j in range(k, k + 80):
        again.add(step(j))
    check_frames(again)
    again.close()


def _die_in_a_commit(buf: Any, first: int, steps: int) -> None:
    from replaybuf.core import commit

    cell = np.array([steps, 0], dtype=np.int64)  # stores into the commit before dying
    commit.crash_countdown(cell)
    buf._writer.inner._forget_layouts()  # descriptors made anew, with the countdown
    for k in range(first, first + 100):
        buf.add(step(k))


@pytest.mark.parametrize("steps", [2, 7, 12, 30, 61])
def test_a_writer_killed_inside_a_compressed_commit_is_rolled_back(
    folder: str, steps: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(layouts, "COMPILE_AFTER", 1)
    buf = ReplayBuffer(30, compress="lz4", storage="memmap", path=folder, ignore_obs_next=True)
    for k in range(40):
        buf.add(step(k))
    child = mp.get_context("fork").Process(target=_die_in_a_commit, args=(buf, 40, steps))
    child.start()
    child.join(HANG)
    assert child.exitcode == 77  # the countdown's exit: inside the compiled commit
    buf.close()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RecoveryWarning)
        again = ReplayBuffer.open(folder)
    check_frames(again)
    k = int(again.act[again.stored_indices()].max()) + 1
    for j in range(k, k + 50):
        again.add(step(j))
    check_frames(again)
    again.close()


def _manifest(folder: str) -> dict[str, Any]:
    with open(os.path.join(folder, "replaybuf.json")) as f:
        return json.load(f)


def test_a_damaged_compressed_directory_is_refused_naming_the_column(folder: str) -> None:
    buf = ReplayBuffer(20, compress="lz4", storage="memmap", path=folder, ignore_obs_next=True)
    for k in range(25):
        buf.add(step(k))
    buf.close()
    entry = {e["name"]: e for e in _manifest(folder)["arrays"]}["columns/obs@index"]
    index = np.memmap(os.path.join(folder, entry["file"]), dtype=np.int64, mode="r+").reshape(-1, 4)
    saved = index.copy()
    index[3, 0] = 1 << 40  # a record far past the arena
    index.flush()
    with pytest.raises(BufferFileError, match="obs"):
        ReplayBuffer.open(folder)
    index[:] = saved
    index[5, 1] = 10**6  # a record longer than a row
    index.flush()
    with pytest.raises(BufferFileError, match="obs"):
        ReplayBuffer.open(folder)
    index[:] = saved
    index.flush()
    del index
    ReplayBuffer.open(folder).close()  # as it was: it opens


def _open_refused(path: str) -> None:
    try:
        ReplayBuffer.open(path)
    except BufferFileError as exc:
        os._exit(3 if "obs" in str(exc) else 4)
    os._exit(5)


def _add_one(buf: Any) -> None:
    buf.add(step(999))
    os._exit(0)


def test_a_process_refusing_a_damaged_shared_buffer_lets_its_lock_go() -> None:
    """Refusing a directory (here: a record past its arena) happens holding the buffer's
    lock: the refusal lets it go, so other processes are not wedged."""
    buf = ReplayBuffer(20, compress="lz4", storage="shared", ignore_obs_next=True)
    try:
        for k in range(25):
            buf.add(step(k))
        index = buf._storage.tree["obs"].index
        saved = index[4].copy()
        index[4, 0] = 1 << 40
        ctx = mp.get_context("fork")
        child = ctx.Process(target=_open_refused, args=(buf.path,))
        child.start()
        child.join(HANG)
        assert child.exitcode == 3
        index[4] = saved
        adder = ctx.Process(target=_add_one, args=(buf,))
        adder.start()
        adder.join(HANG)
        assert adder.exitcode == 0  # it took the lock
        assert int(buf.act[buf.stored_indices()].max()) == 999
        assert buf.stored_indices().size == 20
    finally:
        buf.close()


@pytest.mark.parametrize("storage", ["memmap", "shared"])
def test_file_backed_compressed_faces_sample_as_their_ram_twins(
    storage: str, tmp_path: Any, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Vector and prioritized faces over files, compressed, against uncompressed RAM twins
    with the same seed: the same indices and byte-identical batches (stacks, obs_next
    rebuilt from the next frame, n-step windows)."""
    from replaybuf import Batch, PrioritizedVectorReplayBuffer

    monkeypatch.setattr(layouts, "COMPILE_AFTER", 3)
    where = {"path": str(tmp_path / "b")} if storage == "memmap" else {}
    kw = {"stack_num": 3, "ignore_obs_next": True, "alpha": 0.6, "beta": 0.4, "random_seed": 11}
    packed = PrioritizedVectorReplayBuffer(
        3 * 25, 3, compress="lz4", storage=storage, **where, **kw
    )
    plain = PrioritizedVectorReplayBuffer(3 * 25, 3, **kw)
    try:
        for k in range(90):
            ids = [k % 3] if k % 4 else [0, 1, 2]
            steps = [step(k + 100 * lane, lane) for lane in ids]
            data = {key: np.stack([np.asarray(s[key]) for s in steps]) for key in steps[0]}
            packed.add(Batch(data), buffer_ids=ids)
            plain.add(Batch(data), buffer_ids=ids)
        for _ in range(3):
            a, i = packed.sample(24)
            b, j = plain.sample(24)
            np.testing.assert_array_equal(i, j)
            for key in ("obs", "obs_next", "act", "rew", "weight"):
                np.testing.assert_array_equal(a[key], b[key], err_msg=key)
            packed.update_weight(i, np.arange(1, 25, dtype=np.float64))
            plain.update_weight(j, np.arange(1, 25, dtype=np.float64))
        a, i = packed.sample_nstep(8, n_step=3, gamma=0.9)
        b, j = plain.sample_nstep(8, n_step=3, gamma=0.9)
        np.testing.assert_array_equal(i, j)
        np.testing.assert_array_equal(a.obs_next, b.obs_next)
        np.testing.assert_array_equal(a.returns, b.returns)
    finally:
        packed.close()
