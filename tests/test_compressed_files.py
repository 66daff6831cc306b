"""Buffer files keep compressed columns compressed, and refuse hostile frames (issue 23).

A saved compressed buffer holds its frames as stored (``/compressed``, no
decoded ``/data/obs``); it loads back into a buffer that reads exactly as its
uncompressed twin. Files edited as a forger would (checksums recomputed) are
refused with a :class:`BufferFileError` naming the column before the buffer
is built: frames past their arena, records longer than a row, frames that
decode to the wrong size or would decode to far more (a decompression
bomb), arenas larger than a lane could need, and the memory budget.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from _reseal import reseal
from replaybuf import BufferFileError, CachedReplayBuffer, ReplayBuffer, VectorReplayBuffer
from replaybuf.core.compressed import CompressedColumn

lz4_block = pytest.importorskip("lz4.block")

SHAPE = (84, 84)
WIDTH = SHAPE[0] * SHAPE[1]


def frame(t: int) -> np.ndarray:
    """A picture that changes a little from step to step (LZ4 compresses it well)."""
    out = np.full(SHAPE, 30, dtype=np.uint8)
    out[(3 * t) % SHAPE[0], :] = 220
    out[:, (5 * t) % SHAPE[1]] = 120 + t % 9
    return out


def fill(buf: Any, steps: int, lanes: int = 1) -> None:
    for t in range(steps):
        obs = np.stack([frame(t + 7 * k) for k in range(lanes)]) if lanes > 1 else frame(t)
        many = lanes > 1
        buf.add(
            {
                "obs": obs,
                "act": np.arange(lanes) + t if many else t,
                "rew": np.full(lanes, 0.5) if many else 0.5,
                "terminated": np.zeros(lanes, bool) if many else False,
                "truncated": np.full(lanes, t % 13 == 12) if many else t % 13 == 12,
            }
        )


def same_reads(a: Any, b: Any) -> None:
    for n in (0, 9, 32):
        (x, i), (y, j) = a.sample(n), b.sample(n)
        assert np.array_equal(i, j)
        for key in ("obs", "obs_next", "act", "rew", "done"):
            u, v = np.asarray(x[key]), np.asarray(y[key])
            assert u.dtype == v.dtype and np.array_equal(u, v), key
    assert np.array_equal(a[:].obs, b[:].obs)


@pytest.mark.parametrize("face", ["plain", "vector", "cached"])
def test_round_trip_keeps_frames_compressed(tmp_path: Path, face: str) -> None:
    def make(compress: Any) -> Any:
        if face == "plain":
            return ReplayBuffer(40, stack_num=4, ignore_obs_next=True, compress=compress)
        if face == "vector":
            return VectorReplayBuffer(60, 3, stack_num=2, ignore_obs_next=True, compress=compress)
        main = ReplayBuffer(30, stack_num=2, ignore_obs_next=True, compress=compress)
        return CachedReplayBuffer(main, 3, 10)

    lanes = 1 if face == "plain" else 3
    packed, plain = make("lz4"), make(None)
    fill(packed, 55, lanes)
    fill(plain, 55, lanes)
    path, plain_path = tmp_path / "packed.hdf5", tmp_path / "plain.hdf5"
    packed.save_hdf5(str(path))
    plain.save_hdf5(str(plain_path))
    with h5py.File(path, "r") as f:
        assert f.attrs["format_version"] == 4
        assert "obs" not in f["data"]  # no decoded copy of the frames
        group = f["compressed/c0"]
        assert group.attrs["key"] == "obs" and group.attrs["codec"] == "lz4"
        stored = sum(group[name].shape[0] for name in group if name.startswith("arena"))
    with h5py.File(plain_path, "r") as f:
        assert f.attrs["format_version"] == 3  # nothing compressed: the older format
    assert stored < len(plain) * WIDTH / 5
    assert path.stat().st_size < plain_path.stat().st_size / 3
    loaded = type(packed).load_hdf5(str(path))
    assert isinstance(loaded._storage.tree["obs"], CompressedColumn)
    assert loaded.config.compress == "lz4"
    twin = type(plain).load_hdf5(str(plain_path))
    same_reads(loaded, twin)
    # It goes on writing as its twin does.
    fill(loaded, 20, lanes)
    fill(twin, 20, lanes)
    same_reads(loaded, twin)


def saved(tmp_path: Path) -> Path:
    buf = ReplayBuffer(50, stack_num=4, ignore_obs_next=True, compress="lz4")
    fill(buf, 70)
    path = tmp_path / "good.hdf5"
    buf.save_hdf5(str(path))
    return path


def edit(path: Path, fn: Any) -> Path:
    """Apply ``fn`` to the open file and forge its checksum again (as an attacker could)."""
    with h5py.File(path, "a") as f:
        fn(f)
    reseal(path)
    return path


def refused(path: Path, needle: str, monkeypatch: pytest.MonkeyPatch, **kw: Any) -> None:
    """Loading ``path`` is a BufferFileError naming the column, before a buffer is built."""

    def no_buffer(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("the buffer was built from a file that should be refused")

    monkeypatch.setattr(ReplayBuffer, "from_state", no_buffer)
    with pytest.raises(BufferFileError) as info:
        ReplayBuffer.load_hdf5(str(path), **kw)
    text = str(info.value)
    assert "'obs'" in text and needle in text, text


def set_index(f: h5py.File, slot: int, column: int, value: int) -> None:
    index = f["compressed/c0/index"][()]
    index[slot, column] = value
    f["compressed/c0/index"][...] = index


def replace_arena(f: h5py.File, data: np.ndarray) -> None:
    del f["compressed/c0/arena0"]
    f["compressed/c0"].create_dataset("arena0", data=data, compression="lzf")


def a_delta_slot(f: h5py.File) -> int:
    index = f["compressed/c0/index"][()]
    deltas = np.flatnonzero((index[:, 2] != index[:, 0]) & (index[:, 1] < WIDTH))
    assert deltas.size
    return int(deltas[0])


def test_frame_past_the_arena(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = edit(saved(tmp_path), lambda f: set_index(f, 3, 0, 10**9))
    refused(path, "past its lane's arena", monkeypatch)


def test_record_longer_than_a_row(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = edit(saved(tmp_path), lambda f: set_index(f, 5, 1, WIDTH + 1))
    refused(path, "longer than a row", monkeypatch)


def test_key_frame_past_the_arena(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def fn(f: h5py.File) -> None:
        set_index(f, a_delta_slot(f), 2, 10**8)

    refused(edit(saved(tmp_path), fn), "key frame past its arena", monkeypatch)


def test_frame_of_the_wrong_size(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def fn(f: h5py.File) -> None:
        arena = f["compressed/c0/arena0"][()]
        short = np.frombuffer(lz4_block.compress(frame(1)[:40].tobytes(), store_size=False), "u1")
        set_index(f, 4, 0, arena.size)  # a key frame of its own, decoding to 40 rows
        set_index(f, 4, 1, short.size)
        set_index(f, 4, 2, arena.size)
        set_index(f, 4, 3, short.size)
        replace_arena(f, np.concatenate([arena, short]))

    refused(edit(saved(tmp_path), fn), "slot 4 does not decode to one row", monkeypatch)


def test_decompression_bomb(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bomb = np.frombuffer(lz4_block.compress(bytes(1 << 20), store_size=False), "u1")
    assert bomb.size < WIDTH  # 1 MiB of zeros in a record shorter than one row

    def fn(f: h5py.File) -> None:
        arena = f["compressed/c0/arena0"][()]
        for column, value in enumerate((arena.size, bomb.size, arena.size, bomb.size)):
            set_index(f, 6, column, value)
        replace_arena(f, np.concatenate([arena, bomb]))

    refused(edit(saved(tmp_path), fn), "slot 6 does not decode to one row", monkeypatch)


def test_arena_larger_than_a_lane_needs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = edit(saved(tmp_path), lambda f: replace_arena(f, np.zeros(2 * 50 * WIDTH + 10**5, "u1")))
    refused(path, "could need", monkeypatch)


def test_memory_budget(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = saved(tmp_path)
    # The plain columns fit in 3,000 bytes, the frames do not.
    refused(path, "max_bytes", monkeypatch, max_bytes=3_000)


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        (lambda f: f["compressed/c0"].attrs.__setitem__("codec", "zip"), "unknown codec"),
        (lambda f: f["compressed/c0"].attrs.__setitem__("dtype", "|O"), "dtype"),
        (lambda f: f["compressed/c0"].attrs.__setitem__("row_shape", "84,-1"), "row shape"),
        (lambda f: f["compressed/c0"].attrs.__setitem__("row_shape", "84,85"), "decode"),
        (lambda f: f["compressed/c0"].create_dataset("arena1", data=np.zeros(3, "u1")), "arena"),
        (lambda f: f["config"].attrs.__delitem__("compress"), "does not compress it"),
        (lambda f: f["data"].create_dataset("obs", data=np.zeros((50, 2))), "both"),
    ],
)
def test_damaged_description(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, change: Any, needle: str
) -> None:
    refused(edit(saved(tmp_path), change), needle, monkeypatch)


def test_index_of_the_wrong_shape(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def fn(f: h5py.File) -> None:
        del f["compressed/c0/index"]
        f["compressed/c0"].create_dataset("index", data=np.zeros((49, 4), np.int64))

    refused(edit(saved(tmp_path), fn), "index", monkeypatch)
