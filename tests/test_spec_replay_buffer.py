"""The spec's ReplayBuffer examples (sections 3, 4, 5, 8, 10, 11), asserting the printed output."""

from __future__ import annotations

import os
import pickle
import tempfile

import h5py
import numpy as np
import pytest

from replaybuf import Batch, ReplayBuffer


def lines(text: str) -> list[str]:
    """The spec lost its indentation: compare line by line, stripped."""
    return [line.strip() for line in text.strip().splitlines()]


def step(i: int, **overrides: object) -> Batch:
    fields: dict[str, object] = dict(
        obs=i, act=i, rew=float(i), terminated=False, truncated=False, obs_next=i + 1, info={}
    )
    fields.update(overrides)
    return Batch(**fields)


# -- 3.1 / 3.2 ---------------------------------------------------------------------------------


def test_construction_prints() -> None:
    buf = ReplayBuffer(
        size=20,
        stack_num=1,
        ignore_obs_next=False,
        save_only_last_obs=False,
        sample_avail=False,
        random_seed=42,
    )
    assert f"Buffer created: {buf}" == "Buffer created: ReplayBuffer()"
    assert buf.maxsize == 20
    assert len(buf) == 0


def test_reserved_and_required_keys() -> None:
    assert ReplayBuffer._reserved_keys == (
        "obs",
        "act",
        "rew",
        "terminated",
        "truncated",
        "done",
        "obs_next",
        "info",
        "policy",
    )
    assert ReplayBuffer._required_keys_for_add == {
        "act",
        "truncated",
        "rew",
        "done",
        "obs",
        "terminated",
    }


def test_good_batch_structure_prints() -> None:
    good_batch = Batch(
        obs=np.array([1.0, 2.0]),
        act=0,
        rew=1.0,
        terminated=False,
        truncated=False,
        obs_next=np.array([1.5, 2.5]),
        info={"custom_metric": 0.95, "step_count": 10},
    )
    expected = """
Batch(
obs: array([1., 2.]),
act: array(0),
rew: array(1.),
terminated: array(False),
truncated: array(False),
obs_next: array([1.5, 2.5]),
info: Batch(
custom_metric: array(0.95),
step_count: array(10),
),
)"""
    assert lines(str(good_batch)) == lines(expected)


# -- 3.3 / 3.4 ---------------------------------------------------------------------------------


@pytest.fixture
def demo_buf() -> ReplayBuffer:
    buf = ReplayBuffer(size=5)
    for i in range(8):
        buf.add(step(i))
    return buf


def test_circular_queue() -> None:
    buf = ReplayBuffer(size=5)
    for i in range(3):
        buf.add(step(i))
    assert (len(buf), buf.maxsize) == (3, 5)
    assert str(buf.obs[: len(buf)]) == "[0 1 2]"
    for i in range(3, 8):
        buf.add(step(i))
    assert (len(buf), buf.maxsize) == (5, 5)
    assert str(buf.obs[: len(buf)]) == "[5 6 7 3 4]"


def test_indexing_prints(demo_buf: ReplayBuffer) -> None:
    assert lines(str(demo_buf[-1])) == lines("""
Batch(
obs: array(4),
act: array(4),
rew: array(4.),
terminated: array(False),
truncated: array(False),
done: array(False),
obs_next: array(5),
info: Batch(),
policy: Batch(),
)""")
    assert lines(str(demo_buf[-3:])) == lines("""
Batch(
obs: array([7, 3, 4]),
act: array([7, 3, 4]),
rew: array([7., 3., 4.]),
terminated: array([False, False, False]),
truncated: array([False, False, False]),
done: array([False, False, False]),
obs_next: array([8, 4, 5]),
info: Batch(),
policy: Batch(),
)""")
    assert lines(str(demo_buf[np.array([0, 2, 4])])) == lines("""
Batch(
obs: array([5, 7, 4]),
act: array([5, 7, 4]),
rew: array([5., 7., 4.]),
terminated: array([False, False, False]),
truncated: array([False, False, False]),
done: array([False, False, False]),
obs_next: array([6, 8, 5]),
info: Batch(),
policy: Batch(),
)""")


# -- 4 -----------------------------------------------------------------------------------------


