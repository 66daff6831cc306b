"""Hostile and broken files, by class: nothing outside the file is read, nothing is trusted
before it is checked, no state that contradicts itself loads, no corruption goes unnoticed,
and saves leave nothing behind.

Edits that probe one check are re-sealed (their checksums forged again, ``_reseal``), so
the check under test is what must refuse them; unsealed edits must be caught by the
checksums themselves.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from _reseal import reseal
from _state import assert_states_equal
from replaybuf import (
    Batch,
    BufferFileError,
    PrioritizedVectorReplayBuffer,
    ReplayBuffer,
    VectorReplayBuffer,
)
from replaybuf.core import atomic


def _filled(kind: str = "vector", steps: int = 5) -> Any:
    if kind == "prio":
        buf: Any = PrioritizedVectorReplayBuffer(12, 3, alpha=0.6, beta=0.4)
    else:
        buf = VectorReplayBuffer(12, 3, stack_num=2)
    for t in range(steps):
        ts = np.arange(3) * 10 + t
        buf.add(
            Batch(
                obs=np.stack([ts, -ts], 1).astype(np.float32),
                act=ts,
                rew=ts.astype(float),
                terminated=ts % 4 == 3,
                truncated=np.zeros(3, bool),
                info={"tag": np.array([f"t{x}" for x in ts], dtype=object)},
            )
        )
    return buf


def _saved(tmp_path: Path, kind: str = "vector", steps: int = 5) -> Path:
    path = tmp_path / f"{kind}.h5"
    _filled(kind, steps).save_hdf5(str(path))
    return path


def _edit(path: Path, fn: Any, seal: bool = True) -> Path:
    with h5py.File(path, "a") as f:
        fn(f)
    if seal:
        with contextlib.suppress(BufferFileError):
            reseal(path)
    return path


def _refused(path: Path, needle: str, **kwargs: Any) -> None:
    with pytest.raises(BufferFileError) as info:
        ReplayBuffer.load_hdf5(str(path), **kwargs)
    assert needle in str(info.value), str(info.value)


def _datasets_read(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The names of the datasets whose data h5py reads from now on (the loader's two ways)."""
    names: list[str] = []
    getitem, read_direct = h5py.Dataset.__getitem__, h5py.Dataset.read_direct

    def spy_getitem(self: h5py.Dataset, *args: Any, **kwargs: Any) -> Any:
        names.append(self.name)
        return getitem(self, *args, **kwargs)

    def spy_read_direct(self: h5py.Dataset, *args: Any, **kwargs: Any) -> Any:
        names.append(self.name)
        return read_direct(self, *args, **kwargs)

    monkeypatch.setattr(h5py.Dataset, "__getitem__", spy_getitem)
    monkeypatch.setattr(h5py.Dataset, "read_direct", spy_read_direct)
    return names


# -- files that reach outside themselves ---------------------------------------------------


def _replace(f: h5py.File, path: str, make: Any) -> None:
    del f[path]
    make(f, path)


def test_external_raw_storage_is_refused(tmp_path: Path) -> None:
    secret = tmp_path / "secret.bin"
    secret.write_bytes(np.arange(12, dtype=np.int64).tobytes())
    path = _saved(tmp_path)
    _edit(
        path,
        lambda f: _replace(
            f,
            "data/act",
            lambda g, p: g.create_dataset(p, (12,), np.int64, external=[(str(secret), 0, 96)]),
        ),
    )
    _refused(path, "external files")


def test_virtual_datasets_are_refused(tmp_path: Path) -> None:
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as g:
        g["x"] = np.arange(12, dtype=np.int64)
    path = _saved(tmp_path)

    def virtual(f: h5py.File, p: str) -> None:
        layout = h5py.VirtualLayout(shape=(12,), dtype=np.int64)
        layout[:] = h5py.VirtualSource(str(other), "x", shape=(12,))
        f.create_virtual_dataset(p, layout)

    _edit(path, lambda f: _replace(f, "data/act", virtual))
    _refused(path, "virtual dataset")


