"""The composed buffer and its seams: a new sampler is one module, state round trips.

``Recent`` below is a whole sampling strategy (a spec and its sampler) written
the way a user or a later module would: it works with one lane or many, with
frame stacks and the complete-stack filter, with caches and with files,
without any buffer class of its own.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from _state import assert_states_equal
from replaybuf import (
    Batch,
    BufferConfig,
    ComposedReplayBuffer,
    MinSize,
    PrioritizedReplayBuffer,
    PrioritizedVectorReplayBuffer,
    ReplayBuffer,
    VectorReplayBuffer,
)
from replaybuf.sampling import Hindsight, Prioritized, Sampler, SamplerContext, SamplerSpec


@dataclass(frozen=True)
class Recent(SamplerSpec):
    """Uniform over each lane's newest ``window`` transitions."""

    kind = "recent-test"
    window: int = 2

    def build(self, ctx: SamplerContext) -> RecentSampler:
        return RecentSampler(self.window, ctx)


class RecentSampler(Sampler):
    def __init__(self, window: int, ctx: SamplerContext) -> None:
        super().__init__(ctx)
        self.window = window

    def candidates(self) -> np.ndarray:
        lanes = self.ctx.lanes
        parts = [lanes.lane_order(j)[-self.window :] for j in range(lanes.num)]
        return np.concatenate(parts) if parts else np.zeros(0, dtype=np.int64)

    def draw_slots(self, batch_size: int) -> np.ndarray:
        pool = self.candidates()
        if pool.size == 0:
            return pool
        return pool[self.ctx.streams.integers(pool.size, batch_size, stream=0)]


def _step(t: int, lanes: int = 1) -> Batch:
    ts = np.arange(lanes) * 100 + t
    return Batch(
        obs=np.stack([ts, -ts], axis=1).astype(np.float32),
        act=ts,
        rew=ts.astype(float),
        terminated=ts % 5 == 4,
        truncated=np.zeros(lanes, bool),
        info={"t": ts},
    )


@pytest.mark.parametrize("lanes", [1, 3])
def test_a_sampler_in_one_module_works_over_any_lanes(lanes: int) -> None:
    buf = ComposedReplayBuffer([6] * lanes, sampler=Recent(window=2), rows_per_lane=True)
    for t in range(9):
        buf.add(_step(t, lanes), buffer_ids=list(range(lanes)))
    batch, indices = buf.sample(40)
    newest = {int(s) for s in buf.last_index} | {int(s) for s in buf.prev(buf.last_index)}
    assert set(indices.tolist()) <= newest and len(batch) == 40
    assert sorted(buf.sample_indices(None).tolist()) == sorted(buf.sample_indices(0).tolist())


def test_a_new_sampler_under_the_complete_stack_filter() -> None:
    buf = ComposedReplayBuffer(
        8, sampler=Recent(window=3), stack_num=3, sample_avail=True, rows_per_lane=False
    )
    for t in range(12):
        one = _step(t)
        buf.add({k: v[0] for k, v in one.items()})
    _, indices = buf.sample(30)
    for slot in indices:  # every drawn stack is complete: three distinct frames
        assert len({int(buf.prev(buf.prev(slot))), int(buf.prev(slot)), int(slot)}) == 3


def test_a_new_sampler_round_trips_through_a_file(tmp_path: Path) -> None:
    buf = ComposedReplayBuffer([5, 5], sampler=Recent(window=4))
    for t in range(7):
        buf.add(_step(t, 2))
    path = tmp_path / "recent.h5"
    buf.save_hdf5(str(path))
    loaded = ComposedReplayBuffer.load_hdf5(str(path))
    assert loaded.config == buf.config and loaded.config.sampler == Recent(window=4)
    assert_states_equal(loaded.state_dict(), buf.state_dict())
    assert loaded.sample(5)[1].tolist() == buf.sample(5)[1].tolist()