def test_episode_tracking_prints() -> None:
    traj_buf = ReplayBuffer(size=20)
    printed = []
    for i in range(4):
        idx, ep_rew, ep_len, ep_start = traj_buf.add(
            step(i, act=i, rew=float(i + 1), terminated=i == 3)
        )
        printed.append(
            f"Step {i}: idx={idx}, ep_rew={ep_rew}, ep_len={ep_len}, ep_start={ep_start}"
        )
    assert printed == [
        "Step 0: idx=[0], ep_rew=[0.], ep_len=[0], ep_start=[0]",
        "Step 1: idx=[1], ep_rew=[0.], ep_len=[0], ep_start=[0]",
        "Step 2: idx=[2], ep_rew=[0.], ep_len=[0], ep_start=[0]",
        "Step 3: idx=[3], ep_rew=[10.], ep_len=[4], ep_start=[0]",
    ]
    for i in range(4, 9):
        idx, ep_rew, ep_len, ep_start = traj_buf.add(step(i, rew=float(i + 1), truncated=i == 8))
    final = (
        f"Final step: idx={idx}, ep_rew={ep_rew[0]:.1f}, ep_len={ep_len[0]}, ep_start={ep_start}"
    )
    assert final == "Final step: idx=[8], ep_rew=35.0, ep_len=5, ep_start=[4]"
    for i in range(9, 12):
        idx, ep_rew, ep_len, ep_start = traj_buf.add(step(i, rew=float(i + 1)))
    latest = f"Latest step: idx={idx}, ep_rew={ep_rew}, ep_len={ep_len} (zeros because not done)"
    assert latest == "Latest step: idx=[11], ep_rew=[0.], ep_len=[0] (zeros because not done)"
    assert len(traj_buf) == 12

    unfinished = traj_buf.unfinished_index()
    assert f"Unfinished episode indices: {unfinished}" == "Unfinished episode indices: [11]"
    assert f"obs={traj_buf.obs[unfinished[0]]}" == "obs=11"
    traj_buf.add(step(12, rew=13.0, terminated=True, obs_next=13))
    assert f"{traj_buf.unfinished_index()}" == "[]"


# -- 5 -----------------------------------------------------------------------------------------


def test_basic_sampling_prints() -> None:
    sample_buf = ReplayBuffer(size=100)
    for i in range(50):
        sample_buf.add(step(i, act=i % 4, rew=np.random.random(), terminated=(i + 1) % 10 == 0))
    batch, indices = sample_buf.sample(batch_size=8)
    assert len(batch) == 8
    assert str(indices) == "[38 28 14 42  7 20 38 18]"
    assert str(batch.obs) == "[38 28 14 42  7 20 38 18]"
    all_data, all_indices = sample_buf.sample(batch_size=None)
    assert len(all_data) == 50
    # Documented: every transition once, in random order.
    assert sorted(all_indices.tolist()) == list(range(50))
    assert all_indices.tolist() != list(range(50))
    ordered_data, ordered_indices = sample_buf.sample(batch_size=0)
    assert len(ordered_data) == 50
    assert f"{ordered_indices[:10]}..." == "[0 1 2 3 4 5 6 7 8 9]..."
    empty, empty_idx = sample_buf.sample(batch_size=-1)
    assert len(empty) == 0 and len(empty_idx) == 0 and empty_idx.dtype.kind == "i"


def frame(i: int, **overrides: object) -> Batch:
    fields: dict[str, object] = dict(
        obs=np.array([i]),
        act=0,
        rew=1.0,
        terminated=False,
        truncated=False,
        obs_next=np.array([i + 1]),
        info={},
    )
    fields.update(overrides)
    return Batch(**fields)


def test_frame_stacking_prints() -> None:
    stack_buf = ReplayBuffer(size=20, stack_num=4)
    for i in range(10):
        stack_buf.add(frame(i, terminated=i == 9))
    stacked = stack_buf.get(index=6, key="obs")
    assert stacked.shape == (4, 1)
    assert str(stacked.flatten()) == "[3 4 5 6]"


def test_frame_stacking_respects_episode_start() -> None:
    boundary_buf = ReplayBuffer(size=20, stack_num=4)
    for i in range(5):
        boundary_buf.add(frame(i, terminated=i == 4))
    for i in range(5, 10):
        boundary_buf.add(frame(i, terminated=i == 9))
    assert str(boundary_buf.get(index=6, key="obs").flatten()) == "[5 5 5 6]"


# -- 8 -----------------------------------------------------------------------------------------


def make_save_buf() -> ReplayBuffer:
    save_buf = ReplayBuffer(size=50)
    for i in range(30):
        save_buf.add(
            Batch(
                obs=np.array([i, i + 1]),
                act=i % 4,
                rew=float(i),
                terminated=(i + 1) % 10 == 0,
                truncated=False,
                obs_next=np.array([i + 1, i + 2]),
                info={"step": i},
            )
        )
    return save_buf


def test_pickle_prints() -> None:
    save_buf = make_save_buf()
    assert len(save_buf) == 30
    loaded_buf = pickle.loads(pickle.dumps(save_buf))
    assert len(loaded_buf) == 30
    assert f"obs[0] = {loaded_buf.obs[0]}" == "obs[0] = [0 1]"
    assert lines(f"info[0] = {loaded_buf.info[0]}") == lines("info[0] = Batch(\nstep: 0,\n)")


def test_hdf5_prints(tmp_path: object) -> None:
    save_buf = make_save_buf()
    with tempfile.NamedTemporaryFile(suffix=".hdf5", delete=False) as tmp:
        hdf5_path = tmp.name
    try:
        save_buf.save_hdf5(hdf5_path, compression="gzip")
        loaded = ReplayBuffer.load_hdf5(hdf5_path)
        assert len(loaded) == 30
        assert np.array_equal(save_buf.obs, loaded.obs)
    finally:
        os.unlink(hdf5_path)


