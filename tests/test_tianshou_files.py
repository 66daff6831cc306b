"""Files written by Tianshou 2.0.1's ``save_hdf5`` load into replaybuf buffers, running nothing.

Two sources: buffers the real reference builds and saves in this run (``tianshou``
extra; :func:`build` in ``tests/data/make_tianshou_fixtures.py``), and the files that
script committed under ``tests/data/tianshou_2.0.1`` with its ``expected.json``
(checked without Tianshou). Hostile files are those fixtures with a pickle replaced.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from _limited import run_limited
from _tianshou_files import describe, maker
from replaybuf import (
    Batch,
    BufferFileError,
    ComposedReplayBuffer,
    PrioritizedReplayBuffer,
    ReplayBuffer,
)

DATA = Path(__file__).parent / "data"
FIXTURES = DATA / "tianshou_2.0.1"
EXPECTED: dict[str, Any] = json.loads((FIXTURES / "expected.json").read_text())
FACES = {
    "plain": "ReplayBuffer",
    "vector": "VectorReplayBuffer",
    "prioritized": "PrioritizedReplayBuffer",
    "prioritized_vector": "PrioritizedVectorReplayBuffer",
    "prioritized_f32": "PrioritizedReplayBuffer",
    "cached": "CachedReplayBuffer",
    "her": "HERReplayBuffer",
    "her_vector": "HERVectorReplayBuffer",
}


def _load(path: Path, cls: Any = ComposedReplayBuffer, **kwargs: Any) -> Any:
    return cls.load_hdf5(str(path), compute_reward_fn=maker.her_reward, **kwargs)


# -- files the reference writes in this run -----------------------------------------------------


@pytest.fixture
def reference() -> dict[str, Any]:
    pytest.importorskip("tianshou", reason="needs the reference: pip install -e '.[tianshou]'")
    buffers: dict[str, Any] = maker.build()
    return buffers


@pytest.mark.parametrize("kind", sorted(FACES))
def test_reference_file_loads_with_its_whole_state(
    reference: dict[str, Any], kind: str, tmp_path: Path
) -> None:
    ref = reference[kind]
    ref.save_hdf5(str(tmp_path / "ref.h5"))
    buf = _load(tmp_path / "ref.h5")
    assert type(buf).__name__ == FACES[kind]
    assert describe(buf) == maker.describe(ref)


@pytest.mark.parametrize("kind", ["plain", "vector", "cached"])
def test_loaded_buffer_goes_on_as_the_reference_does(
    reference: dict[str, Any], kind: str, tmp_path: Path
) -> None:
    import tianshou.data as ts

    ref = reference[kind]
    ref.save_hdf5(str(tmp_path / "ref.h5"))
    buf = _load(tmp_path / "ref.h5")
    rng = np.random.RandomState(3)
    for t in range(20, 29):  # adds through episode ends and wrap-arounds
        step = maker._step(t, 1 if kind == "plain" else 2, rng)
        if kind == "plain":
            step = maker._row(step)
            got, want = buf.add(Batch(step)), ref.add(ts.Batch(step))
        else:
            ids = np.arange(2)
            got, want = buf.add(Batch(step), buffer_ids=ids), ref.add(ts.Batch(step), ids)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(g, w)
        np.testing.assert_array_equal(buf.sample_indices(7), ref.sample_indices(7))
    assert describe(buf) == maker.describe(ref)


def test_loaded_priorities_update_as_the_reference_does(
    reference: dict[str, Any], tmp_path: Path
) -> None:
    ref = reference["prioritized_vector"]
    ref.save_hdf5(str(tmp_path / "ref.h5"))
    buf = _load(tmp_path / "ref.h5")
    index, td = np.array([0, 2, 9, 16]), np.array([9.0, 0.01, 3.0, 0.5])
    buf.update_weight(index, td)
    ref.update_weight(index, td)
    got, want = describe(buf)["sampler"], maker.describe(ref)["sampler"]
    # (|td| + eps) ** alpha: replaybuf's compiled pow and NumPy's may differ in the last bit
    assert_ulp_close(got.pop("priorities"), want.pop("priorities"))
    assert got == want  # beta, max_prio and min_prio: maxima and minima of the same inputs
    assert_ulp_close(buf.weight[index], ref.weight[index])


def assert_ulp_close(got: Any, want: Any, ulps: int = 4) -> None:
    """Equal up to ``ulps`` units in the last place (powers computed by different libraries)."""
    got, want = np.asarray(got, dtype=np.float64), np.asarray(want, dtype=np.float64)
    assert got.shape == want.shape
    np.testing.assert_array_max_ulp(got, want, maxulp=ulps)


def test_loaded_her_buffer_relabels_with_the_reward_function(
    reference: dict[str, Any], tmp_path: Path
) -> None:
    reference["her"].save_hdf5(str(tmp_path / "her.h5"))
    buf = _load(tmp_path / "her.h5")
    batch, _ = buf.sample(32)
    relabelled = (batch.obs.desired_goal != 3.0).any(axis=1)  # every stored goal is 3.0
    assert relabelled.any()
    want = maker.her_reward(batch.obs_next.achieved_goal, batch.obs.desired_goal)
    np.testing.assert_array_equal(batch.rew[relabelled], want[relabelled])
    assert (batch.rew[~relabelled] == -1.0).all()


def test_tianshou_face_loads_as_the_tianshou_face(tmp_path: Path) -> None:
    ts = pytest.importorskip("tianshou.data", reason="needs the tianshou extra")
    from replaybuf import tianshou as rts

    buf = rts.VectorReplayBuffer.load_hdf5(str(FIXTURES / "vector.h5"))
    assert type(buf) is rts.VectorReplayBuffer
    assert isinstance(buf, ts.ReplayBufferManager)
    assert describe(buf) == EXPECTED["vector"]


# -- committed fixtures (no Tianshou needed) ----------------------------------------------------


@pytest.mark.parametrize("kind", sorted(EXPECTED))
def test_committed_reference_file_loads(kind: str) -> None:
    buf = _load(FIXTURES / f"{kind}.h5")
    assert type(buf).__name__ == FACES[kind]
    assert describe(buf) == EXPECTED[kind]


def test_face_must_fit_the_file() -> None:
    assert type(_load(FIXTURES / "vector.h5", ReplayBuffer)).__name__ == "VectorReplayBuffer"
    with pytest.raises(BufferFileError, match="VectorReplayBuffer, which is not a Prioritized"):
        _load(FIXTURES / "vector.h5", PrioritizedReplayBuffer)


def test_her_file_without_the_reward_function_loads_but_cannot_relabel() -> None:
    buf = ComposedReplayBuffer.load_hdf5(str(FIXTURES / "her.h5"))
    assert len(buf) == EXPECTED["her"]["len"]
    with pytest.raises(Exception, match="compute_reward_fn"):
        buf.sample(4)


# -- hostile and damaged files ------------------------------------------------------------------


class WritesMarker:
    """Unpickling this (``pickle.loads``) writes the file named in its state."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __setstate__(self, state: dict[str, Any]) -> None:
        Path(state["path"]).write_text("ran")


