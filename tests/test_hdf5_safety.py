"""HDF5 persistence: faithful round trips, safe loading of bad files, atomic saves.

- Round trips for every buffer kind, with and without compression, with nested
  data and a running episode: the loaded buffer holds the same data, lane state,
  priorities and generator state, so it continues the episode and draws the same
  samples as the original.
- Every malformed, foreign or hostile file raises :class:`replaybuf.BufferFileError`
  (never another exception type) and loading never unpickles anything.
- Saving is atomic: a save that fails leaves the previous file intact and no
  temporary file behind; unsaveable data is refused before the target is touched.
"""

from __future__ import annotations

import os
import pickle
import shutil
import subprocess
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

import replaybuf
from _reseal import reseal
from _state import assert_states_equal
from replaybuf import (
    Batch,
    BufferFileError,
    PrioritizedReplayBuffer,
    PrioritizedVectorReplayBuffer,
    ReplayBuffer,
    VectorReplayBuffer,
)
from replaybuf.errors import BufferFileNotFoundError

REFERENCE_PYTHON = Path("/work/refvenv/bin/python")

# -- building buffers --------------------------------------------------------------------------


def _build(kind: str, obs_dict: bool = False) -> Any:
    """A buffer of ``kind`` that has wrapped around, with nested info and a running episode."""
    opts: dict[str, Any] = dict(stack_num=2, random_seed=9)
    if kind == "plain":
        buf = ReplayBuffer(5, **opts)
    elif kind == "vector":
        buf = VectorReplayBuffer(12, 3, **opts)
    elif kind == "prio":
        buf = PrioritizedReplayBuffer(5, alpha=0.6, beta=0.4, **opts)
    else:
        buf = PrioritizedVectorReplayBuffer(12, 3, alpha=0.6, beta=0.4, **opts)
    for t in range(7):
        _step(buf, t, done=t == 2)
    if kind.startswith("prio"):
        stored = buf.sample_indices(0)
        buf.update_weight(stored[:3], np.array([0.5, 4.0, 2.0]))
    return buf


def _rows(buf: Any) -> int:
    return buf.buffer_num


def _step(buf: Any, t: int, done: bool = False, rew: float = 1.0) -> tuple[np.ndarray, ...]:
    n = _rows(buf)
    frame = np.full((n, 3, 3), t % 250, dtype=np.uint8)
    data = dict(
        obs={"img": frame, "vec": np.full((n, 2), t, dtype=np.float32)},
        act=np.full(n, t % 4),
        rew=np.full(n, rew),
        terminated=np.full(n, done),
        truncated=np.zeros(n, dtype=bool),
        obs_next={"img": frame + 1, "vec": np.full((n, 2), t + 1, dtype=np.float32)},
        info={"sub": {"x": np.arange(n) + 10 * t}, "flag": np.full(n, t % 2 == 0)},
    )
    if n == 1:  # a plain buffer: one unstacked transition
        return buf.add(_first(data))
    return buf.add(data)


def _first(data: dict[str, Any]) -> dict[str, Any]:
    return {k: _first(v) if isinstance(v, dict) else np.asarray(v)[0] for k, v in data.items()}


def _assert_batches_equal(a: Batch, b: Batch) -> None:
    assert sorted(a.keys()) == sorted(b.keys())
    for key in a.keys():
        if isinstance(a[key], Batch):
            _assert_batches_equal(a[key], b[key])
        else:
            assert np.asarray(a[key]).dtype == np.asarray(b[key]).dtype, key
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def _assert_same_buffer(loaded: Any, original: Any) -> None:
    assert type(loaded) is type(original)
    assert len(loaded) == len(original) and loaded.maxsize == original.maxsize
    assert loaded.options == original.options
    np.testing.assert_array_equal(loaded.subbuffer_edges, original.subbuffer_edges)
    assert loaded.config == original.config
    # The whole state: every column and row, lanes, generators, sampler.
    assert_states_equal(loaded.state_dict(), original.state_dict())
    _assert_batches_equal(loaded[:], original[:])
    stored = original.sample_indices(0)
    np.testing.assert_array_equal(loaded.prev(stored), original.prev(stored))
    np.testing.assert_array_equal(loaded.next(stored), original.next(stored))
    np.testing.assert_array_equal(loaded.unfinished_index(), original.unfinished_index())
    if isinstance(original, PrioritizedReplayBuffer):
        every = np.arange(original.maxsize)
        np.testing.assert_array_equal(loaded.weight[every], original.weight[every])


