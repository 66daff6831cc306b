"""Behaviour the reference's own buffer and Batch tests check, in replaybuf's terms (issue 20).

Each test states what replaybuf does where Tianshou 2.0.1's test suite found it
differing: either it now does what the reference does, or it does what the
README's "Where replaybuf differs" section says. The two ``xfail`` tests are
add-path behaviour that ``buffer/writing.py`` does not have yet.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from replaybuf import (
    Batch,
    CachedReplayBuffer,
    HERReplayBuffer,
    PrioritizedReplayBuffer,
    ReplayBuffer,
    VectorReplayBuffer,
)


def _step(i: int, done: bool = False, **extra: Any) -> Batch:
    return Batch(obs=i, act=0, rew=1.0, terminated=done, truncated=False, **extra)


# -- stack_num on a built buffer -------------------------------------------------------------


def test_setting_stack_num_changes_what_reads_stack() -> None:
    buf = ReplayBuffer(10, ignore_obs_next=True)
    for i in range(6):
        buf.add(_step(i, done=i == 2))
    assert buf[np.arange(6)].obs.shape == (6,)
    buf.stack_num = 3
    assert buf.stack_num == 3 and buf.options["stack_num"] == 3
    got = buf[np.arange(6)]
    # stacks repeat an episode's first frame instead of crossing into the episode before
    assert got.obs.tolist() == [[0, 0, 0], [0, 0, 1], [0, 1, 2], [3, 3, 3], [3, 3, 4], [3, 4, 5]]
    assert got.obs_next.tolist()[:3] == [[0, 0, 1], [0, 1, 2], [0, 1, 2]]
    assert buf.get(4, "obs").tolist() == [3, 3, 4]
    batch, _ = buf.sample(5)
    assert batch.obs.shape == (5, 3)
    buf.stack_num = 1
    assert buf[np.arange(6)].obs.tolist() == list(range(6))


def test_a_refused_stack_num_changes_nothing() -> None:
    buf = ReplayBuffer(4, stack_num=2)
    for bad, error in ((5, ValueError), (0, ValueError), (2.0, TypeError), ("3", TypeError)):
        with pytest.raises(error, match="stack_num"):
            buf.stack_num = bad
        assert buf.stack_num == 2 and buf.config.stack_num == 2
    her = HERReplayBuffer(8, lambda ag, g: np.zeros(len(ag)), horizon=4)
    with pytest.raises(ValueError, match="stack_num"):
        her.stack_num = 2
    assert her.stack_num == 1


def test_stack_num_with_sample_avail_keeps_priorities() -> None:
    buf = PrioritizedReplayBuffer(12, alpha=0.6, beta=0.4, sample_avail=True)
    for i in range(7):
        buf.add(_step(i, done=i == 2))
    buf.update_weight(np.arange(7), np.arange(1.0, 8.0))
    weights = buf.weight[np.arange(7)].copy()
    assert sorted(buf.sample_indices(0).tolist()) == list(range(7))
    buf.stack_num = 3  # complete 3-frame stacks: slots 2, 5 and 6
    assert sorted(buf.sample_indices(0).tolist()) == [2, 5, 6]
    assert set(buf.sample_indices(300).tolist()) <= {2, 5, 6}
    batch, _ = buf.sample(4)
    assert batch.obs.shape == (4, 3) and batch.weight.shape == (4,)
    np.testing.assert_allclose(buf.weight[np.arange(7)], weights, rtol=1e-12)
    buf.add(_step(7))
    assert sorted(buf.sample_indices(0).tolist()) == [2, 5, 6, 7]
    buf.stack_num = 2
    assert sorted(buf.sample_indices(0).tolist()) == [1, 2, 4, 5, 6, 7]
    buf.stack_num = 1
    assert sorted(buf.sample_indices(0).tolist()) == list(range(8))
    np.testing.assert_allclose(buf.weight[np.arange(7)], weights, rtol=1e-12)


def test_lane_views_follow_their_buffer_and_refuse_their_own_value() -> None:
    buf = CachedReplayBuffer(ReplayBuffer(9, stack_num=4, sample_avail=True), 3, 5)
    views = buf.buffers
    buf.stack_num = 2
    assert [v.stack_num for v in views] == [2, 2, 2, 2]
    assert [v.stack_num for v in buf.buffers] == [2, 2, 2, 2]
    views[1].stack_num = 2  # the value it has: nothing to change
    with pytest.raises(ValueError, match="buffer that owns"):
        views[1].stack_num = 3
    assert views[1].stack_num == 2 and buf.stack_num == 2


def test_stack_num_survives_pickling_and_files(tmp_path: Path) -> None:
    buf = VectorReplayBuffer(8, 2)
    for i in range(3):
        buf.add(
            Batch(
                obs=[i, 10 + i],
                act=[0, 0],
                rew=[1.0, 1.0],
                terminated=[False, False],
                truncated=[False, False],
            )
        )
    buf.stack_num = 2
    again = pickle.loads(pickle.dumps(buf))
    assert again.stack_num == 2 and again[np.array([5])].obs.tolist() == [[10, 11]]
    path = str(tmp_path / "b.h5")
    buf.save_hdf5(path)
    assert VectorReplayBuffer.load_hdf5(path).stack_num == 2


def test_memory_mapped_buffer_refuses_a_new_stack_num(tmp_path: Path) -> None:
    buf = ReplayBuffer(8, storage="memmap", path=str(tmp_path / "m"))
    try:
        with pytest.raises(ValueError, match="cannot change"):
            buf.stack_num = 2
        assert buf.stack_num == 1
    finally:
        buf.close()


# -- nested columns ----------------------------------------------------------------------------


def _nested_act_buffer() -> ReplayBuffer:
    buf = ReplayBuffer(10)
    for i in range(4):
        buf.add(
            Batch(
                obs={"mask": np.array([i, 1]), "id": i},
                act={"act_id": i, "position_id": i + 3},
                rew=float(i),
                terminated=i == 3,
                truncated=False,
                info={"x": np.nan if i == 1 else 0.5},
            )
        )
    return buf


def test_dropnull_with_a_nested_action() -> None:
    buf = _nested_act_buffer()
    buf.dropnull()
    assert len(buf) == 3
    assert buf[:].act.act_id.tolist() == [0, 2, 3]
    assert buf[:].act.position_id.tolist() == [3, 5, 6]
    assert buf[:].obs.mask[:, 0].tolist() == [0, 2, 3]
    assert not buf.hasnull()


def test_nested_action_survives_pickling_files_and_set_batch(tmp_path: Path) -> None:
    buf = _nested_act_buffer()
    again = pickle.loads(pickle.dumps(buf))
    assert again[:].act.position_id.tolist() == [3, 4, 5, 6]
    path = str(tmp_path / "n.h5")
    buf.save_hdf5(path)
    assert ReplayBuffer.load_hdf5(path)[:].act.act_id.tolist() == [0, 1, 2, 3]
    whole = buf[np.arange(4)]
    whole.act.act_id = np.array([7, 7, 7, 7])
    rows = {k: whole[k] for k in ("obs", "act", "rew", "terminated", "truncated")}
    full = Batch({k: _pad(v, buf.maxsize) for k, v in rows.items()})
    buf.set_batch(full)
    assert buf[:].act.act_id.tolist() == [7, 7, 7, 7]
    # the bookkeeping columns stay plain arrays
    full.rew = {"a": np.zeros(buf.maxsize)}
    with pytest.raises(TypeError, match="'rew'"):
        buf.set_batch(full)
    assert buf[:].act.act_id.tolist() == [7, 7, 7, 7]


def _pad(value: Any, rows: int) -> Any:
    if isinstance(value, Batch):
        return {k: _pad(v, rows) for k, v in value.items()}
    out = np.zeros((rows, *value.shape[1:]), dtype=value.dtype)
    out[: len(value)] = value
    return out
