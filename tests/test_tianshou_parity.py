"""The rest of ``tianshou.data``'s buffer and Batch API, checked against the documented behaviour.

Where the reference is installed (the ``tianshou`` extra), results are also
compared with what it returns on the same input.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest

from replaybuf import (
    Batch,
    PrioritizedReplayBuffer,
    ReplayBuffer,
    SegmentTree,
    VectorReplayBuffer,
    to_numpy,
    to_torch,
    to_torch_as,
)

torch = pytest.importorskip("torch")


def _ts() -> Any:
    return pytest.importorskip("tianshou.data")


def _step(i: int, **info: Any) -> dict[str, Any]:
    return dict(
        obs=float(i), act=i, rew=1.0, terminated=False, truncated=False, obs_next=i + 1.0, info=info
    )


class Opaque:
    """A custom class users keep in ``info`` (an environment handle, say)."""


# -- converters --------------------------------------------------------------------------------


def test_converters_match_the_reference() -> None:
    ts = _ts()
    cases: list[Any] = [np.array([1, 2]), [1, 2], 1.0, np.float32(2.0), True]
    for x in cases:
        np.testing.assert_array_equal(to_numpy(x), ts.to_numpy(x))
        ours, ref = to_torch(x), ts.to_torch(x)
        assert ours.dtype == ref.dtype and torch.equal(ours, ref)
    assert to_numpy(None).dtype == object and to_numpy(None).item() is None
    t = torch.arange(3.0, requires_grad=True)
    np.testing.assert_array_equal(to_numpy(t), [0.0, 1.0, 2.0])
    b = to_numpy({"a": torch.ones(2), "n": {"x": [1, 2]}})
    assert isinstance(b, Batch) and b.a.dtype == np.float32 and b.n.x.tolist() == [1, 2]
    half = torch.zeros(1, dtype=torch.float16)
    assert to_torch_as(np.zeros(3), half).dtype == torch.float16
    assert to_torch(np.zeros(2), dtype=torch.float32).dtype == torch.float32
    tb = to_torch(Batch(a=np.zeros(2), n={"b": np.ones(1, dtype=np.int64)}))
    assert isinstance(tb.a, torch.Tensor) and tb.n.b.dtype == torch.int64
    with pytest.raises(TypeError, match="torch"):
        to_torch(Opaque())
    with pytest.raises(TypeError, match="Tensor"):
        to_torch_as(np.zeros(2), np.zeros(1))


# -- Python objects ----------------------------------------------------------------------------


def test_objects_in_info_are_kept_and_refused_only_when_saving(tmp_path: Path) -> None:
    env = Opaque()
    buf = ReplayBuffer(5)
    for i in range(3):
        buf.add(Batch(**_step(i, env=env, ragged=[[1, 2], [3]] if i == 0 else [1, None])))
    assert buf.info.env[2] is env and buf[0].info.env.item() is env
    assert buf.info.ragged[0].tolist() == [[1, 2], [3]]
    target = tmp_path / "objects.h5"
    with pytest.raises(TypeError, match=r"info/env.*Opaque"):
        buf.save_hdf5(str(target))
    assert not target.exists()


def test_plain_objects_are_saved_without_pickles(tmp_path: Path) -> None:
    values = [None, {"a": [1, 2.5, "x", None, True]}, [1, None], {"nested": {"k": [[1], [2, 3]]}}]
    buf = ReplayBuffer(6)
    for i, v in enumerate(values):
        payload = np.empty((), dtype=object)
        payload[()] = v
        buf.add(Batch(**_step(i, payload=payload, n=None)))
    path = tmp_path / "plain.h5"
    buf.save_hdf5(str(path))
    with h5py.File(path, "r") as f:
        assert int(f.attrs["format_version"]) == 3
        assert f["data/info/payload"].attrs["kind"] == "json"
    again = ReplayBuffer.load_hdf5(str(path))
    assert again.info.payload[: len(values)].tolist() == values
    assert again.info.n[: len(values)].tolist() == [None] * len(values)
    assert isinstance(again.info.payload[1]["a"][1], float)


def test_json_column_with_bad_text_is_refused(tmp_path: Path) -> None:
    from _reseal import reseal
    from replaybuf import BufferFileError
    from replaybuf.io import plain

    with pytest.raises(ValueError):
        plain.decode("[" * 200 + "]" * 200)
    buf = ReplayBuffer(4)
    payload = np.empty((), dtype=object)
    payload[()] = [1, None]
    buf.add(Batch(**_step(0, payload=payload)))
    path = tmp_path / "bad_json.h5"
    buf.save_hdf5(str(path))
    with h5py.File(path, "r+") as f:
        f["data/info/payload"][0] = "{not json"
    with pytest.raises(BufferFileError, match="info/payload"):
        ReplayBuffer.load_hdf5(str(reseal(path)))


# -- reference edge cases ----------------------------------------------------------------------


def test_one_row_stacked_batch_without_buffer_ids() -> None:
    row = Batch(
        obs=np.array([[1.0, 2.0]]),
        act=np.array([1]),
        rew=np.array([1.5]),
        terminated=np.array([True]),
        truncated=np.array([False]),
        obs_next=np.array([[3.0, 4.0]]),
    )
    buf, twin = ReplayBuffer(4), ReplayBuffer(4)
    got = buf.add(row)
    want = twin.add(row, buffer_ids=[0])
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)
    assert got[1].tolist() == [1.5] and len(buf) == 1
    np.testing.assert_array_equal(buf.obs, twin.obs)
    assert buf.done.shape == (4,) and bool(buf.done[0])


def test_prefix_sum_query_at_exactly_the_total() -> None:
    tree = SegmentTree(4)
    tree[np.arange(4)] = np.array([1.0, 2.0, 3.0, 4.0])
    assert tree.get_prefix_sum_idx(10.0) == 3
    assert tree.get_prefix_sum_idx(np.array([1.0, 10.0])).tolist() == [0, 3]
    with pytest.raises(ValueError, match="outside"):
        tree.get_prefix_sum_idx(10.5)


def test_buffer_of_size_zero() -> None:
    buf = ReplayBuffer(0)
    assert len(buf) == 0 and buf.maxsize == 0
    with pytest.raises(ValueError, match="size 0"):
        buf.add(Batch(**_step(0)))
    assert not buf._storage.tree  # the refused add allocated nothing
    _, idx = buf.sample(4)
    assert len(idx) == 0
    with pytest.raises(ValueError):
        ReplayBuffer(-1)


def test_buffer_of_size_zero_saves_and_loads(tmp_path: Path) -> None:
    path = tmp_path / "zero.h5"
    ReplayBuffer(0).save_hdf5(str(path))
    assert ReplayBuffer.load_hdf5(str(path)).maxsize == 0


def test_none_in_info_is_saved(tmp_path: Path) -> None:
    buf = VectorReplayBuffer(8, 2)
    rows = Batch(
        obs=np.zeros((2, 1)),
        act=np.array([0, 1]),
        rew=np.array([1.0, 0.0]),
        terminated=np.array([False, True]),
        truncated=np.array([False, False]),
        info={"hint": np.array([None, "x"], dtype=object), "k": np.array([None, 3], dtype=object)},
    )
    buf.add(rows)
    path = tmp_path / "nones.h5"
    buf.save_hdf5(str(path))
    again = VectorReplayBuffer.load_hdf5(str(path))
    assert again.info.hint[[0, 4]].tolist() == [None, "x"]
    assert again.info.k[[0, 4]].tolist() == [None, 3]


# -- nulls and set_array_at_key ----------------------------------------------------------------


def _with_nan() -> ReplayBuffer:
    buf = ReplayBuffer(6)
    for i in range(4):
        s = _step(i)
        s["obs"] = np.nan if i == 1 else float(i)
        s["terminated"] = i == 3
        buf.add(Batch(**s))
    return buf


def test_buffer_nulls_match_the_reference() -> None:
    ts = _ts()
    ours = _with_nan()
    ref = ts.ReplayBuffer(6)
    for i in range(4):
        s = _step(i)
        s["obs"] = np.nan if i == 1 else float(i)
        s["terminated"] = i == 3
        s["info"] = ts.Batch()
        ref.add(ts.Batch(**s))
    assert ours.hasnull() and ref.hasnull()
    assert ours.isnull().obs.tolist() == ref.isnull().obs.tolist() == [False, True, False, False]
    ours.dropnull()
    assert len(ours) == 3 and ours[:].obs.tolist() == [0.0, 2.0, 3.0]
    assert not ours.hasnull()
    assert ours.unfinished_index().size == 0 and ours.done[: len(ours)].tolist()[-1]


def test_dropnull_keeps_lanes() -> None:
    buf = VectorReplayBuffer(8, 2)
    for obs in ([1.0, np.nan], [2.0, 3.0]):
        buf.add(
            Batch(
                obs=np.array(obs),
                act=[0, 0],
                rew=[1.0, 1.0],
                terminated=[False, False],
                truncated=[False, False],
            )
        )
    buf.dropnull()
    assert len(buf) == 3 and not buf.hasnull()
    assert buf.obs[[0, 1, 4]].tolist() == [1.0, 2.0, 3.0]


def test_buffer_set_array_at_key() -> None:
    buf = _with_nan()
    buf.set_array_at_key(np.array([3.0, 2.0]), "ret", index=[0, 2])
    assert buf.ret.shape == (6,) and np.isnan(buf.ret[1]) and buf.ret[[0, 2]].tolist() == [3.0, 2.0]
    buf.set_array_at_key(np.array([7.0]), "ret", index=[1])
    assert buf[1].ret == 7.0
    buf.set_array_at_key(np.arange(6), "whole")
    assert buf.whole.tolist() == list(range(6))
    with pytest.raises(ValueError, match="6 rows"):
        buf.set_array_at_key(np.arange(3), "short")
    with pytest.raises(ValueError, match="add"):
        buf.set_array_at_key(np.zeros(6, dtype=bool), "done")
    with pytest.raises(TypeError, match="default_value"):
        buf.set_array_at_key(np.array([1]), "ints", index=[0])
    with pytest.raises(IndexError):
        buf.set_array_at_key(np.array([1.0]), "ret", index=[6])
    assert "short" not in buf._storage.tree and "ints" not in buf._storage.tree


def test_batch_methods_match_the_reference() -> None:
    ts = _ts()
    for cls in (Batch, ts.Batch):
        b = cls(a=np.arange(3))
        b.set_array_at_key(np.array([1.5, 2.5]), "c", index=[0, 2])
        assert np.isnan(b.c[1]) and b.c[[0, 2]].tolist() == [1.5, 2.5]
        b.set_array_at_key(np.array([9, 9, 9]), "a")
        assert b.a.tolist() == [9, 9, 9]
        with pytest.raises(ValueError):
            b.set_array_at_key(np.array([1]), "d")
        assert b.to_at_least_2d().a.shape == (1, 3)
        e = cls(a=1, info=cls(), n={"x": cls(), "y": 1})
        e.replace_empty_batches_by_none()
        assert e.info is None and e.n.x is None and e.n.y == 1


def test_prioritized_and_her_managers_are_exported() -> None:
    from replaybuf import HERReplayBufferManager, PrioritizedReplayBufferManager

    lanes = [PrioritizedReplayBuffer(4, alpha=0.6, beta=0.4) for _ in range(2)]
    manager = PrioritizedReplayBufferManager(lanes)
    assert isinstance(manager, PrioritizedReplayBuffer) and manager.buffer_num == 2
    assert HERReplayBufferManager.__mro__[1].__name__ == "HERReplayBuffer"


@pytest.mark.parametrize("seed", range(40))
def test_hasnull_reads_the_stored_rows_as_buf_slice_would(seed: int) -> None:
    # hasnull scans the stored columns in place; buf[:] (the reference's definition)
    # repeats stored values only, so both must agree: wrap-around, lanes, stacks,
    # rebuilt obs_next, NaN in floats and None/NaN in object columns, overwritten nulls.
    rng = np.random.default_rng(seed)
    lanes, cap = int(rng.integers(1, 4)), int(rng.integers(2, 7))
    stack = int(rng.integers(1, 3))
    buf = VectorReplayBuffer(
        lanes * cap, lanes, stack_num=stack, ignore_obs_next=bool(rng.integers(2))
    )
    for _ in range(int(rng.integers(1, 3 * cap))):
        obs = rng.random((lanes, 2))
        obs[rng.random((lanes, 2)) < 0.03] = np.nan
        tag = np.array([None if rng.random() < 0.03 else 1.0 for _ in range(lanes)], object)
        buf.add(
            Batch(
                obs=obs,
                act=np.zeros(lanes, int),
                rew=np.ones(lanes),
                terminated=rng.random(lanes) < 0.2,
                truncated=np.zeros(lanes, bool),
                info={"tag": tag},
            )
        )
    assert buf.hasnull() == buf[:].hasnull()