KINDS = ["plain", "vector", "prio", "prio_vector"]
CLASSES = {
    "plain": ReplayBuffer,
    "vector": VectorReplayBuffer,
    "prio": PrioritizedReplayBuffer,
    "prio_vector": PrioritizedVectorReplayBuffer,
}


# -- round trips -------------------------------------------------------------------------------


@pytest.mark.parametrize("compression", [None, "gzip", "lzf"])
@pytest.mark.parametrize("kind", KINDS)
def test_round_trip(tmp_path: Path, kind: str, compression: str | None) -> None:
    original = _build(kind)
    path = tmp_path / "buf.hdf5"
    original.save_hdf5(str(path), compression=compression)
    loaded = CLASSES[kind].load_hdf5(str(path))
    _assert_same_buffer(loaded, original)
    # Loading through the base class gives the same concrete class.
    assert type(ReplayBuffer.load_hdf5(str(path))) is type(original)
    # The same generator state: the same future samples, in any order of calls.
    for size in (7, None, 3, 0, 12):
        np.testing.assert_array_equal(loaded.sample_indices(size), original.sample_indices(size))
    batch, idx = loaded.sample(6)
    twin_batch, twin_idx = original.sample(6)
    np.testing.assert_array_equal(idx, twin_idx)
    _assert_batches_equal(batch, twin_batch)
    # The running episode (steps 3..6, return 4) continues: two more steps finish it.
    for t in (7, 8):
        got = _step(loaded, t, done=t == 8, rew=2.0)
        want = _step(original, t, done=t == 8, rew=2.0)
        for a, b in zip(got, want, strict=True):
            np.testing.assert_array_equal(a, b)
    assert got[1].tolist() == [8.0] * _rows(original)  # 4 * 1.0 + 2 * 2.0
    assert got[2].tolist() == [6] * _rows(original)
    _assert_same_buffer(loaded, original)
    np.testing.assert_array_equal(loaded.sample_indices(20), original.sample_indices(20))


@pytest.mark.parametrize("kind", ["prio", "prio_vector"])
def test_priorities_and_maximum_priority_survive(tmp_path: Path, kind: str) -> None:
    original = _build(kind)
    path = tmp_path / "prio.hdf5"
    original.save_hdf5(str(path))
    loaded = CLASSES[kind].load_hdf5(str(path))
    every = np.arange(original.maxsize)
    np.testing.assert_array_equal(loaded.weight[every], original.weight[every])
    assert loaded.options["alpha"] == 0.6 and loaded.options["beta"] == 0.4
    # A new transition gets the maximum priority seen so far (4.0 + eps) ** alpha.
    slot = _step(loaded, 9)[0]
    eps = float(np.finfo(np.float32).eps)
    np.testing.assert_allclose(loaded.weight[slot], (4.0 + eps) ** 0.6)
    # set_beta before saving is kept.
    original.set_beta(0.9)
    original.save_hdf5(str(path))
    assert CLASSES[kind].load_hdf5(str(path)).options["beta"] == 0.9


def test_round_trip_of_an_empty_buffer(tmp_path: Path) -> None:
    path = tmp_path / "empty.hdf5"
    ReplayBuffer(4, stack_num=3, ignore_obs_next=True).save_hdf5(str(path))
    loaded = ReplayBuffer.load_hdf5(str(path))
    assert len(loaded) == 0 and loaded.maxsize == 4 and loaded.stack_num == 3
    assert loaded.options["ignore_obs_next"] is True
    idx, *_ = loaded.add(dict(obs=1, act=0, rew=0.0, terminated=False, truncated=False))
    assert idx.tolist() == [0] and len(loaded) == 1


