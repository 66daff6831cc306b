"""A writer killed at every step of every write path leaves a directory that opens and
takes adds of every key.

Each scenario scripts a few operations on a memory-mapped buffer (adds, a new column,
a vector reward, a journal grown in the middle of an operation, priority updates, a
snapshot, a rollback). A forked child runs the script with every system call of the
buffer's file code that changes what is on disk (``os.open`` of a new file, ``write``,
``fsync``, ``replace``, ``unlink``, ``posix_fallocate``, ...) and every store into the
undo journal counted, and dies
(``os._exit``, as ``kill -9`` would: no clean-up runs) just before the ``k``-th; ``k``
runs over every step until the script finishes. After each death the directory must
open (rolling back what was half-done), hold whole transitions only, accept a
transition carrying every key the script ever used, and open again cleanly.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from _file_workers import check_whole, row
from replaybuf import (
    BufferFileError,
    CachedReplayBuffer,
    ComposedReplayBuffer,
    PrioritizedReplayBuffer,
    ReplayBuffer,
)
from replaybuf.buffer import layouts
from replaybuf.buffer.filebacked import RecoveryWarning
from replaybuf.core import commit
from replaybuf.core.commit_kernels import CRASH_EXIT

DIED, FINISHED = 77, 0
assert DIED == CRASH_EXIT
# The calls that change what is on disk (an open only when it may create a file).
_CALLS = frozenset(
    {"write", "fsync", "replace", "rename", "unlink", "posix_fallocate", "ftruncate", "rmdir"}
)


class _Countdown:
    """Steps left before the child dies, in a cell the compiled commit counts down too."""

    def __init__(self, k: int) -> None:
        self.cell = np.array([k, 0], dtype=np.int64)

    def tick(self) -> None:
        self.cell[0] -= 1
        if self.cell[0] == 0:
            os._exit(DIED)


class _DyingOS:
    """The ``os`` module, with the calls that change files counted."""

    def __init__(self, real: Any, countdown: _Countdown) -> None:
        self._real, self._countdown = real, countdown

    def __getattr__(self, name: str) -> Any:
        value = getattr(self._real, name)
        if name not in _CALLS and name != "open":
            return value

        def call(*args: Any, **kwargs: Any) -> Any:
            if name != "open" or args[1] & self._real.O_CREAT:
                self._countdown.tick()
            return value(*args, **kwargs)

        return call


class _DyingArray:
    """An array (or memoryview) whose every store is counted."""

    def __init__(self, target: Any, countdown: _Countdown) -> None:
        self._target, self._countdown = target, countdown

    def __getitem__(self, index: Any) -> Any:
        return self._target[index]

    def __setitem__(self, index: Any, value: Any) -> None:
        self._countdown.tick()
        self._target[index] = value

    def __getattr__(self, name: str) -> Any:
        return getattr(self._target, name)

    def __len__(self) -> int:
        return len(self._target)


def _arm(k: int) -> None:
    """In the child: die just before the ``k``-th counted step."""
    import replaybuf.core.atomic as atomic
    import replaybuf.core.dirfiles as dirfiles
    import replaybuf.core.filebacking as filebacking
    from replaybuf.core.journal import Journal

    countdown = _Countdown(k)
    for module in (filebacking, dirfiles, atomic):
        module.os = _DyingOS(os, countdown)  # type: ignore[attr-defined]
    # The compiled commit's stores count too (it exits as os._exit(DIED) would).
    commit.crash_countdown(countdown.cell)
    original = Journal._rebind

    def rebind(self: Journal) -> None:
        original(self)
        for name in ("head", "snap", "slots", "prio", "table", "returns"):
            value = getattr(self, name)
            if not isinstance(value, _DyingArray):
                setattr(self, name, _DyingArray(value, countdown))

    Journal._rebind = rebind  # type: ignore[method-assign]


def _rows_whole(buf: ComposedReplayBuffer) -> None:
    """Every stored row agrees with its counter (``act``), lane by lane, in order."""
    lanes = buf._lanes
    lanes.check_state(lanes.state_dict())
    buf.sampler.check_loaded()
    keys = set(buf._storage.keys())
    for lane in range(lanes.num):
        order = lanes.lane_order(lane)
        if not order.size:
            continue
        k = buf.act[order]
        np.testing.assert_array_equal(np.diff(k), 1)
        np.testing.assert_array_equal(buf.obs[order][:, 0], k)
        np.testing.assert_array_equal(buf.obs_next[order][:, 0], k + 1)
        rew = buf.rew[order]
        np.testing.assert_array_equal(rew.reshape(rew.shape[0], -1)[:, 0], k)
        if "extra" in keys:  # 0 in rows added before the key appeared, else the counter
            extra = buf.extra[order]
            assert ((extra == 0) | (extra == k)).all()


def _every_key(k: int, lane: int = 0, vector: bool = False) -> dict[str, Any]:
    step = row(k, lane)
    step["extra"] = np.int64(k)
    step["info"] = {"lane": np.int64(lane), "more": np.float32(k)}
    if vector:
        step["rew"] = np.array([k, -k], dtype=np.float64)
    return step


# -- scenarios: (make the starting directory, the script the child runs, after it) ---------


def _plain_base(folder: str) -> None:
    buf = ReplayBuffer(10, storage="memmap", path=folder)
    for k in range(13):
        buf.add(row(k, 0))
    buf.close()


def _plain_script(folder: str) -> None:
    buf = ComposedReplayBuffer.open(folder)
    buf.add(row(13, 0))
    buf.add(_every_key(14))  # new columns: extra, info/more
    buf.add(_every_key(15))
    buf.close()


def _prio_base(folder: str) -> None:
    buf = PrioritizedReplayBuffer(12, alpha=0.6, beta=0.4, storage="memmap", path=folder)
    for k in range(9):
        buf.add(row(k, 0))
    buf.close()


def _prio_script(folder: str) -> None:
    buf = ComposedReplayBuffer.open(folder)
    _, idx = buf.sample(4)
    buf.update_weight(idx, np.array([0.5, 2.0, 3.0, 4.0]))
    buf.add(_every_key(9))
    buf.save_hdf5(os.path.join(os.path.dirname(folder), "snapshot.h5"))  # snapshot marks
    buf.add(_every_key(10))
    buf.close()


def _vector_base(folder: str) -> None:
    return None  # the script makes the buffer: its creation is a write path too


def _vector_script(folder: str) -> None:
    buf = ReplayBuffer(8, storage="memmap", path=folder)
    buf.add(_every_key(0, vector=True))  # the reward shape and its wider returns
    buf.add(_every_key(1, vector=True))
    buf.close()


_LONG = 70  # one episode longer than the journal's first 64 kept rows


def _stacked(step: dict[str, Any]) -> dict[str, Any]:
    """One transition as the one row of a many-lane add (what a cached buffer takes)."""
    return {k: _stacked(v) if isinstance(v, dict) else np.asarray(v)[None] for k, v in step.items()}


def _cached_row(k: int, end: bool = False) -> dict[str, Any]:
    step = row(k, 0)
    step["terminated"] = end
    return _stacked(step)


def _cached_base(folder: str) -> None:
    buf = CachedReplayBuffer(ReplayBuffer(100), 1, 80, storage="memmap", path=folder)
    for k in range(_LONG):
        buf.add(_cached_row(k), buffer_ids=[0])
    buf.close()


def _cached_script(folder: str) -> None:
    # The episode ends: its 71 steps go to the main lane in the same operation that
    # keeps the cache slot, so the journal grows while it holds kept rows.
    buf = ComposedReplayBuffer.open(folder)
    buf.add(_cached_row(_LONG, end=True), buffer_ids=[0])
    buf.close()


class _SmallArenas:
    """Compressed columns' arenas start tiny here, so the script's adds grow them."""

    def __enter__(self) -> None:
        from replaybuf.core import compressed

        self.saved = compressed.MIN_ARENA, compressed.FIRST_RATIO
        compressed.MIN_ARENA, compressed.FIRST_RATIO = 16, 10**6

    def __exit__(self, *exc: object) -> None:
        from replaybuf.core import compressed

        compressed.MIN_ARENA, compressed.FIRST_RATIO = self.saved


def _compressed_base(folder: str) -> None:
    with _SmallArenas():
        compress = {"obs": "lz4", "obs_next": "lz4"}
        buf = ReplayBuffer(10, storage="memmap", path=folder, compress=compress)
        for k in range(3):
            buf.add(row(k, 0))
        buf.close()


def _compressed_script(folder: str) -> None:
    # The lane fills and wraps round: the adds grow the arenas (new files, named in one
    # manifest change each), through the compiled commit and the planning path.
    with _SmallArenas():
        buf = ComposedReplayBuffer.open(folder)
        for k in range(3, 15):
            buf.add(row(k, 0))
        buf.add(_every_key(15))  # new columns: extra, info/more
        buf.close()


def _pending_base(folder: str) -> None:
    """A buffer whose last add died half-way: the script's open rolls it back."""
    _plain_base(folder)
    pid = os.fork()
    if pid == 0:
        try:
            from replaybuf.core.storage import ColumnStorage

            def half(self: Any, plan: Any, slots: Any) -> None:
                for target, value in plan.assign[: len(plan.assign) // 2]:
                    getattr(target, "array", target)[slots] = value
                os._exit(DIED)

            buf = ComposedReplayBuffer.open(folder)
            ColumnStorage.write = half  # type: ignore[method-assign]
            buf._writer.inner.fast = False
            buf.add(row(13, 0))
        finally:
            os._exit(3)
    _, status = os.waitpid(pid, 0)
    assert os.WEXITSTATUS(status) == DIED


def _pending_script(folder: str) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RecoveryWarning)
        buf = ComposedReplayBuffer.open(folder)
    buf.add(row(13, 0))
    buf.close()