class _System:
    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self) -> Any:
        return (os.system, (f"touch {self.path}",))


class _Exec:
    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self) -> Any:
        return (exec, (f"open({self.path!r}, 'w').write('ran')",))


def _payloads(marker: Path) -> dict[str, bytes]:
    rs = np.random.RandomState(1).get_state(legacy=False)
    smuggled = {**rs, "gauss": _System(str(marker))}  # inside an allowed structure
    return {
        "os.system": pickle.dumps(_System(str(marker))),
        "exec": pickle.dumps(_Exec(str(marker)), protocol=0),
        "setstate": pickle.dumps(WritesMarker(str(marker))),
        "smuggled": pickle.dumps(smuggled),
    }


def _with_dataset(src: Path, dst: Path, key: str, payload: bytes, kind: str) -> Path:
    shutil.copyfile(src, dst)
    with h5py.File(dst, "r+") as f:
        if key in f:
            del f[key]
        ds = f.create_dataset(key, data=np.frombuffer(payload, dtype=np.int8))
        ds.attrs["__data_type__"] = kind
    return dst


@pytest.mark.parametrize("payload", ["os.system", "exec", "setstate", "smuggled"])
def test_hostile_generator_pickle_never_runs(payload: str, tmp_path: Path) -> None:
    marker = tmp_path / "marker"
    path = _with_dataset(
        FIXTURES / "plain.h5", tmp_path / "f.h5", "_random_state",
        _payloads(marker)[payload], "RandomState",
    )  # fmt: skip
    with pytest.raises(BufferFileError, match=r"'_random_state.*outside replaybuf's allow-list"):
        _load(path)
    assert not marker.exists()
    buf = _load(path, drop_unknown=True)  # dropped: the generator starts from its seed
    assert not marker.exists()
    default = np.random.RandomState(42).get_state(legacy=True)
    np.testing.assert_array_equal(buf.state_dict()["rng"]["keys"][0], default[1])
    want = {k: v for k, v in EXPECTED["plain"].items() if k != "rng"}
    assert {k: v for k, v in describe(buf).items() if k != "rng"} == want