def test_round_trip_keeps_strings_dtypes_and_pathlike(tmp_path: Path) -> None:
    buf = ReplayBuffer(3)
    for t in range(4):
        text = np.empty(1, dtype=object)
        text[0] = f"s{t}"
        buf.add(
            dict(
                obs=np.full((1, 2, 2), t, np.uint8),
                act=np.array([t], dtype=np.int16),
                rew=np.array([t], dtype=np.float32),
                terminated=np.array([False]),
                truncated=np.array([False]),
                info={"name": np.array([f"step{t}"]), "obj": text},
            ),
            buffer_ids=[0],
        )
    # strings are stored in object columns, so that a longer one later is kept whole
    assert buf.info.obj.dtype == object and buf.info.name.dtype == object
    path = tmp_path / "strings.hdf5"
    buf.save_hdf5(path)  # type: ignore[arg-type]  # a PathLike works as well
    loaded = ReplayBuffer.load_hdf5(path)  # type: ignore[arg-type]
    assert loaded.obs.dtype == np.uint8 and loaded.act.dtype == np.int16
    assert loaded[:].info.name.tolist() == ["step1", "step2", "step3"]
    assert loaded[:].info.obj.tolist() == ["s1", "s2", "s3"]
    _assert_same_buffer(loaded, buf)


def test_ignore_obs_next_buffer_round_trip_rebuilds_obs_next(tmp_path: Path) -> None:
    buf = VectorReplayBuffer(6, 2, ignore_obs_next=True, stack_num=2)
    for t in range(5):
        _step(buf, t, done=t == 1)
    path = tmp_path / "ion.hdf5"
    buf.save_hdf5(str(path))
    loaded = VectorReplayBuffer.load_hdf5(str(path))
    assert "obs_next" not in loaded.state_dict()["data"]
    _assert_batches_equal(loaded[:], buf[:])


# -- bad files ---------------------------------------------------------------------------------


def _saved(tmp_path: Path, kind: str = "prio_vector", name: str = "good.hdf5") -> Path:
    path = tmp_path / name
    _build(kind).save_hdf5(str(path))
    return path


def _assert_refused(path: Path, needle: str | None = None, cls: Any = None) -> None:
    with pytest.raises(BufferFileError) as info:
        (cls or ReplayBuffer).load_hdf5(str(path))
    assert type(info.value).__module__ == "replaybuf.errors"
    if needle is not None:
        assert needle in str(info.value).lower(), str(info.value)


def test_missing_file(tmp_path: Path) -> None:
    missing = tmp_path / "nope.hdf5"
    with pytest.raises(BufferFileNotFoundError) as info:
        ReplayBuffer.load_hdf5(str(missing))
    assert isinstance(info.value, FileNotFoundError)
    assert isinstance(info.value, BufferFileError)
    assert isinstance(info.value, replaybuf.BufferFileError)
    assert "nope.hdf5" in str(info.value)


def test_directory_instead_of_a_file(tmp_path: Path) -> None:
    _assert_refused(tmp_path)


def test_empty_file(tmp_path: Path) -> None:
    path = tmp_path / "empty.hdf5"
    path.write_bytes(b"")
    _assert_refused(path)


@pytest.mark.parametrize("fraction", [0.5, 0.9, 0.1])
def test_truncated_file(tmp_path: Path, fraction: float) -> None:
    path = _saved(tmp_path)
    raw = path.read_bytes()
    path.write_bytes(raw[: int(len(raw) * fraction)])
    _assert_refused(path)


def test_random_bytes(tmp_path: Path) -> None:
    path = tmp_path / "noise.hdf5"
    path.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    _assert_refused(path)


def test_hdf5_file_that_is_not_ours(tmp_path: Path) -> None:
    path = tmp_path / "foreign.hdf5"
    with h5py.File(path, "w") as f:
        f.create_dataset("obs", data=np.zeros((4, 2)))
        f.attrs["format"] = "something-else"
    _assert_refused(path, "not a replaybuf")
    with h5py.File(path, "w"):
        pass  # a valid, empty HDF5 file
    _assert_refused(path, "not a replaybuf")


