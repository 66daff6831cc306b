"""replaybuf.tianshou buffers inside Tianshou 2.0.1's own Collector, DQN and trainer."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

ts = pytest.importorskip("tianshou.data")
torch = pytest.importorskip("torch")

from tianshou.algorithm.algorithm_base import Algorithm  # noqa: E402
from tianshou.env import DummyVectorEnv  # noqa: E402

import replaybuf  # noqa: E402
import replaybuf.tianshou as rt  # noqa: E402

CLASSES = [
    rt.ReplayBuffer,
    rt.ReplayBufferManager,
    rt.VectorReplayBuffer,
    rt.PrioritizedReplayBuffer,
    rt.PrioritizedReplayBufferManager,
    rt.PrioritizedVectorReplayBuffer,
    rt.CachedReplayBuffer,
    rt.HERReplayBuffer,
    rt.HERReplayBufferManager,
    rt.HERVectorReplayBuffer,
]


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_classes_are_both_and_run_only_replaybuf_code(cls: type) -> None:
    assert issubclass(cls, getattr(replaybuf, cls.__name__))
    assert issubclass(cls, getattr(ts, cls.__name__))
    for name in dir(cls):
        if name.startswith("_"):
            continue
        owner = next(c for c in cls.__mro__ if name in vars(c))
        assert not owner.__module__.startswith("tianshou"), f"{cls.__name__}.{name} is Tianshou's"


def _rows(t: int, n: int) -> ts.Batch:
    done = np.array([(t + j) % 5 == 4 for j in range(n)])
    return ts.Batch(
        obs=np.full((n, 2), t, dtype=np.float32) + np.arange(n)[:, None],
        act=np.arange(n) % 2,
        rew=np.linspace(0.5, 1.5, n) + t,
        terminated=done,
        truncated=np.zeros(n, dtype=bool),
        obs_next=np.full((n, 2), t + 1, dtype=np.float32),
        info=ts.Batch(),
        policy=ts.Batch(),
        dist=None,
    )


def test_nstep_return_matches_the_reference() -> None:
    ours = rt.VectorReplayBuffer(40, 4)
    ref = ts.VectorReplayBuffer(40, 4)
    for t in range(13):
        for buf in (ours, ref):
            buf.add(_rows(t, 4), buffer_ids=np.arange(4))
    indices = ref.sample_indices(0)
    np.testing.assert_array_equal(ours.sample_indices(0), indices)

    def target_q(buffer: object, idx: np.ndarray) -> torch.Tensor:
        obs_next = buffer[idx].obs_next  # type: ignore[index]
        return torch.as_tensor(obs_next.sum(-1, keepdims=True), dtype=torch.float32)

    for n_step in (1, 3):
        got = Algorithm.compute_nstep_return(
            ours[indices], ours, indices, target_q, gamma=0.9, n_step=n_step
        )
        want = Algorithm.compute_nstep_return(
            ref[indices], ref, indices, target_q, gamma=0.9, n_step=n_step
        )
        assert isinstance(got, ts.Batch)
        torch.testing.assert_close(got.returns, want.returns)


def test_collector_accepts_vector_and_cached_buffers() -> None:
    from tianshou.algorithm.modelfree.dqn import DiscreteQLearningPolicy
    from tianshou.data import Collector
    from tianshou.utils.net.common import Net

    envs = DummyVectorEnv([lambda: gym.make("CartPole-v1") for _ in range(4)])
    envs.seed(0)
    policy = DiscreteQLearningPolicy(
        model=Net(state_shape=4, action_shape=2), action_space=gym.spaces.Discrete(2)
    )
    for buf in (rt.VectorReplayBuffer(400, 4), rt.CachedReplayBuffer(rt.ReplayBuffer(400), 4, 100)):
        collector = Collector(policy, envs, buf)
        collector.reset()
        stats = collector.collect(n_step=120, random=True)
        assert len(buf) >= 120 - 4 * 100 * isinstance(buf, rt.CachedReplayBuffer)
        assert stats.n_collected_steps >= 120
        batch, _ = buf.sample(8)
        assert isinstance(batch, ts.Batch) and batch.obs.shape == (8, 4)
    with pytest.raises(ValueError, match="buffers"):
        Collector(policy, envs, rt.VectorReplayBuffer(400, 2))
    envs.close()


def test_prioritized_updates_reach_the_sum_tree() -> None:
    buf = rt.PrioritizedVectorReplayBuffer(40, 4, alpha=0.6, beta=0.4)
    for t in range(6):
        buf.add(_rows(t, 4), buffer_ids=np.arange(4))
    batch, idx = buf.sample(16)
    assert isinstance(batch, ts.Batch) and batch.weight.shape == (16,)
    before = buf.weight[idx].copy()
    buf.update_weight(idx, torch.full((16,), 5.0))
    assert (buf.weight[idx] != before).all()


def test_dqn_learns_as_with_tianshous_buffers() -> None:
    from _tianshou_dqn import ENVS, train

    ref_return, _ = train(lambda: ts.VectorReplayBuffer(20_000, ENVS), seed=0)
    our_return, ours = train(lambda: rt.VectorReplayBuffer(20_000, ENVS), seed=0)
    prio_return, prio = train(
        lambda: rt.PrioritizedVectorReplayBuffer(20_000, ENVS, alpha=0.6, beta=0.4), seed=0
    )
    assert len(ours) > 3000 and len(prio) > 3000
    # A random CartPole policy averages about 22; the reference's buffer gets well past it.
    assert ref_return > 40
    # The uniform buffer reproduces the reference's sampling streams, so the same seeds
    # train the same network (here the returns agree exactly, seeds 0-3).
    assert our_return >= 0.8 * ref_return
    # Prioritized replay draws other batches, so its run is another training run, with a
    # spread of its own on every machine's floating point (seeds 0-3 here: 102-188 against
    # the reference's 79-163): it must learn well past random, as the reference does, but
    # is not tied to the reference's result (a ratio of the two would add both spreads).
    assert prio_return > 40
    priorities = prio.weight[prio.stored_indices()]
    assert priorities.min() < priorities.max()  # Tianshou's DQN fed TD errors back


@pytest.mark.parametrize(
    "name", ["ReplayBuffer", "VectorReplayBuffer", "PrioritizedVectorReplayBuffer"]
)
def test_saved_adapter_buffers_load_back_as_adapters(name: str, tmp_path: object) -> None:
    cls = getattr(rt, name)
    kwargs = {"alpha": 0.6, "beta": 0.4} if "Prioritized" in name else {}
    buf = cls(20, **kwargs) if name == "ReplayBuffer" else cls(20, 2, **kwargs)
    n = buf.buffer_num
    for t in range(3):
        buf.add(
            ts.Batch(
                obs=np.full((n, 2), t, dtype=np.float32),
                act=np.zeros(n, int),
                rew=np.ones(n),
                terminated=np.zeros(n, bool),
                truncated=np.zeros(n, bool),
            ),
            buffer_ids=list(range(n)),
        )
    path = str(tmp_path) + "/buf.h5"  # type: ignore[operator]
    buf.save_hdf5(path)
    loaded = cls.load_hdf5(path)
    assert type(loaded) is cls and len(loaded) == 3 * n
    assert isinstance(loaded.sample(2)[0], ts.Batch)
    # The file holds the replaybuf class, which replaybuf itself loads too.
    assert type(getattr(replaybuf, name).load_hdf5(path)) is getattr(replaybuf, name)