def test_from_data_prints() -> None:
    with tempfile.NamedTemporaryFile(suffix=".hdf5", delete=False) as tmp:
        offline_path = tmp.name
    try:
        with h5py.File(offline_path, "w") as f:
            n = 100
            f.create_dataset("obs", data=np.random.randn(n, 4))
            f.create_dataset("act", data=np.random.randint(0, 2, n))
            f.create_dataset("rew", data=np.random.randn(n))
            f.create_dataset("terminated", data=np.random.random(n) < 0.1)
            f.create_dataset("truncated", data=np.zeros(n, dtype=bool))
            f.create_dataset("done", data=np.random.random(n) < 0.1)
            f.create_dataset("obs_next", data=np.random.randn(n, 4))
        with h5py.File(offline_path, "r") as f:
            offline_buf = ReplayBuffer.from_data(
                obs=f["obs"],
                act=f["act"],
                rew=f["rew"],
                terminated=f["terminated"],
                truncated=f["truncated"],
                done=f["done"],
                obs_next=f["obs_next"],
            )
            terminated = f["terminated"][()]
        assert len(offline_buf) == 100
        assert offline_buf.obs.shape == (100, 4)
        # done is always terminated OR truncated, whatever the file said.
        assert np.array_equal(offline_buf.done, terminated)
    finally:
        os.unlink(offline_path)


# -- 10.1 / 10.3 -------------------------------------------------------------------------------


def test_overflow_keeps_episode_statistics() -> None:
    overflow_buf = ReplayBuffer(size=8)
    printed = []
    for i in range(12):
        idx, ep_rew, ep_len, _ = overflow_buf.add(step(i, act=0, rew=1.0, terminated=i == 11))
        if i in [7, 11]:
            printed.append(f"Step {i}: idx={idx}, buffer_len={len(overflow_buf)}")
    assert printed == ["Step 7: idx=[7], buffer_len=8", "Step 11: idx=[3], buffer_len=8"]
    assert str(overflow_buf.obs[: len(overflow_buf)]) == "[ 8  9 10 11  4  5  6  7]"
    assert f"{ep_rew[0]}" == "12.0"
    assert ep_len[0] == 12


def test_ignore_obs_next_prints() -> None:
    memory_buf = ReplayBuffer(size=10, ignore_obs_next=True)
    for i in range(5):
        memory_buf.add(
            Batch(
                obs=np.array([i, i + 1]),
                act=i,
                rew=1.0,
                terminated=False,
                truncated=False,
                obs_next=np.array([i + 1, i + 2]),
                info={},
            )
        )
    sample, _ = memory_buf.sample(batch_size=1)
    assert str(sample.obs) == "[[3 4]]"
    assert str(sample.obs_next) == "[[4 5]]"
    assert "obs_next" not in memory_buf.state_dict()["data"]


# -- 11 ----------------------------------------------------------------------------------------


def test_done_is_computed() -> None:
    demo = ReplayBuffer(size=10)
    demo.add(Batch(obs=1, act=0, rew=1.0, terminated=True, truncated=False, obs_next=2, info={}))
    assert f"Terminated: {demo.terminated[0]}" == "Terminated: True"
    assert f"Truncated: {demo.truncated[0]}" == "Truncated: False"
    assert f"Done (auto-computed): {demo.done[0]}" == "Done (auto-computed): True"
    # a supplied done is overwritten
    demo.add(Batch(obs=1, act=0, rew=1.0, terminated=False, truncated=False, done=True, obs_next=2))
    assert not demo.done[1]


def test_oversampling_prints() -> None:
    small_buf = ReplayBuffer(size=100)
    for i in range(5):
        small_buf.add(
            Batch(obs=i, act=0, rew=1.0, terminated=False, truncated=False, obs_next=i + 1, info={})
        )
    batch, indices = small_buf.sample(batch_size=20)
    assert len(batch) == 20
    assert str(indices) == "[3 4 2 4 4 1 2 2 2 4 3 2 4 1 3 1 3 4 0 3]"


def test_sample_avail_prints() -> None:
    stack_demo = ReplayBuffer(size=20, stack_num=4, sample_avail=True)
    for i in range(10):
        stack_demo.add(frame(i, terminated=i == 9))
    _, indices = stack_demo.sample(batch_size=5)
    assert str(indices) == "[9 6 7 9 5]"
    assert all(indices >= 3)
    stack_demo2 = ReplayBuffer(size=20, stack_num=4, sample_avail=False)
    for i in range(10):
        stack_demo2.add(frame(i))
    _, indices2 = stack_demo2.sample(batch_size=5)
    assert str(indices2) == "[6 3 7 4 6]"


def test_quick_reference_frame_stacking() -> None:
    buffer = ReplayBuffer(size=100000, stack_num=4, sample_avail=True)
    for i in range(60):
        buffer.add(frame(i))
    stacked_obs = buffer.get(index=50, key="obs")
    assert stacked_obs.flatten().tolist() == [47, 48, 49, 50]