def _mimic_reference_file(path: Path) -> None:
    """The layout the reference's save_hdf5 writes: __dict__ with pickled leftovers."""
    with h5py.File(path, "w") as f:
        f.attrs["_size"] = 3
        f.attrs["maxsize"] = 5
        meta = f.create_group("_meta")
        meta.attrs["__data_type__"] = "Batch"
        for key, value in {
            "obs": np.zeros((5, 2)),
            "act": np.zeros(5, dtype=np.int64),
            "rew": np.zeros(5),
            "done": np.zeros(5, dtype=bool),
        }.items():
            meta.create_dataset(key, data=value).attrs["__data_type__"] = "ndarray"
        state = np.frombuffer(pickle.dumps(np.random.RandomState(0)), dtype=np.byte)
        f.create_dataset("_random_state", data=state).attrs["__data_type__"] = "RandomState"
        f.create_group("options").attrs["stack_num"] = 1


def test_reference_layout_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "reference.hdf5"
    _mimic_reference_file(path)
    _forbid_unpickling(monkeypatch)
    _assert_refused(path, "not a replaybuf")


@pytest.mark.skipif(not REFERENCE_PYTHON.exists(), reason="reference environment not installed")
def test_reference_save_hdf5_output_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "tianshou.hdf5"
    script = (
        "import sys, numpy as np\n"
        "from tianshou.data import Batch, ReplayBuffer\n"
        "b = ReplayBuffer(5)\n"
        "for i in range(3):\n"
        "    b.add(Batch(obs=np.array([i, i]), act=i, rew=1.0, terminated=False,\n"
        "                truncated=False, info={'k': i}))\n"
        "b.save_hdf5(sys.argv[1])\n"
    )
    done = subprocess.run(
        [str(REFERENCE_PYTHON), "-c", script, str(path)],
        capture_output=True,
        timeout=120,
        check=False,
    )
    if done.returncode != 0:
        pytest.skip(f"reference could not write a file: {done.stderr[-300:]!r}")
    _forbid_unpickling(monkeypatch)
    _assert_refused(path, "not a replaybuf")


def _edit(path: Path, fn: Any, seal: bool = True) -> Path:
    """Apply ``fn`` to the open file; then, by default, forge its checksums again so that
    the check under test, not the checksum, is what must refuse it."""
    with h5py.File(path, "a") as f:
        fn(f)
    if seal:
        try:
            reseal(path)
        except BufferFileError:
            pass  # not even a structure a checksum could cover: refused anyway
    return path


def test_newer_format_version(tmp_path: Path) -> None:
    path = _edit(_saved(tmp_path), lambda f: f.attrs.__setitem__("format_version", 99))
    _assert_refused(path, "99")


@pytest.mark.parametrize("version", ["one", 0, -3])
def test_invalid_format_version(tmp_path: Path, version: Any) -> None:
    path = _edit(_saved(tmp_path), lambda f: f.attrs.__setitem__("format_version", version))
    with pytest.raises(BufferFileError):
        ReplayBuffer.load_hdf5(str(path))


def test_unknown_buffer_class(tmp_path: Path) -> None:
    path = _edit(_saved(tmp_path), lambda f: f.attrs.__setitem__("buffer_class", "os.system"))
    _assert_refused(path, "os.system")


def test_buffer_class_of_the_wrong_kind(tmp_path: Path) -> None:
    path = _saved(tmp_path, "plain")
    _assert_refused(path, "replaybuffer", cls=VectorReplayBuffer)
    _assert_refused(path, None, cls=PrioritizedReplayBuffer)


@pytest.mark.parametrize("column", ["data/act", "data/obs/img", "data/info/sub/x"])
def test_column_with_the_wrong_number_of_rows(tmp_path: Path, column: str) -> None:
    def shorten(f: h5py.File) -> None:
        arr = f[column][()]
        del f[column]
        f.create_dataset(column, data=arr[:-1])

    path = _edit(_saved(tmp_path), shorten)
    _assert_refused(path, column.split("/", 1)[1])


def _set_dataset(name: str, value: Any) -> Any:
    def fn(f: h5py.File) -> None:
        del f[name]
        f.create_dataset(name, data=value)

    return fn


