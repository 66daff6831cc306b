"""Files cannot make loading take memory they do not hold, and memory that cannot be had
is a ``BufferFileError`` naming the column and its bytes, never a ``MemoryError``.

- A small file may declare a huge column whose chunks were never written (HDF5 would
  hand out its fill value for them, and loading would allocate and fill it): declared
  data that is not stored in the file, where rows are to be read, is damage. Checked
  for replaybuf's own files and Tianshou's, chunked and contiguous, before anything is
  allocated; the cases that would allocate gigabytes if the check failed run in a child
  process with a 3 GiB address-space limit.
- The default budget (``max_bytes``) is what this process can allocate: the least of
  its address-space limit, its cgroup's limit and the available memory.
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from _limited import run_limited
from _reseal import reseal
from replaybuf import BufferFileError, ComposedReplayBuffer, ReplayBuffer
from replaybuf.core.backing import RamBacking
from replaybuf.io import safety

TIANSHOU = Path(__file__).parent / "data" / "tianshou_2.0.1"
HUGE = 1 << 34  # 16 GiB declared; under the physical memory of many machines
LOAD_IN_CHILD = """
import json, sys
from replaybuf import BufferFileError, ComposedReplayBuffer
try:
    ComposedReplayBuffer.load_hdf5(sys.argv[1], max_bytes=int(sys.argv[2]) or None)
    print("RESULT", json.dumps(["loaded", ""]))
except BufferFileError as exc:
    print("RESULT", json.dumps(["refused", str(exc)]))
except MemoryError as exc:
    print("RESULT", json.dumps(["MemoryError", str(exc)]))
