"""Behaviour the reference's own buffer and Batch tests check, in replaybuf's terms (issue 20).

Each test states what replaybuf does where Tianshou 2.0.1's test suite found it
differing: either it now does what the reference does, or it does what the
README's "Where replaybuf differs" section says.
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
    to_numpy,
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


def test_stacked_reads_stack_info_and_policy_with_obs() -> None:
    buf = ReplayBuffer(10, stack_num=3)
    for i in range(5):
        buf.add(_step(i, done=i == 1, info={"t": i, "n": {"x": 10 * i}}, policy={"p": -i}))
    got = buf[np.arange(5)]
    # as the reference's reads do: every key of info and policy, frame by frame
    assert got.info.t.tolist() == [[0, 0, 0], [0, 0, 1], [2, 2, 2], [2, 2, 3], [2, 3, 4]]
    assert got.info.n.x[:, -1].tolist() == [0, 10, 20, 30, 40]
    assert got.policy.p.tolist()[4] == [-2, -3, -4]
    assert got.act.shape == (5,) and got.rew.shape == (5,)  # the transition's own
    assert buf[4].info.t.tolist() == [2, 3, 4]
    assert buf.get(4, "info").t.tolist() == [2, 3, 4]
    batch, idx = buf.sample(6)
    assert batch.info.t.shape == (6, 3)
    np.testing.assert_array_equal(batch.info.t[:, -1], idx)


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
    # the bookkeeping columns stay plain arrays, and a nested column holds something
    bad = full.copy()
    bad.rew = {"a": np.zeros(buf.maxsize)}
    with pytest.raises(TypeError, match="'rew'"):
        buf.set_batch(bad)
    bad = full.copy()
    bad.act = {}
    with pytest.raises(ValueError, match="'act'"):
        buf.set_batch(bad)
    assert buf[:].act.act_id.tolist() == [7, 7, 7, 7]


def _pad(value: Any, rows: int) -> Any:
    if isinstance(value, Batch):
        return {k: _pad(v, rows) for k, v in value.items()}
    out = np.zeros((rows, *value.shape[1:]), dtype=value.dtype)
    out[: len(value)] = value
    return out


# -- add path (buffer/writing.py) ---------------------------------------------------------------


def test_one_stacked_row_with_flags_of_shape_1_1() -> None:
    # Batch.stack([row]) of a row whose flags are (1,) gives flags of shape (1, 1)
    row = Batch(obs=2, act=2, rew=2.0, terminated=[0], truncated=[1], info={"e": np.zeros([1, 4])})
    stacked = Batch.stack([row])
    assert stacked.terminated.shape == (1, 1)
    buf = ReplayBuffer(10)
    buf.add(_step(0))
    ptr, ep_rew, ep_len, ep_start = buf.add(stacked, buffer_ids=[0])
    assert ptr.tolist() == [1] and ep_len.tolist() == [2] and ep_start.tolist() == [0]
    assert ep_rew.tolist() == [3.0]
    assert buf.truncated.shape == (10,) and bool(buf.done[1]) and not buf.terminated[1]
    assert buf.info.e.shape == (10, 1, 4)


def test_cache_lane_keeps_its_rows_after_the_episode_moves() -> None:
    buf = CachedReplayBuffer(ReplayBuffer(10), 4, 5)
    buf.add(Batch(obs=[1], act=[1], rew=[1.0], terminated=[False], truncated=[False]), [1])
    buf.add(Batch(obs=[2], act=[2], rew=[2.0], terminated=[True], truncated=[False]), [3])
    # the one-step episode of cache 3 (slot 25) is now in the main lane (slot 0)
    assert buf.obs[0] == 2
    assert buf.obs[25] == 2  # the reference's cache lane keeps the row it copied
    assert sorted(buf.sample_indices(0).tolist()) == [0, 15]  # slot 25 holds nothing


# -- Batch -----------------------------------------------------------------------------------------


def _torch() -> Any:
    return pytest.importorskip("torch")


def test_a_list_of_tensors_becomes_one_tensor() -> None:
    torch = _torch()
    b = Batch(a=[torch.ones(3), torch.zeros(3)], n={"t": (torch.ones(2, dtype=torch.int64),)})
    assert isinstance(b.a, torch.Tensor) and b.a.shape == (2, 3) and b.a.dtype == torch.float32
    assert isinstance(b.n.t, torch.Tensor) and b.n.t.shape == (1, 2)
    b.c = [torch.ones(2), torch.ones(2)]
    assert isinstance(b.c, torch.Tensor)
    # tensors mixed with numbers NumPy can convert are one array, as in the reference
    assert Batch(a=[torch.tensor(1.0), 2.0]).a.tolist() == [1.0, 2.0]


def test_tensors_that_cannot_become_one_are_refused() -> None:
    torch = _torch()
    with pytest.raises(TypeError, match=r"'a'.*different shapes"):
        Batch(a=[torch.zeros((2, 3)), torch.zeros((3, 3))])
    with pytest.raises(TypeError, match="'b'"):
        Batch(b=[1, np.zeros((3, 3)), torch.zeros((3, 3))])
    with pytest.raises(TypeError):
        to_numpy([torch.zeros((3, 2)), torch.zeros((3, 3))])
    assert to_numpy([torch.zeros(2), torch.ones(2)]).tolist() == [[0.0, 0.0], [1.0, 1.0]]
    # ragged NumPy arrays are kept, one object per item
    assert Batch(a=[np.zeros((3, 2)), np.zeros((3, 3))]).a.dtype == object


def test_assigning_none_clears_rows() -> None:
    b = Batch(
        o=np.array([2.0, "st", None], dtype=object),
        f=np.array([1.0, 2.0, 3.0]),
        i=np.array([1, 2, 3]),
        p=Batch(),
    )
    b[1] = Batch(o=None, f=None, p=None, missing=None)
    assert b.o.tolist() == [2.0, None, None]
    assert np.isnan(b.f[1]) and b.f[[0, 2]].tolist() == [1.0, 3.0]
    assert "missing" not in b and b.p.is_empty()
    before = b.copy()
    with pytest.raises(ValueError, match="'i'"):
        b[0] = Batch(o=None, i=None)  # an int array cannot hold None: nothing is written
    assert b == before
    # emptying a row through assignment reaches object rows too
    d = Batch(a=[False, True], s=np.array([2.0, "st"], dtype=object), c=np.array([1, 3]))
    d[-1] = Batch.empty(d[1])
    assert d.a.tolist() == [False, False] and d.s.tolist() == [2.0, None] and d.c.tolist() == [1, 0]


def test_row_assignment_checks_python_objects_before_writing() -> None:
    b = Batch(a=np.zeros(2), f=np.zeros(2))
    with pytest.raises(ValueError, match="'f'"):
        b[0] = Batch(a=1.0, f="not a number")
    assert b.a.tolist() == [0.0, 0.0]


def test_text_leaves_read_back_as_strings() -> None:
    b = Batch(a=1, b="two", c=np.array([3, 4]))
    d = b.to_dict(recursive=True)
    assert d["b"] == "two" and type(d["b"]) is str
    assert Batch(n=Batch(s="x")).to_dict(recursive=True) == {"n": {"s": "x"}}
    buf = ReplayBuffer(4)
    buf.add(_step(0, obs_next="str", info={"s": "abc"}))
    buf.add(_step(1, obs_next="a longer one", info={"s": "de"}))
    assert buf.obs_next[:2].tolist() == ["str", "a longer one"]
    assert buf[:].info.s.tolist() == ["abc", "de"]


# -- a cached buffer whose main buffer holds nothing -----------------------------------------


def test_a_cached_buffer_over_an_empty_main_buffer_drops_finished_episodes() -> None:
    """``CachedReplayBuffer(ReplayBuffer(0), ...)``: the caches collect, an episode that
    ends is reported (its length and return) and dropped, as the reference does."""
    buf = CachedReplayBuffer(ReplayBuffer(0), 3, 4)
    assert buf.maxsize == 12
    ends = [[False, True, False], [False, False, False], [True, False, False]]
    results = []
    for t, ended in enumerate(ends):
        step = Batch(
            obs=np.full(3, t),
            act=np.zeros(3),
            rew=np.full(3, 1.5),
            terminated=ended,
            truncated=[False] * 3,
        )
        results.append(buf.add(step))
    ptr, ep_rew, ep_len, ep_start = results[0]
    np.testing.assert_array_equal(ptr, [0, -1, 8])  # caches 0, 1, 2 start at 0, 4, 8
    np.testing.assert_allclose(ep_rew, [0.0, 1.5, 0.0])  # cache 1's one-step episode
    ptr, ep_rew, ep_len, ep_start = results[1]
    np.testing.assert_array_equal(ptr, [1, 4, 9])  # cache 1 begins again at its start
    ptr, ep_rew, ep_len, ep_start = results[2]
    np.testing.assert_array_equal(ptr, [-1, 5, 10])  # cache 0's episode ended: dropped
    np.testing.assert_array_equal(ep_len, [3, 0, 0])
    np.testing.assert_allclose(ep_rew, [4.5, 0.0, 0.0])
    np.testing.assert_array_equal(ep_start, [-1, 4, 8])
    assert len(buf) == 5
    np.testing.assert_array_equal(np.sort(buf.sample_indices(0)), [4, 5, 8, 9, 10])
    np.testing.assert_array_equal(buf.obs, [0, 1, 2, 0, 1, 2, 0, 0, 0, 1, 2, 0])
