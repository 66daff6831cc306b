"""Memory-mapped buffers: every face in a directory, reopened, and consistent after ``kill -9``."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import warnings

import numpy as np
import pytest

from _file_workers import check_whole, row
from _reseal import write_manifest
from replaybuf import (
    Batch,
    BufferFileError,
    CachedReplayBuffer,
    ComposedReplayBuffer,
    HERReplayBuffer,
    PrioritizedReplayBuffer,
    PrioritizedVectorReplayBuffer,
    ReplayBuffer,
    VectorReplayBuffer,
)
from replaybuf.buffer.filebacked import RecoveryWarning

WORKER = os.path.join(os.path.dirname(__file__), "_file_workers.py")


def _reward(achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
    return -np.abs(achieved - goal).sum(axis=-1)


FACES = {
    "plain": lambda **kw: ReplayBuffer(30, **kw),
    "stack": lambda **kw: ReplayBuffer(30, stack_num=3, sample_avail=True, **kw),
    "vector": lambda **kw: VectorReplayBuffer(30, 3, **kw),
    "prioritized": lambda **kw: PrioritizedReplayBuffer(30, alpha=0.6, beta=0.4, **kw),
    "prio-vector": lambda **kw: PrioritizedVectorReplayBuffer(30, 2, alpha=0.6, beta=0.4, **kw),
    "cached": lambda **kw: CachedReplayBuffer(ReplayBuffer(30), 2, 10, **kw),
    "her": lambda **kw: HERReplayBuffer(30, _reward, horizon=5, **kw),
}


def _step(buf: ComposedReplayBuffer, k: int) -> None:
    """One add of transition ``k`` in the layout the face takes."""
    if isinstance(buf, HERReplayBuffer):
        obs = {
            "observation": np.full(2, k, np.float32),
            "achieved_goal": np.full(1, k % 3, np.float32),
            "desired_goal": np.full(1, 1.0, np.float32),
        }
        buf.add(
            Batch(obs=obs, obs_next=obs, act=k, rew=0.0, terminated=k % 5 == 4, truncated=False)
        )
        return
    if buf.buffer_num == 1:
        buf.add(row(k, 0))
        return
    lanes = 2 if isinstance(buf, CachedReplayBuffer) else buf.buffer_num
    rows = [row(k * lanes + j, j, 1) for j in range(lanes)]
    keys = ("obs", "obs_next", "act", "rew", "terminated", "truncated")
    batch = {key: np.concatenate([r[key] for r in rows]) for key in keys}
    batch["info"] = {"lane": np.concatenate([r["info"]["lane"] for r in rows])}
    buf.add(batch)


def _same_state(a: ComposedReplayBuffer, b: ComposedReplayBuffer) -> None:
    sa, sb = a.state_dict(), b.state_dict()

    def walk(x: object, y: object, path: str) -> None:
        if isinstance(x, dict):
            assert isinstance(y, dict) and x.keys() == y.keys(), path
            for key in x:
                walk(x[key], y[key], f"{path}/{key}")
        elif isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, np.asarray(y), err_msg=path)
        else:
            assert x == y, path

    walk(sa, sb, "")


@pytest.mark.parametrize("face", sorted(FACES))
def test_memmap_buffer_behaves_as_ram_and_reopens(face: str, tmp_path: object) -> None:
    folder = os.path.join(str(tmp_path), "buf")
    ram, disk = FACES[face](), FACES[face](storage="memmap", path=folder)
    for k in range(25):
        _step(ram, k)
        _step(disk, k)
    _same_state(ram, disk)
    for _ in range(3):
        ba, ia = ram.sample(6)
        bb, ib = disk.sample(6)
        np.testing.assert_array_equal(ia, ib)
        np.testing.assert_array_equal(ba.obs if face != "her" else ba.obs.observation,
                                      bb.obs if face != "her" else bb.obs.observation)  # fmt: skip
        if "prio" in face:
            ram.update_weight(ia, np.arange(6) + 0.5)
            disk.update_weight(ib, np.arange(6) + 0.5)
    disk.flush()
    saved = os.path.join(str(tmp_path), "saved.h5")
    ram.save_hdf5(os.path.join(str(tmp_path), "ram.h5"))
    disk.save_hdf5(saved)  # a snapshot, as of a buffer others may write
    kw = {"compute_reward_fn": _reward} if face == "her" else {}
    _same_state(type(ram).load_hdf5(os.path.join(str(tmp_path), "ram.h5"), **kw),
                type(ram).load_hdf5(saved, **kw))  # fmt: skip
    disk.close()
    with pytest.raises(ValueError, match="closed"):
        len(disk)
    again = ComposedReplayBuffer.open(folder, **kw)
    assert type(again) is type(ram)
    _same_state(ram, again)
    for k in range(25, 40):  # adding continues where it stopped, generator streams included
        _step(ram, k)
        _step(again, k)
    _same_state(ram, again)
    np.testing.assert_array_equal(ram.sample(5)[1], again.sample(5)[1])
    again.close()


def test_objects_and_strings_are_refused_naming_the_key(tmp_path: object) -> None:
    buf = ReplayBuffer(8, storage="memmap", path=os.path.join(str(tmp_path), "b"))
    buf.add(row(0, 0))
    bad = row(1, 0)
    bad["info"] = {"lane": np.int64(0), "note": "text"}
    with pytest.raises(TypeError, match=r"key 'info/note'.*memmap"):
        buf.add(bad)
    assert len(buf) == 1 and "note" not in buf.info
    buf.add(row(1, 0))
    assert buf.act[:2].tolist() == [0, 1]
    buf.close()


def test_a_directory_that_is_not_a_buffer_is_refused(tmp_path: object) -> None:
    root = str(tmp_path)
    with pytest.raises(BufferFileError, match="not a buffer directory"):
        ReplayBuffer.open(root)
    with pytest.raises(BufferFileError, match="not a directory"):
        ReplayBuffer.open(os.path.join(root, "missing"))
    folder = os.path.join(root, "b")
    buf = ReplayBuffer(8, storage="memmap", path=folder)
    buf.add(row(0, 0))
    buf.close()
    with pytest.raises(FileExistsError, match="not empty"):
        ReplayBuffer(8, storage="memmap", path=folder)
    with pytest.raises(BufferFileError, match="not a PrioritizedReplayBuffer"):
        PrioritizedReplayBuffer.open(folder)
    manifest = os.path.join(folder, "replaybuf.json")
    doc = json.load(open(manifest))
    # A column file cut short: named, before anything is built.
    entry = next(e for e in doc["arrays"] if e["name"] == "columns/obs")
    with open(os.path.join(folder, entry["file"]), "r+b") as fh:
        fh.truncate(10)
    with pytest.raises(BufferFileError, match=r"columns/obs.*holds 10 bytes"):
        ReplayBuffer.open(folder)
    for change, match in [
        (lambda d: d.update(version=99), "newer"),
        (lambda d: d["arrays"][0].update(dtype="|O"), "dtype"),
        (lambda d: d["arrays"][0].update(file="../../etc/passwd"), "names the file"),
        (lambda d: d["arrays"][0].update(shape=[-1]), "shape"),
        (lambda d: d.update(format="other"), "not a replaybuf manifest"),
    ]:
        bad = json.loads(json.dumps(doc))
        change(bad)
        json.dump(bad, open(manifest, "w"))  # an edit: the checksum no longer matches
        with pytest.raises(BufferFileError, match=f"checksum|{match}"):
            ReplayBuffer.open(folder)
        write_manifest(folder, bad)  # resealed, as a forger would: the check under test
        with pytest.raises(BufferFileError, match=match):
            ReplayBuffer.open(folder)
    write_manifest(folder, doc)
    entry = next(e for e in doc["arrays"] if e["name"] == "columns/obs")
    with open(os.path.join(folder, entry["file"]), "r+b") as fh:
        fh.truncate(0)
        fh.truncate(8 * 8 * 12 * 4 // 8)  # its size again
    table = next(e for e in doc["arrays"] if e["name"] == "lanes/table")
    with open(os.path.join(folder, table["file"]), "r+b") as fh:
        fh.write(np.array([99], dtype=np.int64).tobytes())  # a cursor outside its lane
    with pytest.raises(
        BufferFileError, match=r"lanes/table.*\(a\d+\.bin\): lane cursors out of range"
    ):
        ReplayBuffer.open(folder)
    open(manifest, "w").write("{not json")
    with pytest.raises(BufferFileError, match="not valid JSON"):
        ReplayBuffer.open(folder)


@pytest.mark.parametrize("kind", ["plain", "prioritized"])
def test_kill_9_during_adds_leaves_a_consistent_buffer(kind: str, tmp_path: object) -> None:
    folder = os.path.join(str(tmp_path), "buf")
    rng = random.Random(11 if kind == "plain" else 12)
    rolled_back = 0
    for _ in range(4):
        proc = subprocess.Popen(
            [sys.executable, WORKER, kind, folder], stdout=subprocess.PIPE, text=True
        )
        try:
            assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
            import time

            time.sleep(rng.uniform(0.0, 0.2))
        finally:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            buf = ComposedReplayBuffer.open(folder)
        rolled_back += len(buf.recoveries)
        assert len(caught) == len(buf.recoveries)
        for found in buf.recoveries:
            assert found.operation in ("add", "update_weight")
            assert found.dropped <= 1
        assert len(buf) > 0
        check_whole(buf)
        buf.close()
    print(f"{rolled_back} of 4 kills landed inside an add")


def test_a_death_half_way_through_a_fill_clears_the_slots_that_held_nothing(
    tmp_path: object,
) -> None:
    """A fill journals no rows of slots that held nothing; their rollback clears them."""
    folder = os.path.join(str(tmp_path), "buf")
    buf = ReplayBuffer(10, storage="memmap", path=folder)
    for k in range(7):
        buf.add(row(k, 0))
    before = buf.state_dict()
    episode = {key: np.stack([row(k, 0)[key] for k in range(7, 12)]) for key in row(0, 0)}
    pid = os.fork()
    if pid == 0:  # the child: extend over 3 empty slots and 2 full ones, die half-way
        try:
            from replaybuf.core.storage import ColumnStorage

            def half(self, plan, runs):  # type: ignore[no-untyped-def]
                for target, value in plan.assign[: len(plan.assign) // 2]:
                    column = getattr(target, "array", target)
                    for start, stop, at in runs:
                        column[start:stop] = value[at : at + stop - start]
                os._exit(9)

            ColumnStorage.write_runs = half  # type: ignore[method-assign]
            buf.extend(episode)
        finally:
            os._exit(3)
    _, status = os.waitpid(pid, 0)
    assert os.WEXITSTATUS(status) == 9
    journal = buf._writer.inner.journal
    # Slots 7, 8, 9 held nothing (marked, no rows copied); 0 and 1 were kept.
    assert journal.slots[:5].tolist() == [-8, -9, -10, 0, 1]
    with pytest.warns(RecoveryWarning, match="5 trailing transition"):
        assert len(buf) == 7
    after = buf.state_dict()
    for key in ("obs", "obs_next", "act", "rew", "done"):
        np.testing.assert_array_equal(after["data"][key], before["data"][key])
    for key in ("cursor", "lengths", "last", "ep_len", "ep_start"):
        np.testing.assert_array_equal(after["lanes"][key], before["lanes"][key])
    check_whole(buf)
    buf.extend(episode)
    assert len(buf) == 10
    check_whole(buf)
    buf.close()


def test_a_death_half_way_through_a_row_is_rolled_back(tmp_path: object) -> None:
    """Deterministic: the child dies after writing some columns of a row that overwrites one."""
    folder = os.path.join(str(tmp_path), "buf")
    buf = ReplayBuffer(10, storage="memmap", path=folder)
    for k in range(13):
        buf.add(row(k, 0))
    before = buf.state_dict()
    pid = os.fork()
    if pid == 0:  # the child: write half of the next row, then die as kill -9 would
        try:
            from replaybuf.core.storage import ColumnStorage

            def half(self, plan, slots):  # type: ignore[no-untyped-def]
                for target, value in plan.assign[: len(plan.assign) // 2]:
                    column = getattr(target, "array", target)
                    column[slots] = value
                os._exit(9)

            ColumnStorage.write = half  # type: ignore[method-assign]
            buf._writer.inner.fast = False
            buf.add(row(13, 0))
        finally:
            os._exit(3)
    _, status = os.waitpid(pid, 0)
    assert os.WEXITSTATUS(status) == 9
    # This process holds a handle too: its next call finds the add half-done and rolls it back.
    with pytest.warns(RecoveryWarning, match="1 trailing transition"):
        assert len(buf) == 10
    assert [(r.operation, r.dropped, r.slots) for r in buf.recoveries] == [("add", 1, 1)]
    after = buf.state_dict()
    for key in ("obs", "obs_next", "act", "rew", "done"):
        np.testing.assert_array_equal(after["data"][key], before["data"][key])
    for key in ("cursor", "lengths", "last", "ep_len", "ep_start"):
        np.testing.assert_array_equal(after["lanes"][key], before["lanes"][key])
    check_whole(buf)
    buf.close()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = ReplayBuffer.open(folder)  # nothing left to roll back
    assert again.recoveries == []
    again.add(row(13, 0))
    check_whole(again)
    again.close()