def test_hostile_priority_tree_never_runs(tmp_path: Path) -> None:
    marker = tmp_path / "marker"
    path = _with_dataset(
        FIXTURES / "prioritized_vector.h5", tmp_path / "f.h5", "weight",
        _payloads(marker)["os.system"], "SegmentTree",
    )  # fmt: skip
    with pytest.raises(BufferFileError, match="'weight'"):
        _load(path)
    buf = _load(path, drop_unknown=True)
    assert not marker.exists()
    want = EXPECTED["prioritized_vector"]["sampler"]
    stored = buf.state_dict()["lanes"]["lengths"]
    prio = np.asarray(describe(buf)["sampler"]["priorities"])
    assert prio[: stored[0]].tolist() == [want["max_prio"] ** 0.7] * int(stored[0])
    assert (prio[stored[0] : 8] == 0).all()


def test_hostile_object_column_never_runs(tmp_path: Path) -> None:
    marker = tmp_path / "marker"
    column = np.array([WritesMarker(str(marker))] * 10, dtype=object)
    path = _with_dataset(
        FIXTURES / "plain.h5", tmp_path / "f.h5", "_meta/info/env",
        pickle.dumps(column), "pickled_ndarray",
    )  # fmt: skip
    with pytest.raises(BufferFileError, match="'_meta/info/env"):
        _load(path)
    buf = _load(path, drop_unknown=True)
    assert not marker.exists()
    assert "env" not in buf.state_dict()["data"]["info"]
    assert describe(buf) == EXPECTED["plain"]


def test_hostile_sub_buffers_never_run(tmp_path: Path) -> None:
    marker = tmp_path / "marker"
    evil = pickle.dumps(np.array([_System(str(marker)), _System(str(marker))], dtype=object))
    path = _with_dataset(FIXTURES / "vector.h5", tmp_path / "f.h5", "buffers", evil, "x")
    for drop in (False, True):
        with pytest.raises(BufferFileError, match=r"'buffers\[0\]' is a Foreign, not a sub-buffer"):
            _load(path, drop_unknown=drop)
    assert not marker.exists()


def test_hostile_parts_of_a_sub_buffer(reference: dict[str, Any], tmp_path: Path) -> None:
    import tianshou.data as ts

    marker = tmp_path / "marker"
    ref = reference["vector"]
    want = maker.describe(ref)
    # Its copy of the data is not read: dropped on request. A pointer field is needed.
    objects = np.array([WritesMarker(str(marker))] * 10, dtype=object)
    ref.buffers[0].__dict__["_meta"] = ts.Batch(env=objects)
    ref.save_hdf5(str(tmp_path / "meta.h5"))
    with pytest.raises(BufferFileError, match=r"'buffers\[0\]._meta.env\[0\]'"):
        _load(tmp_path / "meta.h5")
    assert describe(_load(tmp_path / "meta.h5", drop_unknown=True)) == want
    ref.buffers[1].__dict__["_size"] = _System(str(marker))
    ref.save_hdf5(str(tmp_path / "size.h5"))
    with pytest.raises(BufferFileError, match=r"'buffers\[1\]._size'.*cannot be dropped"):
        _load(tmp_path / "size.h5", drop_unknown=True)
    assert not marker.exists()


def test_tensor_columns_of_a_reference_file_load(tmp_path: Path) -> None:
    # A recurrent policy's hidden states are torch tensors: _meta keeps them as "Tensor"
    # datasets, the sub-buffers' pickled copies as calls of torch's rebuild functions
    # (not rebuilt, not read, not refused)
    torch = pytest.importorskip("torch")
    ts = pytest.importorskip("tianshou.data", reason="needs the tianshou extra")
    ref = ts.VectorReplayBuffer(20, 2)
    rng = np.random.RandomState(0)
    for t in range(13):
        step = maker._step(t, 2, rng)
        hidden = torch.from_numpy(rng.rand(2, 8).astype(np.float32))
        step["policy"] = ts.Batch(hidden_state=ts.Batch(hidden=hidden, cell=hidden + 1))
        ref.add(ts.Batch(step), buffer_ids=[0, 1])
    ref.save_hdf5(str(tmp_path / "rnn.h5"))
    buf = _load(tmp_path / "rnn.h5")
    stored = ref.sample_indices(0)
    assert len(buf) == len(ref) == 20
    np.testing.assert_array_equal(np.sort(buf.sample_indices(0)), np.sort(stored))
    for key in ("obs", "act", "rew", "done"):
        np.testing.assert_array_equal(getattr(buf, key)[stored], getattr(ref, key)[stored])
    for key in ("hidden", "cell"):
        got = buf.policy.hidden_state[key][stored]
        np.testing.assert_array_equal(got, ref.policy.hidden_state[key][stored].numpy())
    # Other objects in those copies are still refused (test_hostile_parts_of_a_sub_buffer).