@pytest.mark.parametrize(
    "where", ["lanes/cursor", "rng/keys", "sampler/priorities", "config/capacities"]
)
@pytest.mark.parametrize("link", ["soft", "external"])
def test_links_anywhere_are_refused(tmp_path: Path, where: str, link: str) -> None:
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as g:
        g["x"] = np.zeros(3, dtype=np.int64)
    path = _saved(tmp_path, "prio")

    def make(f: h5py.File, p: str) -> None:
        f[p] = (
            h5py.SoftLink("/lanes/lengths")
            if link == "soft"
            else h5py.ExternalLink(str(other), "/x")
        )

    _edit(path, lambda f: _replace(f, where, make))
    _refused(path, "Link; buffer files hold only data")


# -- sizes are checked before anything is read ------------------------------------------------


def test_a_huge_declared_column_is_refused_before_reading(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = _saved(tmp_path)

    def huge(f: h5py.File, p: str) -> None:
        f.create_dataset(p, shape=(12, 10**9), dtype=np.float64, chunks=(1, 1024))

    _edit(path, lambda f: _replace(f, "data/obs", huge))
    reads = _datasets_read(monkeypatch)
    _refused(path, "GiB of memory")
    assert reads and "/data/obs" not in reads  # other datasets were read, not this one


def test_huge_capacities_are_refused_before_allocating(tmp_path: Path) -> None:
    path = _saved(tmp_path)
    _edit(
        path,
        lambda f: _replace(
            f, "config/capacities", lambda g, p: g.create_dataset(p, data=np.array([10**12] * 3))
        ),
    )
    _refused(path, "")  # refused however it is detected; fast and without MemoryError


def test_a_huge_declared_state_array_is_refused_before_reading(tmp_path: Path) -> None:
    path = _saved(tmp_path)
    _edit(
        path,
        lambda f: _replace(
            f,
            "lanes/cursor",
            lambda g, p: g.create_dataset(p, shape=(10**10,), dtype=np.int64, chunks=(1024,)),
        ),
    )
    _refused(path, "more than it can hold")


def test_max_bytes_bounds_the_columns(tmp_path: Path) -> None:
    path = _saved(tmp_path)
    _refused(path, "max_bytes", max_bytes=100)
    assert len(ReplayBuffer.load_hdf5(str(path), max_bytes=10**6)) == 12


def test_a_compressed_bomb_is_refused_before_decompressing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """1 GB of zeros in a file of a few hundred kB: more than the allowed memory."""
    buf = ReplayBuffer(10)
    path = tmp_path / "bomb.h5"
    for t in range(3):
        buf.add(dict(obs=np.zeros(4), act=t, rew=0.0, terminated=False, truncated=False))
    buf.save_hdf5(str(path))

    def bomb(f: h5py.File, p: str) -> None:
        ds = f.create_dataset(
            p, shape=(10, 12_500_000), dtype=np.float64, chunks=(1, 1 << 20), compression="gzip"
        )
        for row in range(3):
            ds[row] = 0.0

    _edit(path, lambda f: _replace(f, "data/obs", bomb))
    assert path.stat().st_size < 5_000_000
    reads = _datasets_read(monkeypatch)
    _refused(path, "max_bytes", max_bytes=10**8)
    assert reads and "/data/obs" not in reads  # nothing of it decompressed


# -- structure ----------------------------------------------------------------------------------


@pytest.mark.parametrize("where", ["lanes", "rng", "sampler", "data", "config", "data/info"])
def test_a_group_replaced_by_a_dataset_is_refused(tmp_path: Path, where: str) -> None:
    path = _saved(tmp_path, "prio")
    _edit(path, lambda f: _replace(f, where, lambda g, p: g.create_dataset(p, data=np.zeros(3))))
    _refused(path, "")


@pytest.mark.parametrize("where", ["lanes/cursor", "rng/pos", "data/act", "config/capacities"])
def test_a_dataset_replaced_by_a_group_is_refused(tmp_path: Path, where: str) -> None:
    path = _saved(tmp_path)
    _edit(path, lambda f: _replace(f, where, lambda g, p: g.create_group(p)))
    _refused(path, "")


def test_unknown_objects_are_refused(tmp_path: Path) -> None:
    path = _saved(tmp_path)
    _edit(path, lambda f: f.create_dataset("payload", data=np.zeros(3)))
    _refused(path, "does not have")


def test_inspect_reports_a_broken_file_in_one_line(tmp_path: Path) -> None:
    path = _saved(tmp_path)
    _edit(path, lambda f: _replace(f, "lanes", lambda g, p: g.create_dataset(p, data=1)))
    done = subprocess.run(
        [sys.executable, "-m", "replaybuf", "inspect", str(path)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 2 and "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="no FIFOs here")
def test_a_fifo_is_refused_without_hanging(tmp_path: Path) -> None:
    fifo = tmp_path / "pipe.h5"
    os.mkfifo(fifo)
    code = (
        "from replaybuf import ReplayBuffer\n"
        f"try:\n    ReplayBuffer.load_hdf5({str(fifo)!r})\n"
        "except Exception as e:\n    print(type(e).__name__, e)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert "BufferFileError" in done.stdout and "not a regular file" in done.stdout


def test_a_device_or_folder_is_refused(tmp_path: Path) -> None:
    if Path("/dev/null").exists():
        _refused(Path("/dev/null"), "not a regular file")
    _refused(tmp_path, "not a regular file")


# -- state that contradicts itself ------------------------------------------------------------


def _set(name: str, value: Any) -> Any:
    def fn(f: h5py.File) -> None:
        del f[name]
        f.create_dataset(name, data=value)

    return fn


def _set_attr(group: str, key: str, value: Any) -> Any:
    return lambda f: f[group].attrs.__setitem__(key, value)


CONTRADICTIONS = {
    "last is not before the cursor": _set("lanes/last", np.array([0, 1, 1])),
    "negative episode length": _set("lanes/ep_len", np.array([-1, 0, 0])),
    "episode start on an empty slot": _set("lanes/ep_start", np.array([3, 2, 2])),
    "generator position NaN": _set("rng/pos", np.array([np.nan] * 4)),
    "generator position past 624": _set("rng/pos", np.array([625, 0, 0, 0])),
    "generator words beyond 32 bits": _set("rng/keys", np.full((4, 624), 2**40)),
    "gauss NaN": _set("rng/gauss", np.full((4, 2), np.nan)),
    "infinite priority": _set("sampler/priorities", np.full(12, np.inf)),
    "zero priority for a stored slot": _set("sampler/priorities", np.zeros(12)),
    "priority for an empty slot": _set("sampler/priorities", np.ones(12)),
    "priorities whose total overflows": _set("sampler/priorities", np.full(12, 1e308)),
    "maximum priority infinite": _set_attr("sampler", "max_prio", np.inf),
    "writes negative": _set_attr("lanes", "writes", -3),
    "stack_num huge": _set_attr("config", "stack_num", 10**9),
    "random seed past 32 bits": _set_attr("config", "random_seed", 2**40),
    "alpha zero": _set_attr("config", "sampler.alpha", 0.0),
    "rewards as strings": _set("data/rew", np.array([b"r"] * 12)),
    "flags as ints": _set("data/terminated", np.zeros(12, dtype=np.int64)),
    "done contradicts its flags": _set("data/done", np.ones(12, dtype=bool)),
}


@pytest.mark.parametrize("case", sorted(CONTRADICTIONS))
def test_contradictory_state_is_refused(tmp_path: Path, case: str) -> None:
    path = _edit(_saved(tmp_path, "prio", steps=2), CONTRADICTIONS[case])
    with pytest.raises(BufferFileError) as info:
        ReplayBuffer.load_hdf5(str(path))
    assert "checksum" not in str(info.value)  # the state check, not the seal, refused it


def test_a_maximum_priority_that_overflows_for_new_transitions_is_refused(tmp_path: Path) -> None:
    buf = PrioritizedVectorReplayBuffer(6, 2, alpha=2.0, beta=0.4)
    buf.add(
        Batch(obs=np.zeros((2, 1)), act=np.zeros(2, int), rew=np.zeros(2),
              terminated=np.zeros(2, bool), truncated=np.zeros(2, bool))
    )  # fmt: skip
    path = tmp_path / "max.h5"
    buf.save_hdf5(str(path))
    _edit(path, _set_attr("sampler", "max_prio", 1e200))  # 1e200 ** 2 is inf
    _refused(path, "max_prio")


# -- corruption ------------------------------------------------------------------------------------


UNSEALED = {
    "a data value": lambda f: f["data/act"].__setitem__(3, 99),
    "a string": lambda f: f["data/info/tag"].__setitem__(0, "x"),
    "a lane pointer": lambda f: f["lanes/cursor"].__setitem__(0, 2),
    "a priority": lambda f: f["sampler/priorities"].__setitem__(0, 0.5),
    "a setting": _set_attr("config", "stack_num", 3),
    "the sampler's beta": _set_attr("sampler", "beta", 0.5),
    "a dataset's shape": _set("rng/gauss", np.zeros((4, 3))),
}


@pytest.mark.parametrize("case", sorted(UNSEALED))
def test_unsealed_changes_are_detected(tmp_path: Path, case: str) -> None:
    path = _edit(_saved(tmp_path, "prio"), UNSEALED[case], seal=False)
    _refused(path, "checksum")


_FLIP_RUNNER = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    from replaybuf import ReplayBuffer, BufferFileError
    sys.path.insert(0, sys.argv[3])
    from _state import assert_states_equal
    original = ReplayBuffer.load_hdf5(sys.argv[1]).state_dict()
    raw = open(sys.argv[1], "rb").read()
    out = {"detected": 0, "same": 0, "silent": []}
    for pos in json.loads(sys.argv[2]):
        data = bytearray(raw)
        data[pos] ^= 0xFF
        open(sys.argv[1] + ".flip", "wb").write(data)
        try:
            loaded = ReplayBuffer.load_hdf5(sys.argv[1] + ".flip").state_dict()
        except BufferFileError:
            out["detected"] += 1
            continue
        try:
            assert_states_equal(loaded, original)
            out["same"] += 1
        except AssertionError:
            out["silent"].append(pos)
    print(json.dumps(out))
    """
)


def test_a_seeded_sample_of_byte_flips_is_never_silent(tmp_path: Path) -> None:
    """A small sample of benchmarks/byteflip_sweep.py: every flip is refused or harmless."""
    path = _saved(tmp_path, "prio")
    size = path.stat().st_size
    positions = sorted(np.random.default_rng(1234).choice(size, 120, replace=False).tolist())
    done = subprocess.run(
        [
            sys.executable,
            "-c",
            _FLIP_RUNNER,
            str(path),
            json.dumps(positions),
            str(Path(__file__).parent),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["silent"] == [], result
    # Flips in free space or in rows of empty slots change nothing; all others are caught.
    assert result["detected"] > 0 and result["detected"] + result["same"] == len(positions)


def test_a_structural_fuzz_of_saved_files_is_always_refused_or_equal(tmp_path: Path) -> None:
    """Seeded structural edits (delete, retype, reshape, re-attribute), sealed and not."""
    rng = np.random.default_rng(99)
    base = _saved(tmp_path, "prio")
    original = ReplayBuffer.load_hdf5(str(base)).state_dict()
    with h5py.File(base, "r") as f:
        names: list[str] = []
        f.visit(names.append)
    for trial in range(40):
        path = tmp_path / f"fuzz{trial}.h5"
        path.write_bytes(base.read_bytes())
        name = names[int(rng.integers(len(names)))]
        action = int(rng.integers(4))

        def mutate(f: h5py.File, name: str = name, action: int = action) -> None:
            obj = f[name]
            if action == 0:
                del f[name]
            elif action == 1 and isinstance(obj, h5py.Dataset):
                value = obj[()]
                del f[name]
                f.create_dataset(name, data=np.asarray(value).astype(np.float16))
            elif action == 2 and isinstance(obj, h5py.Dataset) and obj.shape:
                value = obj[()]
                del f[name]
                f.create_dataset(name, data=np.concatenate([value, value[:1]]))
            else:
                obj.attrs["intruder"] = 1

        sealed = bool(trial % 2)
        _edit(path, mutate, seal=sealed)
        try:
            buf = ReplayBuffer.load_hdf5(str(path))
        except BufferFileError:
            continue
        if not sealed:  # an unsealed change that loads must have changed nothing
            assert_states_equal(buf.state_dict(), original)
            continue
        # A forged file that loads is a consistent buffer: it samples and round-trips.
        buf.sample(8)
        again = tmp_path / f"again{trial}.h5"
        buf.save_hdf5(str(again))
        assert_states_equal(ReplayBuffer.load_hdf5(str(again)).state_dict(), buf.state_dict())


# -- saves ------------------------------------------------------------------------------------


def test_a_saved_file_has_the_permissions_of_a_new_file(tmp_path: Path) -> None:
    old = os.umask(0o022)
    try:
        path = _saved(tmp_path)
    finally:
        os.umask(old)
    assert (path.stat().st_mode & 0o777) == 0o644


def test_saving_through_a_symlink_replaces_its_target(tmp_path: Path) -> None:
    real = tmp_path / "real.h5"
    link = tmp_path / "link.h5"
    ReplayBuffer(3).save_hdf5(str(real))
    link.symlink_to(real)
    _filled().save_hdf5(str(link))
    assert link.is_symlink() and len(ReplayBuffer.load_hdf5(str(real))) == 12


def test_temporary_files_of_killed_saves_are_cleaned_up(tmp_path: Path) -> None:
    target = tmp_path / "buf.h5"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f".buf.h5.{dead.pid}.{'ab' * 8}.tmp"
    stale.write_bytes(b"half a save")
    live = tmp_path / f".buf.h5.{os.getppid()}.{'cd' * 8}.tmp"  # a running process's save
    live.write_bytes(b"in progress")
    other = tmp_path / f".other.h5.{dead.pid}.{'ef' * 8}.tmp"
    other.write_bytes(b"another file's")
    _filled().save_hdf5(str(target))
    assert not stale.exists() and live.exists() and other.exists()
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")) == sorted(
        [live.name, other.name]
    )


def test_a_save_killed_half_way_leaves_the_old_file_and_its_debris_goes_next_time(
    tmp_path: Path,
) -> None:
    target = tmp_path / "big.h5"
    ReplayBuffer(3).save_hdf5(str(target))
    before = target.read_bytes()
    code = textwrap.dedent(
        f"""
        import numpy as np, os, signal, types
        from replaybuf import ReplayBuffer
        from replaybuf.core import atomic
        n = 3_000_000
        b = ReplayBuffer.from_data(obs=np.random.rand(n, 8), act=np.zeros(n, int),
            rew=np.zeros(n), terminated=np.zeros(n, bool), truncated=np.zeros(n, bool))

        class NoRename(types.ModuleType):
            # However slowly the parent sees the temporary file, this save never gets as
            # far as its rename: it is killed while writing, or at the latest waiting here.
            replace = staticmethod(lambda *args: signal.pause())
            def __getattr__(self, name):
                return getattr(os, name)

        atomic.os = NoRename("os")
        print("ready", flush=True)
        b.save_hdf5({str(target)!r})
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
    deadline = time.monotonic() + 300  # a hang, not slowness, is what this bounds
    while not any(p.name.endswith(".tmp") for p in tmp_path.iterdir()):
        assert time.monotonic() < deadline and proc.poll() is None, "no save under way"
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert target.read_bytes() == before  # the old file, untouched
    ReplayBuffer(3).save_hdf5(str(target))
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_the_folder_is_synced_after_the_rename(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    synced: list[bool] = []
    real_fsync = os.fsync

    def record(fd: int) -> None:
        synced.append(
            os.path.isdir(f"/proc/self/fd/{fd}") if os.path.exists("/proc/self/fd") else True
        )
        real_fsync(fd)

    monkeypatch.setattr(atomic.os, "fsync", record)
    _saved(tmp_path)
    assert synced[-1] is True and False in synced  # the file first, the folder last


def test_a_sparse_buffer_saves_a_small_file(tmp_path: Path) -> None:
    buf = ReplayBuffer(2_000_000)
    for t in range(10):
        buf.add(
            dict(obs=np.full(8, t, np.float64), act=t, rew=1.0, terminated=False, truncated=False)
        )
    path = tmp_path / "sparse.h5"
    buf.save_hdf5(str(path))
    assert path.stat().st_size < 2_000_000  # the full columns would be 2e6 * 90 bytes
    loaded = ReplayBuffer.load_hdf5(str(path))
    assert_states_equal(loaded.state_dict(), buf.state_dict())


def test_none_in_a_string_column_round_trips(tmp_path: Path) -> None:
    buf = ReplayBuffer(4)
    for tag in ("a", None, "", "é"):
        buf.add(dict(obs=0, act=0, rew=0.0, terminated=False, truncated=False, info={"tag": tag}))
    path = tmp_path / "tags.h5"
    buf.save_hdf5(str(path))
    assert ReplayBuffer.load_hdf5(str(path)).info.tag.tolist() == ["a", None, "", "é"]