def test_prioritized_hindsight_composed_buffer_round_trips(tmp_path: Path) -> None:
    def fn(ag: np.ndarray, g: np.ndarray) -> np.ndarray:
        return -(np.abs(ag - g).sum(-1) > 0).astype(float)

    buf = ComposedReplayBuffer(
        [10, 10],
        sampler=Prioritized(alpha=0.7, beta=0.3, weight_norm=False),
        transforms=[Hindsight(fn, horizon=4)],
    )
    for t in range(8):
        ob = {
            "observation": np.array([[t], [t + 50]]),
            "achieved_goal": np.array([[t], [t + 50]]),
            "desired_goal": np.array([[99], [99]]),
        }
        buf.add(
            Batch(
                obs=ob,
                act=np.zeros(2, np.int64),
                rew=-np.ones(2),
                terminated=np.array([t % 4 == 3] * 2),
                truncated=np.zeros(2, bool),
                obs_next=ob,
            )
        )
    batch, indices = buf.sample(8)
    assert batch.weight.shape == (8,) and "weight" not in buf.state_dict()["data"]
    buf.update_weight(indices, np.linspace(0.1, 2.0, 8))
    buf.set_beta(0.9)
    path = tmp_path / "composed.h5"
    buf.save_hdf5(str(path))
    loaded = ComposedReplayBuffer.load_hdf5(str(path), compute_reward_fn=fn)
    assert loaded.config == buf.config and loaded.options["beta"] == 0.9
    assert_states_equal(loaded.state_dict(), buf.state_dict())
    a, b = loaded.sample(6), buf.sample(6)
    assert a[1].tolist() == b[1].tolist() and a[0].weight.tolist() == b[0].weight.tolist()


def test_config_is_one_frozen_dataclass_and_checks_itself() -> None:
    buf = PrioritizedReplayBuffer(10, alpha=0.5, beta=0.4, stack_num=2)
    config = buf.config
    assert isinstance(config, BufferConfig) and config.sampler == Prioritized(0.5, 0.4)
    with pytest.raises(AttributeError):
        config.stack_num = 3  # type: ignore[misc]
    assert ComposedReplayBuffer.from_config(config).options == buf.options
    with pytest.raises(ValueError, match="stack_num"):
        config.replace(stack_num=0)
    with pytest.raises(TypeError, match="sampler"):
        BufferConfig(capacities=(4,), sampler="prioritized")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="HER"):
        ComposedReplayBuffer(4, transforms=[Hindsight(None, horizon=2)], stack_num=2)
    with pytest.raises(TypeError, match="unexpected keyword"):
        VectorReplayBuffer(10, 2, stak_num=2)


def test_state_dict_round_trip_and_atomic_load_state_dict() -> None:
    buf = VectorReplayBuffer(12, 3, stack_num=2)
    for t in range(5):
        buf.add(_step(t, 3))
    state = buf.state_dict()
    other = VectorReplayBuffer(12, 3, stack_num=2)
    other.load_state_dict(state)
    assert_states_equal(other.state_dict(), state)
    bad = buf.state_dict()
    bad["lanes"]["lengths"] = np.array([9, 9, 9])
    before = other.state_dict()
    with pytest.raises(ValueError, match="lengths"):
        other.load_state_dict(bad)
    assert_states_equal(other.state_dict(), before)  # nothing changed


def test_pickle_carries_config_and_state() -> None:
    buf = PrioritizedReplayBuffer(6, alpha=0.6, beta=0.4)
    for t in range(8):
        buf.add(dict(obs=t, act=t, rew=1.0, terminated=t == 3, truncated=False))
    _, idx = buf.sample(3)
    buf.update_weight(idx, np.array([1.0, 2.0, 3.0]))
    copy: Any = pickle.loads(pickle.dumps(buf))
    assert type(copy) is PrioritizedReplayBuffer and copy.config == buf.config
    assert_states_equal(copy.state_dict(), buf.state_dict())
    assert copy.sample(4)[1].tolist() == buf.sample(4)[1].tolist()


def test_every_array_comes_from_the_backing() -> None:
    buf = PrioritizedReplayBuffer(8, alpha=0.6, beta=0.4, stack_num=2, sample_avail=True)
    buf.add(dict(obs=np.zeros(3), act=0, rew=1.0, terminated=False, truncated=False))
    names = set(buf._ctx.backing.names())
    assert {"lanes/table", "lanes/returns", "lanes/generation", "rng/keys", "rng/pos"} <= names
    assert {"sampler/priority/sum", "sampler/available/sum", "columns/obs", "columns/rew"} <= names
    table = buf._ctx.backing["lanes/table"]
    buf.reset()
    assert buf._ctx.backing["lanes/table"] is table  # cleared in place


def test_plain_buffers_have_no_priority_methods() -> None:
    # Tianshou's algorithms test hasattr(buffer, "update_weight") to decide on weights.
    assert not hasattr(ReplayBuffer(4), "update_weight")
    assert not hasattr(VectorReplayBuffer(4, 2), "weight")
    assert hasattr(PrioritizedReplayBuffer(4, alpha=0.5, beta=0.5), "update_weight")