SHARING_ROWS = """
import json, sys
from replaybuf import BufferFileError, ComposedReplayBuffer
try:
    ComposedReplayBuffer.load_hdf5(sys.argv[1])
    print("RESULT", json.dumps("loaded"))
except BufferFileError as exc:
    print("RESULT", json.dumps(str(exc)))
"""


def test_object_column_that_expands_exponentially_is_refused(tmp_path: Path) -> None:
    row: Any = [1]
    for _ in range(60):
        row = [row, row]  # 3 * 2 ** 60 parts when expanded (as JSON text, or compared)
    column = np.empty(10, dtype=object)
    column[:] = [row] * 10
    path = _with_dataset(
        FIXTURES / "plain.h5", tmp_path / "f.h5", "_meta/info/env",
        pickle.dumps(column), "pickled_ndarray",
    )  # fmt: skip
    assert path.stat().st_size < 64 << 10
    child = run_limited(SHARING_ROWS, str(path), timeout=120)  # a hang would end the test
    assert child.returncode == 0, child.stderr[-2000:]
    assert "'_meta/info/env' holds values that expand to more than" in child.results[0]
    column[:] = [[1, [2, "x"]]] * 10  # shared by the rows, plain and small: loads
    path = _with_dataset(
        FIXTURES / "plain.h5", tmp_path / "g.h5", "_meta/info/env",
        pickle.dumps(column), "pickled_ndarray",
    )  # fmt: skip
    assert _load(path).info.env.tolist() == [[1, [2, "x"]]] * 10


def test_unknown_keys_are_refused_or_dropped(tmp_path: Path) -> None:
    path = tmp_path / "f.h5"
    shutil.copyfile(FIXTURES / "plain.h5", path)
    with h5py.File(path, "r+") as f:
        f.attrs["my_setting"] = 3
    with pytest.raises(BufferFileError, match="'@my_setting'"):
        _load(path)
    assert describe(_load(path, drop_unknown=True)) == EXPECTED["plain"]


@pytest.mark.parametrize(
    "damage",
    ["truncated", "garbage", "trailing", "empty", "inst"],
)
def test_damaged_pickles_are_refused_even_when_dropping(damage: str, tmp_path: Path) -> None:
    with h5py.File(FIXTURES / "plain.h5") as f:
        raw = f["_random_state"][()].tobytes()
    bad = {
        "truncated": raw[: len(raw) // 2],
        "garbage": bytes(np.random.RandomState(0).randint(0, 256, 300, dtype=np.uint8)),
        "trailing": raw + b"\x00junk",
        "empty": b"",
        "inst": b"(S'touch x'\nios\nsystem\n.",  # protocol 0's INST: a class call
    }[damage]
    path = _with_dataset(FIXTURES / "plain.h5", tmp_path / "f.h5", "_random_state", bad, "x")
    for drop in (False, True):
        with pytest.raises(BufferFileError, match="'_random_state'"):
            _load(path, drop_unknown=drop)


def test_reference_files_load_without_any_unpickler(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("an unpickler ran")

    for name in ("loads", "load", "Unpickler", "_Unpickler", "_loads", "_load"):
        monkeypatch.setattr(pickle, name, refuse, raising=False)
    for kind in EXPECTED:
        assert describe(_load(FIXTURES / f"{kind}.h5")) == EXPECTED[kind]


def test_external_links_are_refused_in_reference_files(tmp_path: Path) -> None:
    path = tmp_path / "f.h5"
    shutil.copyfile(FIXTURES / "plain.h5", path)
    with h5py.File(path, "r+") as f:
        del f["_meta/rew"]
        f["_meta/rew"] = h5py.ExternalLink("/etc/passwd", "/x")
    with pytest.raises(BufferFileError, match="ExternalLink"):
        _load(path)
