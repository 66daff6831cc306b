"""Hostile buffer directories: what a tampered, damaged or half-written directory does.

Each case is refused at ``open()`` with a ``BufferFileError`` naming the file, or
opens into the buffer that was there; nothing writes outside the directory, and a
buffer deletes only what it made. Manifest edits are made twice: as written (the
manifest's checksum refuses them) and resealed as a forger would (``_reseal``), so
that the check under test is what refuses them.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from collections.abc import Callable
from typing import Any

import h5py
import numpy as np
import pytest

from _file_workers import check_whole, row
from _reseal import reseal, write_manifest
from replaybuf import (
    BufferFileError,
    ComposedReplayBuffer,
    PrioritizedReplayBuffer,
    ReplayBuffer,
    VectorReplayBuffer,
)


@pytest.fixture(scope="module")
def original(tmp_path_factory: pytest.TempPathFactory) -> str:
    """A prioritized buffer of 10 transitions in 16 slots, with its priorities updated."""
    folder = str(tmp_path_factory.mktemp("hostile") / "buf")
    buf = PrioritizedReplayBuffer(16, alpha=0.6, beta=0.4, storage="memmap", path=folder)
    for k in range(10):
        buf.add(row(k, 0))
    _, idx = buf.sample(6)
    buf.update_weight(idx, np.arange(6) + 0.5)
    buf.close()
    return folder


@pytest.fixture
def folder(original: str, tmp_path: Any) -> str:
    copy = os.path.join(str(tmp_path), "copy")
    shutil.copytree(original, copy)
    return copy


def _doc(folder: str) -> dict[str, Any]:
    with open(os.path.join(folder, "replaybuf.json")) as fh:
        return dict(json.load(fh))


def _entry(doc: dict[str, Any], name: str) -> dict[str, Any]:
    return next(e for e in doc["arrays"] if e["name"] == name)


def _file(folder: str, name: str) -> str:
    return os.path.join(folder, _entry(_doc(folder), name)["file"])


def _poke(folder: str, name: str, dtype: Any, index: Any, value: Any) -> None:
    arr = np.memmap(_file(folder, name), dtype=dtype, mode="r+")
    arr[index] = value
    arr.flush()
    del arr


def _opens_whole(folder: str) -> None:
    buf = ComposedReplayBuffer.open(folder)
    check_whole(buf)
    _, idx = buf.sample(8)
    assert idx.size == 8
    buf.add(row(10, 0))
    buf.close()


# -- files in place of files -------------------------------------------------------------------


@pytest.mark.parametrize("name", ["lock", "handles"])
def test_a_lock_file_replaced_by_a_directory_or_a_dangling_link_is_refused(
    folder: str, name: str, tmp_path: Any
) -> None:
    path = os.path.join(folder, name)
    os.unlink(path)
    os.mkdir(path)
    with pytest.raises(BufferFileError, match=f"{name}: .* is a directory"):
        ComposedReplayBuffer.open(folder)
    os.rmdir(path)
    outside = os.path.join(str(tmp_path), "elsewhere")
    os.symlink(outside, path)
    with pytest.raises(BufferFileError, match=f"{name}: .* is a symbolic link"):
        ComposedReplayBuffer.open(folder)
    assert not os.path.lexists(outside)  # nothing was made through the link
    os.unlink(path)
    _opens_whole(folder)  # a missing lock file is made again


@pytest.mark.parametrize("how", ["symlink", "hardlink"])
def test_an_array_file_linked_to_a_file_outside_is_refused(
    folder: str, how: str, tmp_path: Any
) -> None:
    path = _file(folder, "columns/obs")
    outside = os.path.join(str(tmp_path), "outside.bin")
    shutil.copy(path, outside)
    before = open(outside, "rb").read()
    os.unlink(path)
    (os.symlink if how == "symlink" else os.link)(outside, path)
    match = "symbolic link" if how == "symlink" else "2 names"
    with pytest.raises(BufferFileError, match=rf"a\d+\.bin: the file of 'columns/obs' .*{match}"):
        ComposedReplayBuffer.open(folder)
    assert open(outside, "rb").read() == before


def test_a_buffer_deletes_only_what_it_made(folder: str, tmp_path: Any) -> None:
    # A memory-mapped directory whose manifest says "shared": an edit is refused ...
    mine = os.path.join(folder, "notes.txt")
    with open(mine, "w") as fh:
        fh.write("the user's")
    os.mkdir(os.path.join(folder, "runs"))
    doc = _doc(folder)
    with open(os.path.join(folder, "replaybuf.json"), "w") as fh:
        json.dump({**doc, "kind": "shared"}, fh)
    with pytest.raises(BufferFileError, match="checksum"):
        ComposedReplayBuffer.open(folder)
    # ... and resealed, closing the buffer deletes the buffer's files and nothing else.
    write_manifest(folder, {**doc, "kind": "shared"})
    ComposedReplayBuffer.open(folder).close()
    assert sorted(os.listdir(folder)) == ["notes.txt", "runs"]
    # A shared buffer in a folder of the user's: the same.
    shared_dir = os.path.join(str(tmp_path), "shared")
    buf = ReplayBuffer(8, storage="shared", path=shared_dir)
    buf.add(row(0, 0))
    with open(os.path.join(shared_dir, "keep.txt"), "w") as fh:
        fh.write("mine")
    buf.close()
    assert os.listdir(shared_dir) == ["keep.txt"]


# -- the manifest ------------------------------------------------------------------------------

EDITS: dict[str, tuple[Callable[[dict[str, Any]], None], str]] = {
    "column shape vs capacity": (
        lambda d: _entry(d, "columns/act").update(shape=[8]),
        r"'columns/act' \(a\d+\.bin\) holds 128 bytes",
    ),
    "byte-swapped dtype": (
        lambda d: _entry(d, "columns/obs").update(dtype=">f4"),
        r"'columns/obs' \(a\d+\.bin\) has the byte-swapped dtype",
    ),
    "changed dtype": (
        lambda d: _entry(d, "lanes/table").update(dtype="<f8"),
        r"'lanes/table' \(a\d+\.bin\) is <f8 \[1, 5\], the buffer needs <i8",
    ),
    "array missing": (
        lambda d: d["arrays"].remove(_entry(d, "rng/keys")),
        "the manifest lacks the array 'rng/keys'",
    ),
    "column without its array": (
        lambda d: d["meta"]["columns"].update(extra=None),
        "column 'extra' has no array",
    ),
    "column tree not a tree": (
        lambda d: d["meta"].update(columns={"obs": 3}),
        "column tree at 'obs/' is not a tree",
    ),
    "reward shape": (
        lambda d: d["meta"].update(rew_shape=[3]),
        r"'lanes/returns' \(a\d+\.bin\) has the shape \[1, 1\], but the reward shape \[3\]",
    ),
    "next file": (
        lambda d: d.update(next_file=3),
        "beyond the manifest's 'next_file'",
    ),
    "unknown field": (lambda d: d.update(extra=1), "unknown fields"),
    "kind": (lambda d: d.update(kind="tmpfs"), "kind 'tmpfs' is unknown"),
}


@pytest.mark.parametrize("edit", sorted(EDITS))
def test_a_manifest_edit_is_refused_naming_what_is_wrong(folder: str, edit: str) -> None:
    change, match = EDITS[edit]
    doc = _doc(folder)
    change(doc)
    with open(os.path.join(folder, "replaybuf.json"), "w") as fh:
        json.dump(doc, fh)
    with pytest.raises(BufferFileError, match="does not match its checksum"):
        ComposedReplayBuffer.open(folder)
    write_manifest(folder, doc)
    with pytest.raises(BufferFileError, match=match):
        ComposedReplayBuffer.open(folder)


def test_a_column_left_out_of_the_column_tree_is_caught_by_the_checksum(folder: str) -> None:
    # Resealed, such a manifest is the one a process killed between allocating a column
    # and adding it to the tree leaves (that column never held a row): it is dropped.
    doc = _doc(folder)
    doc["meta"]["columns"].pop("act")
    with open(os.path.join(folder, "replaybuf.json"), "w") as fh:
        json.dump(doc, fh)
    with pytest.raises(BufferFileError, match="checksum"):
        ComposedReplayBuffer.open(folder)


# -- the small state in the arrays -------------------------------------------------------------

STATE: dict[str, tuple[str, Any, Any, Any, str]] = {
    "NaN max_prio": ("sampler/priority/scalars", np.float64, 1, np.nan, "max_prio is nan"),
    "negative min_prio": ("sampler/priority/scalars", np.float64, 2, -1.0, "min_prio is -1.0"),
    "negative beta": ("sampler/priority/scalars", np.float64, 0, -0.5, "beta is -0.5"),
    "fractional stale count": (
        "sampler/priority/scalars",
        np.float64,
        3,
        0.5,
        "stale_updates is 0.5",
    ),
    "inner nodes zero": (
        "sampler/priority/sum",
        np.float64,
        slice(1, 16),
        0.0,
        "inner node is not the sum",
    ),
    "NaN leaf": ("sampler/priority/sum", np.float64, 16 + 3, np.nan, "NaN or infinite"),
    "padding leaf": ("sampler/priority/sum", np.float64, 16 + 15, 0.0, None),
    "all-zero generator": ("rng/keys", np.uint32, slice(None), 0, "all-zero MT19937 state"),
    "generator position": ("rng/pos", np.int64, 0, 700, r"'pos' must lie in \[0, 624\]"),
    "lane edges": ("lanes/edges", np.int64, 1, 5, r"lane edges \[0, 5\] differ"),
    "negative generation": ("lanes/generation", np.int64, 2, -5, "generation .* negative"),
    "snapshot of a live process without flags": (
        "snapshot/state",
        np.int64,
        0,
        1,
        "process 1 takes a snapshot without flags",
    ),
    "snapshot flag": ("snapshot/state", np.int64, 1, 5, r"\[0, 5\] is not a snapshot state"),
    "journal state": ("journal/head", np.int64, 0, 9, "unknown state 9"),
}


@pytest.mark.parametrize("case", sorted(STATE))
def test_damaged_small_state_is_refused_at_open_naming_the_file(folder: str, case: str) -> None:
    name, dtype, index, value, match = STATE[case]
    if match is None:  # a padding leaf set to 0 is no change: the baseline of the check
        _poke(folder, name, dtype, index, value)
        _opens_whole(folder)
        return
    _poke(folder, name, dtype, index, value)
    with pytest.raises(BufferFileError, match=rf"'{name}' \(a\d+\.bin\): .*{match}"):
        ComposedReplayBuffer.open(folder)


@pytest.mark.parametrize("marked", [[-1, 0], [0, 11]])
def test_a_journal_whose_slot_marks_disagree_with_its_lane_table_is_refused(
    folder: str, marked: list[int]
) -> None:
    """An add in flight names slot 0 as holding nothing (it held a transition), or slot 11
    as holding one (it held nothing): rolling either back would lose or invent data."""
    _poke(folder, "journal/table", np.int64, slice(None), 0)
    _poke(folder, "journal/table", np.int64, 1, 10)  # lane 0 held 10 when it began
    _poke(folder, "journal/slots", np.int64, slice(0, 2), marked)
    _poke(folder, "journal/head", np.int64, slice(0, 2), [1, 2])  # an add in flight, 2 rows
    with pytest.raises(BufferFileError, match="marks slots against its own lane table"):
        ComposedReplayBuffer.open(folder)


def test_a_snapshot_left_by_a_dead_process_is_cleared(folder: str) -> None:
    pid = os.fork()
    if pid == 0:
        os._exit(0)
    os.waitpid(pid, 0)  # a process id that is gone now
    _poke(folder, "snapshot/state", np.int64, 0, pid)
    buf = ComposedReplayBuffer.open(folder)
    assert int(buf._journal.snap[0]) == 0
    buf.close()
    _opens_whole(folder)


def test_load_hdf5_refuses_the_all_zero_generator_state_too(tmp_path: Any) -> None:
    buf = ReplayBuffer(8)
    for k in range(5):
        buf.add(row(k, 0))
    path = tmp_path / "buf.h5"
    buf.save_hdf5(str(path))
    with h5py.File(path, "r+") as f:
        f["rng"]["keys"][...] = 0
    reseal(path)
    with pytest.raises(BufferFileError, match="all-zero MT19937 state"):
        ReplayBuffer.load_hdf5(str(path))


# -- what dead writers leave -------------------------------------------------------------------


def test_leftovers_of_dead_writers_are_removed_and_never_wedge_a_key(folder: str) -> None:
    doc = _doc(folder)
    nxt = doc["next_file"]
    stray = os.path.join(folder, f"a{nxt}.bin")  # a column's file, its manifest never written
    with open(stray, "wb") as fh:
        fh.write(b"\0" * 100)
    dead = os.fork()
    if dead == 0:
        os._exit(0)
    os.waitpid(dead, 0)
    tmp = os.path.join(folder, f".replaybuf.json.{dead}.0123456789abcdef.tmp")
    live = os.path.join(folder, f".replaybuf.json.{os.getppid()}.0123456789abcdef.tmp")
    for path in (tmp, live):
        with open(path, "w") as fh:
            fh.write("{")
    buf = ComposedReplayBuffer.open(folder)
    assert not os.path.exists(stray) and not os.path.exists(tmp)
    assert os.path.exists(live)  # a live process's manifest in the making stays
    os.unlink(live)
    step = row(10, 0)
    step["extra"] = np.int64(1)  # a new column takes the next file name
    buf.add(step)
    assert int(buf.extra[buf.last_index[0]]) == 1
    buf.close()


def test_a_live_handle_adds_a_key_whose_file_a_dead_writer_left() -> None:
    """Shared: the survivor does not reopen, so its own allocation meets the stray file."""
    buf = VectorReplayBuffer(2 * 8, 2, storage="shared")
    try:
        buf.add(row(0, 0, 1), buffer_ids=[0])
        pid = os.fork()
        if pid == 0:
            try:
                import replaybuf.core.filebacking as filebacking

                class _DieInFallocate:
                    def __getattr__(self, name: str) -> Any:
                        if name == "posix_fallocate":
                            return lambda *a: os._exit(77)  # the file exists, unnamed
                        return getattr(os, name)

                filebacking.os = _DieInFallocate()  # type: ignore[assignment]
                step = row(0, 1, 1)
                step["extra"] = np.array([5])
                buf.add(step, buffer_ids=[1])
            finally:
                os._exit(3)
        _, status = os.waitpid(pid, 0)
        assert os.WEXITSTATUS(status) == 77
        step = row(1, 0, 1)
        step["extra"] = np.array([7])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            buf.add(step, buffer_ids=[0])
        assert int(buf.extra[buf.last_index[0]]) == 7
        named = {e["file"] for e in _doc(buf.path)["arrays"]}  # type: ignore[arg-type]
        assert {n for n in os.listdir(buf.path) if n.endswith(".bin")} == named
    finally:
        buf.close()


def test_a_directory_a_creation_left_half_made_can_take_a_new_buffer(tmp_path: Any) -> None:
    folder = os.path.join(str(tmp_path), "buf")
    pid = os.fork()
    if pid == 0:
        try:
            from replaybuf.buffer import filebacked

            def die(*args: Any) -> None:
                os._exit(77)

            filebacked.finish = die  # type: ignore[assignment]
            ReplayBuffer(8, storage="memmap", path=folder)
        finally:
            os._exit(3)
    _, status = os.waitpid(pid, 0)
    assert os.WEXITSTATUS(status) == 77 and os.listdir(folder)
    with pytest.raises(BufferFileError, match="holds no buffer"):
        ComposedReplayBuffer.open(folder)
    buf = ReplayBuffer(8, storage="memmap", path=folder)
    buf.add(row(0, 0))
    buf.close()
    assert len(ComposedReplayBuffer.open(folder)) == 1
    # A folder holding anything else is still refused.
    other = os.path.join(str(tmp_path), "other")
    os.makedirs(other)
    open(os.path.join(other, "data.csv"), "w").close()
    with pytest.raises(FileExistsError, match="not empty"):
        ReplayBuffer(8, storage="memmap", path=other)


def test_a_seeded_sample_of_the_directory_fuzz_holds() -> None:
    """``benchmarks/dir_fuzz.py`` with 2 cases of each of its 21 mutations: every damaged
    directory is a BufferFileError, every leftover opens into the buffer that was there.
    A fresh interpreter: the cases' 3 GiB address-space limit is then this one's."""
    import subprocess
    import sys

    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    script = os.path.join(repo, "benchmarks", "dir_fuzz.py")
    env = dict(os.environ, PYTHONPATH=os.path.join(repo, "src"))
    done = subprocess.run(
        [sys.executable, script, "--per", "2", "--seed", "11"],
        capture_output=True,
        text=True,
        env=env,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert "| **damage** | **all** | **30** | **30** |" in done.stdout, done.stdout
    assert "| **leftovers** | **all** | **12** | **0** |" in done.stdout, done.stdout