SCENARIOS: dict[str, tuple[Callable[[str], None], Callable[[str], None], Callable[..., Any]]] = {
    "plain": (_plain_base, _plain_script, ReplayBuffer),
    "prioritized": (_prio_base, _prio_script, PrioritizedReplayBuffer),
    "vector-reward": (_vector_base, _vector_script, ReplayBuffer),
    "cached-grow": (_cached_base, _cached_script, CachedReplayBuffer),
    "rollback": (_pending_base, _pending_script, ReplayBuffer),
    "compressed": (_compressed_base, _compressed_script, ReplayBuffer),
}


def _run_child(script: Callable[[str], None], folder: str, k: int) -> int:
    pid = os.fork()
    if pid == 0:
        code = 1
        try:
            warnings.simplefilter("ignore")
            _arm(k)
            script(folder)
            code = FINISHED
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    return os.WEXITSTATUS(status)


def _after(folder: str, scenario: str) -> None:
    """The directory opens, is whole, takes a transition with every key, reopens cleanly."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RecoveryWarning)
            buf = ComposedReplayBuffer.open(folder)
    except BufferFileError as exc:
        # Killed while the buffer was being made: the directory holds none, and a new
        # one may be made in it.
        assert scenario == "vector-reward", exc
        assert "holds no buffer" in str(exc) or "no replaybuf.json" in str(exc), exc
        _vector_script(folder)
        buf = ComposedReplayBuffer.open(folder)
    if scenario in ("plain", "prioritized", "rollback", "compressed"):
        check_whole(buf)
    _rows_whole(buf)
    if scenario == "cached-grow":
        lanes = buf._lanes  # the episode is whole in the cache, or whole in the main lane
        assert (int(lanes.lengths[0]), int(lanes.lengths[1])) in ((0, _LONG), (_LONG + 1, 0))
    stored = buf.stored_indices()
    k = int(buf.act[stored].max()) + 1 if stored.size else 0
    if scenario == "cached-grow":
        buf.add(_stacked(_every_key(k) | {"terminated": True}), buffer_ids=[0])
    else:
        buf.add(_every_key(k, vector=scenario == "vector-reward"))
    newest = buf.stored_indices()[-1] if scenario != "cached-grow" else buf.last_index[0]
    got = buf[np.array([newest])]
    assert int(got.act[0]) == k and int(got.extra[0]) == k and float(got.info.more[0]) == k
    _rows_whole(buf)
    buf.close()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing left to roll back or clean
        again = ComposedReplayBuffer.open(folder)
    names = os.listdir(folder)
    assert [n for n in names if n.endswith(".tmp")] == []
    named = {e["file"] for e in json.load(open(os.path.join(folder, "replaybuf.json")))["arrays"]}
    assert {n for n in names if n.endswith(".bin")} == named  # no unnamed array file is left
    again.close()


@pytest.fixture
def scratch(tmp_path: Any) -> Any:
    """A scratch folder in memory when there is one: the steps fsync, which a loaded disk
    makes slow, and what is tested (a process's death, not the machine's) is the same."""
    if not os.path.isdir("/dev/shm"):
        yield str(tmp_path)
        return
    folder = tempfile.mkdtemp(prefix="replaybuf-test-crash-", dir="/dev/shm")
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_a_writer_killed_at_any_step_never_wedges_the_directory(
    scenario: str, scratch: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Layouts compile at their first add, so the scripts' later adds take the compiled
    # commit, whose every store is a step too.
    monkeypatch.setattr(layouts, "COMPILE_AFTER", 1)
    if scenario == "compressed":
        pytest.importorskip("lz4")
    make_base, script, _ = SCENARIOS[scenario]
    tmp_path = scratch
    base = os.path.join(str(tmp_path), "base")
    os.makedirs(base)
    make_base(base)
    folder = os.path.join(str(tmp_path), "buf")
    # Run once here first: what the children would import and compile they then inherit.
    shutil.copytree(base, folder)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        script(folder)
    _after(folder, scenario)
    k = 1
    while True:
        shutil.rmtree(folder, ignore_errors=True)
        shutil.copytree(base, folder)
        code = _run_child(script, folder, k)
        assert code in (DIED, FINISHED), f"step {k}: the child exited with {code}"
        _after(folder, scenario)
        if code == FINISHED:
            break
        k += 1
    assert k > 10  # the script went through its write paths
    print(f"{scenario}: killed at each of {k - 1} steps")