def test_end_episodes_truncates_the_newest_transitions_and_starts_afresh() -> None:
    buf = VectorReplayBuffer(12, 3, stack_num=2)
    buf.add(_step(0, 3))
    buf.add(_step(1, 3))  # lanes: t = 0, 1 (no episode has ended: ts % 5 == 4 only later)
    before = buf.state_dict()
    with pytest.raises(IndexError, match="out of range"):
        buf.end_episodes([3])
    with pytest.raises(ValueError, match="more than once"):
        buf.end_episodes([1, 1])
    assert_states_equal(buf.state_dict(), before)  # refused: nothing changed
    marked = buf.end_episodes([0, 2])
    assert marked.tolist() == [1, 9] and buf.end_episodes([0]).tolist() == [-1]
    assert buf.truncated[[1, 9]].all() and not buf.truncated[5]
    _, _, ep_len, ep_start = buf.add(_step(2, 3))
    assert ep_len.tolist() == [0, 0, 0] and ep_start.tolist() == [2, 4, 10]
    assert buf.prev(2) == 2 and buf.prev(6) == 5  # a new episode in lanes 0 and 2 only
    np.testing.assert_array_equal(buf.get(2, "obs")[:, 0], [2, 2])  # no stack across it


def test_end_episodes_of_a_cached_buffer_commits_them() -> None:
    from replaybuf import CachedReplayBuffer

    buf = CachedReplayBuffer(ReplayBuffer(10), cached_buffer_num=2, max_episode_length=5)
    buf.add(_step(0, 2), buffer_ids=[0, 1])
    buf.add(_step(1, 2), buffer_ids=[0, 1])
    committed = buf.end_episodes([1])
    assert committed.tolist() == [1] and len(buf.main_buffer) == 2
    assert buf.main_buffer[:].act.tolist() == [100, 101] and buf.truncated[1]
    assert len(buf.cached_buffers[1]) == 0 and len(buf.cached_buffers[0]) == 2


def test_a_spec_subclass_does_not_take_over_its_parents_kind() -> None:
    from replaybuf.sampling import Uniform, sampler_spec
    from replaybuf.sampling.base import SamplerSpec

    class Tweaked(Uniform):  # inherits kind "uniform"
        pass

    assert type(sampler_spec("uniform", {})) is Uniform
    with pytest.raises(TypeError, match="claims the kind 'uniform'"):

        class Impostor(SamplerSpec):
            kind = "uniform"

    assert type(sampler_spec("uniform", {})) is Uniform
    assert Tweaked().kind == "uniform"


def test_repr_summarises_and_never_prints_the_slots(tmp_path: Path) -> None:
    assert repr(ReplayBuffer(20)) == "ReplayBuffer()"  # nothing stored: as the spec prints it
    buf = PrioritizedVectorReplayBuffer(
        1_000_000, 4, alpha=0.6, beta=0.4, stack_num=4, ignore_obs_next=True
    )
    buf.add(
        Batch(obs=np.zeros((4, 84, 84), np.uint8), act=[0, 1, 2, 3], rew=np.ones(4),
              terminated=np.zeros(4, bool), truncated=np.zeros(4, bool),
              info={"env_id": np.arange(4), "raw": np.array([None, "a", 1, None], object)})
    )  # fmt: skip
    text = repr(buf)
    assert str(buf) == text
    lines = text.splitlines()
    assert lines[0] == (
        "PrioritizedVectorReplayBuffer(len=4, maxsize=1000000, buffer_num=4, stack_num=4, "
        "ignore_obs_next=True, alpha=0.6, beta=0.4, weight_norm=True)"
    )
    assert lines[1:] == [
        "    obs: uint8 (84, 84)",
        "    act: int64",
        "    rew: float64",
        "    terminated: bool",
        "    truncated: bool",
        "    info.env_id: int64",
        "    info.raw: object",
        "    done: bool",
    ]
    many = ReplayBuffer(5)
    many.add(Batch(obs=0, act=0, rew=0.0, terminated=False, truncated=False,
                   info={f"k{i:02d}": i for i in range(30)}))  # fmt: skip
    lines = repr(many).splitlines()
    assert len(lines) == 1 + 16 + 1 and lines[-1] == "    ... (20 more keys)"  # 36 keys
    disk = ReplayBuffer(8, storage="memmap", path=str(tmp_path / "b"))
    disk.add(Batch(obs=0, act=0, rew=0.0, terminated=False, truncated=False))
    assert repr(disk).splitlines()[0] == (
        f"ReplayBuffer(len=1, maxsize=8, storage='memmap', path={str(tmp_path / 'b')!r})"
    )
    disk.close()
    assert repr(disk) == f"ReplayBuffer(closed, path={str(tmp_path / 'b')!r})"
    limited = ReplayBuffer(8, rate_limiter=MinSize(3))
    limited.add(Batch(obs=0, act=0, rew=0.0, terminated=False, truncated=False))
    assert (
        repr(limited).splitlines()[0] == "ReplayBuffer(len=1, maxsize=8, rate_limiter=MinSize(n=3))"
    )