"""


def _load_in_child(path: Path, max_bytes: int = 1 << 50) -> tuple[str, str]:
    """How loading ``path`` ends in a child with 3 GiB of address space (max_bytes=0: default)."""
    child = run_limited(LOAD_IN_CHILD, str(path), str(max_bytes), mem=3 << 30, timeout=300)
    assert child.returncode == 0 and len(child.results) == 1, child.stderr[-2000:]
    outcome, message = child.results[0]
    return outcome, message


def _own_file(tmp_path: Path, rows: int = 8, stored: int = 8) -> Path:
    buf = ReplayBuffer(rows)
    for t in range(stored):
        buf.add({"obs": np.full(2, t, np.float32), "act": t, "rew": 1.0, "terminated": False,
                 "truncated": False})  # fmt: skip
    path = tmp_path / "own.h5"
    buf.save_hdf5(str(path))
    return path


def _replace(path: Path, key: str, **create: Any) -> h5py.Dataset:
    with h5py.File(path, "r+") as f:
        attrs = dict(f[key].attrs)
        del f[key]
        ds = f.create_dataset(key, **create)
        for k, v in attrs.items():
            ds.attrs[k] = v
    return ds


# -- declared, never written ---------------------------------------------------------------------


def test_own_file_declaring_a_huge_column_it_never_wrote(tmp_path: Path) -> None:
    path = _own_file(tmp_path)
    # 8 rows of 2**31 float64: 16 GiB, in 8 MiB chunks of which none was written
    _replace(path, "data/obs", shape=(8, HUGE // 64), dtype="<f8", chunks=(1, 1 << 20))
    reseal(path)
    assert path.stat().st_size < 64 << 10
    outcome, message = _load_in_child(path)
    assert outcome == "refused"
    assert "'data/obs'" in message and "never written" in message, message


def test_own_file_missing_chunks_of_stored_rows(tmp_path: Path) -> None:
    path = _own_file(tmp_path, rows=8, stored=4)
    with h5py.File(path, "r+") as f:
        obs = f["data/obs"][()]
    _replace(path, "data/obs", shape=obs.shape, dtype=obs.dtype, chunks=(2, 2))
    with h5py.File(path, "r+") as f:
        f["data/obs"][:2] = obs[:2]
        f["data/obs"][4:] = obs[4:]  # chunks of empty slots, written; rows 2 and 3 are not
    reseal(path)
    with pytest.raises(BufferFileError, match=r"'data/obs' declares rows 2 to 3 .*never written"):
        ReplayBuffer.load_hdf5(str(path))
    with h5py.File(path, "r+") as f:
        del f["data/obs"]
        f.create_dataset("data/obs", shape=obs.shape, dtype=obs.dtype, chunks=(2, 2))
        f["data/obs"][:2] = obs[:2]  # fewer chunks than the stored rows need
    reseal(path)
    with pytest.raises(BufferFileError, match=r"need 2 chunks; the file holds 1"):
        ReplayBuffer.load_hdf5(str(path))
    with h5py.File(path, "r+") as f:
        f["data/obs"][2:4] = obs[2:4]
    reseal(path)
    np.testing.assert_array_equal(ReplayBuffer.load_hdf5(str(path)).obs[:4], obs[:4])


def test_chunks_of_empty_slots_need_not_be_written(tmp_path: Path) -> None:
    buf = ReplayBuffer(20_000)
    for t in range(3):  # 3 of 20000 slots (5 MiB of obs): only their chunk is written
        buf.add({"obs": np.full(64, t, np.float32), "act": t, "rew": 1.0, "terminated": False,
                 "truncated": False})  # fmt: skip
    path = tmp_path / "sparse.h5"
    buf.save_hdf5(str(path))
    with h5py.File(path) as f:
        ds = f["data/obs"]
        assert ds.id.get_num_chunks() < -(-20_000 // ds.chunks[0])
    np.testing.assert_array_equal(ReplayBuffer.load_hdf5(str(path)).obs[:3], buf.obs[:3])


def test_tianshou_file_declaring_a_contiguous_column_it_never_wrote(tmp_path: Path) -> None:
    path = tmp_path / "ts.h5"
    shutil.copyfile(TIANSHOU / "plain.h5", path)
    _replace(path, "_meta/obs", shape=(10, HUGE // 80), dtype="<f8")  # late allocation
    outcome, message = _load_in_child(path)
    assert outcome == "refused"
    assert "'_meta/obs'" in message and "never written" in message, message


def test_tianshou_file_with_compressed_columns_missing_chunks(tmp_path: Path) -> None:
    path = tmp_path / "ts.h5"
    shutil.copyfile(TIANSHOU / "plain.h5", path)
    with h5py.File(path) as f:
        obs = f["_meta/obs"][()]
    _replace(path, "_meta/obs", shape=obs.shape, dtype=obs.dtype, chunks=(5, 3), compression="gzip")
    with h5py.File(path, "r+") as f:
        f["_meta/obs"][:5] = obs[:5]
    with pytest.raises(
        BufferFileError, match=r"'_meta/obs' declares .* need 2 chunks; the file holds 1"
    ):
        ComposedReplayBuffer.load_hdf5(str(path))
    with h5py.File(path, "r+") as f:
        f["_meta/obs"][5:] = obs[5:]
    np.testing.assert_array_equal(ComposedReplayBuffer.load_hdf5(str(path)).obs, obs)


def test_tianshou_pickle_declared_but_never_written(tmp_path: Path) -> None:
    path = tmp_path / "ts.h5"
    shutil.copyfile(TIANSHOU / "plain.h5", path)
    _replace(path, "_random_state", shape=(1 << 30,), dtype="|i1")  # 1 GiB of nothing
    outcome, message = _load_in_child(path)
    assert outcome == "refused"
    assert "'_random_state'" in message and "never written" in message, message


# -- the budget ----------------------------------------------------------------------------------


def test_default_budget_is_what_the_process_can_allocate(tmp_path: Path) -> None:
    child = run_limited(
        """
        import json
        from replaybuf.io.safety import memory_budget
        print("RESULT", json.dumps(memory_budget()))
        """,
        mem=2 << 30,
    )
    assert child.returncode == 0, child.stderr[-2000:]
    assert 0 < child.results[0] < 2 << 30  # the address-space limit, less what is mapped
    # Stored for real, within the machine's memory but beyond that limit: refused by name.
    path = _own_file(tmp_path)
    _replace(path, "data/obs", shape=(8, (3 << 30) // 32), dtype="<f4", chunks=(8, 1 << 18))
    with h5py.File(path, "r+") as f:
        f["data/obs"][:, :1] = 1.0  # one value per chunk: every chunk is written, compressed
    reseal(path)
    outcome, message = _load_in_child(path, max_bytes=0)
    assert outcome == "refused"
    assert "GiB of memory" in message and "max_bytes" in message, message


def test_budget_is_the_least_of_its_sources(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(safety, "_rlimit_left", lambda: 5 << 30)
    monkeypatch.setattr(safety, "_cgroup_left", lambda: 3 << 30)
    monkeypatch.setattr(safety, "_meminfo_available", lambda: 4 << 30)
    assert safety.memory_budget() == 3 << 30
    monkeypatch.setattr(safety, "_cgroup_left", lambda: None)
    assert safety.memory_budget() == 4 << 30
    monkeypatch.setattr(safety, "_rlimit_left", lambda: -(1 << 20))  # over its limit already
    assert safety.memory_budget() == 0
    for name in ("_rlimit_left", "_cgroup_left", "_meminfo_available"):
        monkeypatch.setattr(safety, name, lambda: None)
    assert safety.memory_budget() > 0  # the physical memory


def test_cgroup_limits_are_read(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    values = {"/sys/fs/cgroup/memory.max": "1073741824\n", "/sys/fs/cgroup/memory.current": "1000"}
    monkeypatch.setattr(safety, "_read_int", lambda p: _parse(values.get(p)))
    assert safety._cgroup_left() == (1 << 30) - 1000
    values["/sys/fs/cgroup/memory.max"] = "max"
    assert safety._cgroup_left() is None
    values = {"/sys/fs/cgroup/memory/memory.limit_in_bytes": "2147483648",
              "/sys/fs/cgroup/memory/memory.usage_in_bytes": "1048576"}  # fmt: skip
    assert safety._cgroup_left() == (2 << 30) - (1 << 20)


def _parse(text: str | None) -> int | None:
    if text is None:
        return None
    text = text.strip()
    return safety._UNLIMITED if text == "max" else int(text)


# -- memory that cannot be had --------------------------------------------------------------------


@pytest.mark.parametrize("source", ["own", "tianshou"])
def test_memory_error_while_loading_is_a_buffer_file_error_naming_the_column(
    source: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = _own_file(tmp_path) if source == "own" else TIANSHOU / "plain.h5"
    real = RamBacking.allocate

    def allocate(self: Any, name: str, shape: Any, dtype: Any, fill: Any = 0) -> np.ndarray:
        if name == "columns/obs":
            raise MemoryError
        return real(self, name, shape, dtype, fill)

    monkeypatch.setattr(RamBacking, "allocate", allocate)
    with pytest.raises(BufferFileError) as info:
        ComposedReplayBuffer.load_hdf5(str(path))
    message = str(info.value)
    rows, width = (8, 2) if source == "own" else (10, 3)
    assert "key 'obs'" in message and f"{rows * width * 4} bytes" in message, message