LANE_EDITS = {
    "lengths above capacity": _set_dataset("lanes/lengths", np.array([5, 4, 4])),
    "negative length": _set_dataset("lanes/lengths", np.array([-1, 4, 4])),
    "cursor out of range": _set_dataset("lanes/cursor", np.array([0, 4, 0])),
    "negative cursor": _set_dataset("lanes/cursor", np.array([0, -1, 0])),
    "last outside lane": _set_dataset("lanes/last", np.array([0, 9, 0])),
    "ep_start outside lane": _set_dataset("lanes/ep_start", np.array([0, 0, 4])),
    "wrong lane count": _set_dataset("lanes/cursor", np.array([0, 0])),
    "float lane state": _set_dataset("lanes/cursor", np.array([0.5, 0.0, 0.0])),
    "capacity mismatch": _set_dataset("lanes/capacity", np.array([4, 4, 5])),
    "lane state missing": lambda f: f["lanes"].__delitem__("ep_len"),
    "lanes group missing": lambda f: f.__delitem__("lanes"),
    "capacities invalid": _set_dataset("config/capacities", np.array([4, 0, 8])),
    "capacities not ints": _set_dataset("config/capacities", np.array([4.0, 4.0, 4.0])),
}


@pytest.mark.parametrize("case", list(LANE_EDITS))
def test_lane_state_out_of_range(tmp_path: Path, case: str) -> None:
    path = _edit(_saved(tmp_path), LANE_EDITS[case])
    _assert_refused(path)


def test_cursor_that_disagrees_with_a_partial_lane(tmp_path: Path) -> None:
    buf = VectorReplayBuffer(12, 3)
    _step(buf, 0)  # every lane holds one transition: cursor must be 1
    path = tmp_path / "partial.hdf5"
    buf.save_hdf5(str(path))
    _edit(path, _set_dataset("lanes/cursor", np.array([1, 3, 1])))
    _assert_refused(path)


def _replace_rng(f: h5py.File, value: Any) -> None:
    """Replace (or, with None, delete) every generator dataset, whatever the layout."""
    names: list[str] = []
    f["rng"].visit(
        lambda name: names.append(name) if isinstance(f["rng"][name], h5py.Dataset) else None
    )
    assert names
    for name in names:
        del f["rng"][name]
        if value is not None:
            f["rng"].create_dataset(name, data=value)


OTHER_EDITS = {
    "config attribute missing": lambda f: f["config"].attrs.__delitem__("stack_num"),
    "stack_num zero": lambda f: f["config"].attrs.__setitem__("stack_num", 0),
    "random_seed negative": lambda f: f["config"].attrs.__setitem__("random_seed", -5),
    "alpha negative": lambda f: f["config"].attrs.__setitem__("sampler.alpha", -1.0),
    "alpha text": lambda f: f["config"].attrs.__setitem__("sampler.alpha", "high"),
    "initial beta nan": lambda f: f["config"].attrs.__setitem__("sampler.beta", float("nan")),
    "beta nan": lambda f: f["sampler"].attrs.__setitem__("beta", float("nan")),
    "beta text": lambda f: f["sampler"].attrs.__setitem__("beta", "low"),
    "unknown sampler": lambda f: f["config"].attrs.__setitem__("sampler", "clairvoyant"),
    "unknown setting": lambda f: f["config"].attrs.__setitem__("turbo", True),
    "unknown sampler setting": lambda f: f["config"].attrs.__setitem__("sampler.gamma", 0.9),
    "unknown transform": lambda f: f["config"].attrs.__setitem__("transforms", "magic"),
    "rng group missing": lambda f: f.__delitem__("rng"),
    "rng emptied": lambda f: _replace_rng(f, None),
    "rng malformed": lambda f: _replace_rng(f, np.zeros(3, dtype=np.uint32)),
    "rng as text": lambda f: _replace_rng(f, np.array([b"seed"])),
    "priorities wrong shape": _set_dataset("sampler/priorities", np.ones(5)),
    "priorities negative": _set_dataset("sampler/priorities", -np.ones(12)),
    "priorities nan": _set_dataset("sampler/priorities", np.full(12, np.nan)),
    "priorities missing": lambda f: f["sampler"].__delitem__("priorities"),
    "sampler group missing": lambda f: f.__delitem__("sampler"),
    "generation negative": _set_dataset("lanes/generation", -np.ones(12, dtype=np.int64)),
    "generation wrong shape": _set_dataset("lanes/generation", np.zeros(3, dtype=np.int64)),
    "data group missing": lambda f: f.__delitem__("data"),
    "config is a dataset": lambda f: (f.__delitem__("config"), f.create_dataset("config", data=1)),
    "column is a group": lambda f: (f["data"].__delitem__("act"), f["data"].create_group("act")),
}


@pytest.mark.parametrize("case", list(OTHER_EDITS))
def test_damaged_parts_are_refused(tmp_path: Path, case: str) -> None:
    path = _edit(_saved(tmp_path), OTHER_EDITS[case])
    _assert_refused(path)


def test_priority_on_a_slot_that_holds_nothing_is_refused(tmp_path: Path) -> None:
    """Unstored slots have priority 0, else sampling returns slots without a transition."""
    buf = PrioritizedReplayBuffer(6, alpha=0.5, beta=0.5)
    for t in range(3):
        buf.add(dict(obs=t, act=0, rew=1.0, terminated=False, truncated=False))
    path = tmp_path / "prio.hdf5"
    buf.save_hdf5(str(path))

    def poison(f: h5py.File) -> None:
        f["sampler/priorities"][5] = 3.0

    _edit(path, poison)
    _assert_refused(path, None, cls=PrioritizedReplayBuffer)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), -1.0, 0.0])
def test_invalid_maximum_priority_is_refused(tmp_path: Path, value: float) -> None:
    """A loaded buffer whose first add would fail (NaN priority) must not load."""
    path = _edit(_saved(tmp_path), lambda f: f["sampler"].attrs.__setitem__("max_prio", value))
    _assert_refused(path, None, cls=PrioritizedVectorReplayBuffer)


@pytest.mark.parametrize("flag", ["ignore_obs_next", "sample_avail", "sampler.weight_norm"])
def test_flags_that_are_not_bools_are_refused(tmp_path: Path, flag: str) -> None:
    path = _edit(_saved(tmp_path), lambda f: f["config"].attrs.__setitem__(flag, "maybe"))
    _assert_refused(path)


@pytest.mark.parametrize("column", ["data", "data/done", "data/obs", "data/rew"])
def test_missing_columns_of_a_non_empty_buffer_are_refused(tmp_path: Path, column: str) -> None:
    """A file that says it stores transitions must carry their required columns."""

    def drop(f: h5py.File) -> None:
        del f[column]
        if column == "data":
            f.create_group("data")

    path = _edit(_saved(tmp_path, "plain"), drop)
    _assert_refused(path)


def test_done_that_contradicts_terminated_and_truncated(tmp_path: Path) -> None:
    path = _saved(tmp_path, "plain")

    def flip(f: h5py.File) -> None:
        f["data/done"][...] = ~f["data/done"][()]

    _edit(path, flip)
    try:
        loaded = ReplayBuffer.load_hdf5(str(path))
    except BufferFileError:
        return
    # If it loads, done must still be terminated | truncated.
    np.testing.assert_array_equal(loaded.done, loaded.terminated | loaded.truncated)


def test_dangling_link_in_the_data_is_refused(tmp_path: Path) -> None:
    path = _edit(
        _saved(tmp_path, "plain"),
        lambda f: f["data/info"].__setitem__("ghost", h5py.SoftLink("/nowhere")),
    )
    _assert_refused(path)


def test_external_link_in_the_data_is_refused(tmp_path: Path) -> None:
    """A link would make loading read another file's contents into the buffer."""
    other = _saved(tmp_path, "prio_vector", name="other.hdf5")

    def link(f: h5py.File) -> None:
        f["data/info"]["linked"] = h5py.ExternalLink(str(other), "/data/act")

    path = _edit(_saved(tmp_path), link)
    with pytest.raises(BufferFileError):
        ReplayBuffer.load_hdf5(str(path))


# -- loading never unpickles -------------------------------------------------------------------


def _forbid_unpickling(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("load_hdf5 unpickled something")

    monkeypatch.setattr(pickle, "loads", refuse)
    monkeypatch.setattr(pickle, "load", refuse)
    monkeypatch.setattr(pickle, "Unpickler", refuse)


class _Boom:
    def __reduce__(self) -> Any:
        return (os.system, ("echo pwned > /dev/null",))


PICKLE_BYTES = pickle.dumps(_Boom())


def test_opaque_dataset_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def add(f: h5py.File) -> None:
        rows = f["data/act"].shape[0]
        opaque = np.zeros(rows, dtype=np.dtype((np.void, len(PICKLE_BYTES))))
        for i in range(rows):
            opaque[i] = np.void(PICKLE_BYTES)
        f["data/info"].create_dataset("blob", data=opaque)

    path = _edit(_saved(tmp_path), add)
    _forbid_unpickling(monkeypatch)
    _assert_refused(path)


def test_object_dataset_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def add(f: h5py.File) -> None:
        rows = f["data/act"].shape[0]
        ds = f["data/info"].create_dataset("blob", (rows,), dtype=h5py.vlen_dtype(np.uint8))
        for i in range(rows):
            ds[i] = np.frombuffer(PICKLE_BYTES, dtype=np.uint8)

    path = _edit(_saved(tmp_path), add)
    _forbid_unpickling(monkeypatch)
    _assert_refused(path)


def test_pickle_looking_bytes_are_plain_data(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The reference's "pickled_ndarray" marker means nothing here: int8 bytes stay bytes."""
    payload = np.frombuffer(PICKLE_BYTES, dtype=np.int8)

    def add(f: h5py.File) -> None:
        rows = f["data/act"].shape[0]
        ds = f["data/info"].create_dataset("blob", data=np.tile(payload, (rows, 1)))
        ds.attrs["__data_type__"] = "pickled_ndarray"

    path = _edit(_saved(tmp_path), add)
    _forbid_unpickling(monkeypatch)
    try:
        loaded = PrioritizedVectorReplayBuffer.load_hdf5(str(path))
    except BufferFileError:
        return
    column = loaded.info.blob
    assert isinstance(column, np.ndarray) and column.dtype == np.int8
    np.testing.assert_array_equal(column[0], payload)


@pytest.mark.parametrize("kind", ["str", "unicode"])
def test_pickle_bytes_claimed_as_text(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, kind: str
) -> None:
    def add(f: h5py.File) -> None:
        rows = f["data/act"].shape[0]
        if kind == "str":
            ds = f["data/info"].create_dataset("blob", data=np.zeros(rows))  # not strings at all
        else:
            ds = f["data/info"].create_dataset("blob", data=np.array([PICKLE_BYTES] * rows))
        ds.attrs["kind"] = kind

    path = _edit(_saved(tmp_path), add)
    _forbid_unpickling(monkeypatch)
    _assert_refused(path)


# -- atomic saves ------------------------------------------------------------------------------


def _listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


@pytest.mark.parametrize("fail_after", [0, 3, 12])
def test_failed_save_leaves_the_old_file_and_no_temporary(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, fail_after: int
) -> None:
    path = _saved(tmp_path, "plain", name="buf.hdf5")
    before = path.read_bytes()
    listing = _listing(tmp_path)
    newer = _build("prio_vector")
    calls = {"n": 0}
    real = h5py.Group.create_dataset

    def flaky(self: h5py.Group, *args: Any, **kwargs: Any) -> Any:
        calls["n"] += 1
        if calls["n"] > fail_after:
            raise OSError("disk full (simulated)")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", flaky)
    with pytest.raises(OSError, match="simulated"):
        newer.save_hdf5(str(path))
    monkeypatch.undo()
    assert path.read_bytes() == before
    assert _listing(tmp_path) == listing
    assert type(ReplayBuffer.load_hdf5(str(path))) is ReplayBuffer


def test_failed_rename_leaves_the_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = _saved(tmp_path, "plain", name="buf.hdf5")
    before = path.read_bytes()
    listing = _listing(tmp_path)

    def broken(*args: Any, **kwargs: Any) -> None:
        raise OSError("rename failed (simulated)")

    monkeypatch.setattr(os, "replace", broken)
    with pytest.raises(OSError, match="simulated"):
        _build("vector").save_hdf5(str(path))
    monkeypatch.undo()
    assert path.read_bytes() == before and _listing(tmp_path) == listing


def test_interrupted_save_leaves_no_temporary(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    listing = _listing(tmp_path)

    def interrupt(self: h5py.Group, *args: Any, **kwargs: Any) -> Any:
        raise KeyboardInterrupt

    monkeypatch.setattr(h5py.Group, "create_dataset", interrupt)
    with pytest.raises(KeyboardInterrupt):
        _build("plain").save_hdf5(str(tmp_path / "new.hdf5"))
    monkeypatch.undo()
    assert _listing(tmp_path) == listing


def test_saving_python_objects_is_refused_before_touching_the_target(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    buf = ReplayBuffer(4)
    objects = np.empty(1, dtype=object)
    objects[0] = {"a": 1, "opaque": object()}  # plain data would be saved as JSON
    for _ in range(2):
        buf.add(
            dict(
                obs=np.zeros((1, 2)),
                act=np.zeros(1, dtype=np.int64),
                rew=np.zeros(1),
                terminated=np.zeros(1, dtype=bool),
                truncated=np.zeros(1, dtype=bool),
                info={"payload": objects},
            ),
            buffer_ids=[0],
        )
    assert buf.info.payload.dtype == object
    target = tmp_path / "objects.hdf5"
    # Nothing may be created, not even a temporary file.
    monkeypatch.setattr(h5py, "File", lambda *a, **k: pytest.fail("opened an HDF5 file"))
    with pytest.raises(TypeError, match="payload"):
        buf.save_hdf5(str(target))
    monkeypatch.undo()
    assert _listing(tmp_path) == []
    # An existing file at the target stays as it was.
    target.write_bytes(b"previous contents")
    with pytest.raises(TypeError):
        buf.save_hdf5(str(target))
    assert target.read_bytes() == b"previous contents"
    assert _listing(tmp_path) == ["objects.hdf5"]


def test_unknown_compression_is_refused_before_touching_the_target(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="compression"):
        _build("plain").save_hdf5(str(tmp_path / "x.hdf5"), compression="zip")
    assert _listing(tmp_path) == []


def test_saved_file_is_plain_hdf5_without_pickles(tmp_path: Path) -> None:
    path = _saved(tmp_path)
    kinds: set[str] = set()

    def visit(name: str, obj: Any) -> None:
        if isinstance(obj, h5py.Dataset):
            kinds.add(obj.dtype.kind)
            assert "__data_type__" not in obj.attrs

    with h5py.File(path, "r") as f:
        f.visititems(visit)
        assert f.attrs["format"] == "replaybuf-buffer"
        assert int(f.attrs["format_version"]) >= 1
        assert f.attrs["buffer_class"] == "PrioritizedVectorReplayBuffer"
    assert kinds <= set("biuf")


def test_overwriting_with_save_replaces_the_file(tmp_path: Path) -> None:
    path = _saved(tmp_path, "plain", name="buf.hdf5")
    _build("prio").save_hdf5(str(path))
    assert type(ReplayBuffer.load_hdf5(str(path))) is PrioritizedReplayBuffer
    assert _listing(tmp_path) == ["buf.hdf5"]


def test_copy_of_a_file_loads_the_same(tmp_path: Path) -> None:
    path = _saved(tmp_path)
    copy = tmp_path / "copy.hdf5"
    shutil.copy(path, copy)
    a = PrioritizedVectorReplayBuffer.load_hdf5(str(path))
    b = PrioritizedVectorReplayBuffer.load_hdf5(str(copy))
    _assert_same_buffer(a, b)


def test_a_key_with_a_slash_is_refused_before_saving(tmp_path: Path) -> None:
    buf = ReplayBuffer(3)
    buf.add(dict(obs=1, act=0, rew=0.0, terminated=False, truncated=False, info={"a/b": 1}))
    path = tmp_path / "slash.h5"
    with pytest.raises(ValueError, match="a/b"):
        buf.save_hdf5(str(path))
    assert not path.exists()
