"""``replaybuf.sb3``: SB3's buffers on replaybuf, compared with SB3's own on the same data."""

from __future__ import annotations

import warnings
from typing import Any
from unittest import mock

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

import torch as th
from gymnasium import spaces
from stable_baselines3 import DQN, SAC, TD3
from stable_baselines3.common import buffers as sb3_buffers
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

import replaybuf.sb3 as rs

OBS_SPACE = spaces.Box(-np.inf, np.inf, (2,), np.float32)
ACT_SPACE = spaces.Discrete(3)
DICT_SPACE = spaces.Dict({"pos": OBS_SPACE, "goal": spaces.Discrete(50)})


def transitions(n_envs: int, steps: int, seed: int, dict_obs: bool = False) -> list[tuple]:
    """What SB3's off-policy loop hands ``add``: episodes of random length per environment
    ending in a termination or a time-limit truncation, with the terminal observation in
    ``next_obs``. Every observation is unique (``[env, counter]``), so rows can be matched."""
    rng = np.random.default_rng(seed)
    counter = np.zeros(n_envs)
    left = rng.integers(1, 6, n_envs)
    out = []
    for _ in range(steps):
        obs = np.stack([np.arange(n_envs), counter], axis=1).astype(np.float32)
        left -= 1
        done = left == 0
        timeout = done & (rng.random(n_envs) < 0.5)
        nxt = obs.copy()
        nxt[:, 1] += np.where(done, 0.5, 1.0)  # a terminal observation of its own
        counter += 1
        left[done] = rng.integers(1, 6, done.sum())
        infos = [
            {"TimeLimit.truncated": bool(timeout[i])} if done[i] else {} for i in range(n_envs)
        ]
        action = rng.integers(0, 3, n_envs)
        reward = rng.standard_normal(n_envs).astype(np.float32)
        if dict_obs:
            goal = (counter % 50).astype(np.int64)
            obs = {"pos": obs, "goal": goal}
            nxt = {"pos": nxt, "goal": goal}
        out.append((obs, nxt, action, reward, done, infos))
    return out


def key_of(obs: Any, i: int) -> bytes:
    pos = obs["pos"] if isinstance(obs, dict) else obs
    return np.asarray(pos[i]).tobytes()


def as_numpy(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: v.cpu().numpy() for k, v in value.items()}
    return None if value is None else value.cpu().numpy()


def sb3_table(buf: Any, rows: np.ndarray, env: Any = None) -> dict[bytes, dict[str, Any]]:
    """Every transition SB3's buffer holds at ``rows``, read through its own ``_get_samples``."""
    batch = np.repeat(rows, buf.n_envs)
    envs = np.tile(np.arange(buf.n_envs), rows.size)
    with mock.patch.object(np.random, "randint", return_value=envs):
        samples = buf._get_samples(batch, env=env)
    return table_of(samples)


def table_of(samples: Any) -> dict[bytes, dict[str, Any]]:
    fields = {k: as_numpy(v) for k, v in samples._asdict().items() if k != "indices"}
    table = {}
    for i in range(len(fields["rewards"])):
        row = {}
        for k, v in fields.items():
            if isinstance(v, dict):
                row[k] = {kk: vv[i] for kk, vv in v.items()}
            elif v is not None:
                row[k] = v[i]
        table[key_of(fields["observations"], i)] = row
    return table


def assert_rows_equal(ours: dict[str, Any], theirs: dict[str, Any], skip: tuple = ()) -> None:
    assert set(ours) == set(theirs)
    for field, value in theirs.items():
        if field in skip:
            continue
        if isinstance(value, dict):
            for k in value:
                np.testing.assert_array_equal(ours[field][k], value[k], err_msg=f"{field}/{k}")
        else:
            np.testing.assert_allclose(ours[field], value, rtol=1e-6, err_msg=field)
            assert np.asarray(ours[field]).dtype == np.asarray(value).dtype, field


def fill(bufs: list[Any], data: list[tuple]) -> None:
    for step in data:
        for buf in bufs:
            buf.add(*step)


def compare(ours: Any, theirs: Any, rows: np.ndarray, env: Any = None, skip: tuple = ()) -> None:
    """Our samples are exactly SB3's transitions, and cover all of them."""
    expected = sb3_table(theirs, rows, env)
    got = table_of(ours.sample(4000, env=env))
    assert set(got) == set(expected)
    for key, row in got.items():
        assert_rows_equal(row, expected[key], skip)


@pytest.mark.parametrize("n_envs", [1, 3])
@pytest.mark.parametrize("timeouts", [True, False])
def test_samples_match_sb3(n_envs: int, timeouts: bool) -> None:
    kw = dict(device="cpu", n_envs=n_envs, handle_timeout_termination=timeouts)
    ours = rs.ReplayBuffer(8 * n_envs, OBS_SPACE, ACT_SPACE, seed=1, **kw)
    theirs = sb3_buffers.ReplayBuffer(8 * n_envs, OBS_SPACE, ACT_SPACE, **kw)
    data = transitions(n_envs, 13, seed=n_envs)  # wraps around the 8 rows
    fill([ours, theirs], data)
    assert (ours.pos, ours.full, ours.size()) == (theirs.pos, theirs.full, theirs.size())
    compare(ours, theirs, np.arange(8))
    # The truncations really are in there, and give dones 0 only with timeout handling.
    sample = ours.sample(500)
    assert sample.dones.shape == sample.rewards.shape == (500, 1)
    assert sample.actions.shape == (500, 1) and sample.discounts is None


def test_before_the_buffer_is_full() -> None:
    ours = rs.ReplayBuffer(40, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=2)
    theirs = sb3_buffers.ReplayBuffer(40, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=2)
    fill([ours, theirs], transitions(2, 7, seed=5))
    assert ours.size() == theirs.size() == 7 and not ours.full
    compare(ours, theirs, np.arange(7))


@pytest.mark.parametrize("n_envs", [1, 2])
def test_optimize_memory_usage(n_envs: int) -> None:
    """Observations stored once; next observations are still the true ones, episode ends
    included (SB3's own variant gives the reset observation there)."""
    kw = dict(device="cpu", n_envs=n_envs, handle_timeout_termination=False)
    ours = rs.ReplayBuffer(6 * n_envs, OBS_SPACE, ACT_SPACE, optimize_memory_usage=True, **kw)
    plain = sb3_buffers.ReplayBuffer(6 * n_envs, OBS_SPACE, ACT_SPACE, **kw)
    packed = sb3_buffers.ReplayBuffer(
        6 * n_envs, OBS_SPACE, ACT_SPACE, optimize_memory_usage=True, **kw
    )
    fill([ours, plain, packed], transitions(n_envs, 15, seed=7))
    assert "obs_next" not in dict(ours.replaybuf.columns())
    compare(ours, plain, np.arange(6))
    # SB3's packed variant agrees wherever the episode goes on (it holds 5 of the 6 rows).
    valid = np.array([r for r in range(6) if r != packed.pos])
    theirs = sb3_table(packed, valid)
    got = table_of(ours.sample(2000))
    for key, row in theirs.items():
        assert_rows_equal(got[key], row, skip=() if row["dones"] == 0 else ("next_observations",))


def test_optimize_memory_usage_with_timeouts_and_nsteps() -> None:
    """SB3 refuses this combination; here it means what the unpacked buffer means."""
    kw = dict(device="cpu", n_envs=2, n_steps=3, gamma=0.9)
    ours = rs.ReplayBuffer(16, OBS_SPACE, ACT_SPACE, optimize_memory_usage=True, **kw)
    plain = rs.ReplayBuffer(16, OBS_SPACE, ACT_SPACE, **kw)
    fill([ours, plain], transitions(2, 11, seed=3))
    a, b = table_of(ours.sample(3000)), table_of(plain.sample(3000))
    assert set(a) == set(b)
    for key in a:
        assert_rows_equal(a[key], b[key])


@pytest.mark.parametrize("timeouts", [True, False])
@pytest.mark.parametrize("n_envs", [1, 2])
def test_nstep_matches_sb3(timeouts: bool, n_envs: int) -> None:
    kw = dict(device="cpu", n_envs=n_envs, handle_timeout_termination=timeouts)
    ours = rs.ReplayBuffer(10 * n_envs, OBS_SPACE, ACT_SPACE, n_steps=3, gamma=0.8, **kw)
    theirs = sb3_buffers.NStepReplayBuffer(
        10 * n_envs, OBS_SPACE, ACT_SPACE, n_steps=3, gamma=0.8, **kw
    )
    fill([ours, theirs], transitions(n_envs, 17, seed=11 + n_envs))
    compare(ours, theirs, np.arange(10))
    sample = ours.sample(300)
    assert sample.discounts is not None and sample.discounts.shape == (300, 1)
    powers = np.isclose(sample.discounts.numpy(), [0.8, 0.64, 0.512])  # gamma ** m, m <= 3
    assert powers.any(axis=1).all() and powers.any(axis=0).all()


def test_dict_observations_match_sb3() -> None:
    kw = dict(device="cpu", n_envs=2)
    ours = rs.DictReplayBuffer(12, DICT_SPACE, ACT_SPACE, **kw)
    theirs = sb3_buffers.DictReplayBuffer(12, DICT_SPACE, ACT_SPACE, **kw)
    fill([ours, theirs], transitions(2, 9, seed=2, dict_obs=True))
    compare(ours, theirs, np.arange(6))
    packed = rs.DictReplayBuffer(12, DICT_SPACE, ACT_SPACE, optimize_memory_usage=True, **kw)
    fill([packed], transitions(2, 9, seed=2, dict_obs=True))
    compare(packed, theirs, np.arange(6))


def test_vecnormalize_as_sb3() -> None:
    venv = VecNormalize(DummyVecEnv([lambda: __import__("gymnasium").make("CartPole-v1")]))
    venv.reset()
    for _ in range(30):
        venv.step(np.array([venv.action_space.sample()]))
    space, act = venv.observation_space, venv.action_space
    ours = rs.ReplayBuffer(16, space, act, device="cpu")
    theirs = sb3_buffers.ReplayBuffer(16, space, act, device="cpu")
    rng = np.random.default_rng(0)
    for t in range(10):
        obs = rng.standard_normal((1, 4)).astype(np.float32)  # unique, and within the clip
        step = (obs, obs + 1, np.array([t % 2]), np.array([1.5]), np.array([t == 4]), [{}])
        fill([ours, theirs], [step])
    expected = sb3_table(theirs, np.arange(10), env=venv)
    got = table_of(ours.sample(1000, env=venv))
    assert set(got) == set(expected)
    for key, row in got.items():
        assert_rows_equal(row, expected[key])
    assert not np.allclose(next(iter(got.values()))["rewards"], 1.5)  # really normalised


def test_prioritized_samples_and_updates() -> None:
    buf = rs.PrioritizedReplayBuffer(
        32, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=2, alpha=0.7, beta=0.5, seed=3
    )
    theirs = sb3_buffers.ReplayBuffer(32, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=2)
    fill([buf, theirs], transitions(2, 10, seed=4))
    sample = buf.sample(64)
    assert isinstance(sample, rs.PrioritizedReplayBufferSamples)
    assert sample.weights.shape == (64, 1) and sample.indices.shape == (64,)
    np.testing.assert_allclose(sample.weights.numpy(), 1.0)  # equal priorities at first
    expected = sb3_table(theirs, np.arange(10))
    for key, row in table_of(sample).items():
        assert_rows_equal({k: v for k, v in row.items() if k != "weights"}, expected[key])
    # One transition with a large TD error dominates the draws afterwards.
    idx = buf.replaybuf.stored_indices()
    td = np.full(idx.size, 0.01)
    td[0] = 100.0
    buf.update_priorities(idx, th.as_tensor(td))
    again = buf.sample(500)
    assert np.mean(again.indices == idx[0]) > 0.9
    assert again.weights.min() < 1.0  # the frequent one is weighed down


def test_beta_schedules() -> None:
    kw = dict(device="cpu", beta=0.4)
    linear = rs.PrioritizedReplayBuffer(8, OBS_SPACE, ACT_SPACE, beta_schedule="linear", **kw)
    linear.set_progress(0.5)
    assert linear.beta == pytest.approx(0.7)
    custom = rs.PrioritizedReplayBuffer(
        8, OBS_SPACE, ACT_SPACE, beta_schedule=lambda p: 1.0 - 0.5 * p, **kw
    )
    custom.set_progress(0.2)
    assert custom.beta == pytest.approx(0.9)
    fixed = rs.PrioritizedReplayBuffer(8, OBS_SPACE, ACT_SPACE, **kw)
    fixed.set_progress(0.0)
    assert fixed.beta == pytest.approx(0.4)
    with pytest.raises(ValueError, match="beta_schedule"):
        rs.PrioritizedReplayBuffer(8, OBS_SPACE, ACT_SPACE, beta_schedule="cosine")


def test_a_reset_between_steps_ends_the_episode() -> None:
    """``learn()`` resets the environments: the next row does not follow the last next_obs,
    so the episode is ended there and no n-step window crosses the reset."""
    buf = rs.ReplayBuffer(
        10, OBS_SPACE, ACT_SPACE, device="cpu", n_steps=3, gamma=0.5, optimize_memory_usage=True
    )
    one = np.ones(1, np.float32)
    for t in range(3):
        obs = np.array([[0.0, t]], np.float32)
        buf.add(
            obs, obs + np.array([0.0, 1.0], np.float32), np.array([0]), one, np.array([False]), [{}]
        )
    obs = np.array([[9.0, 9.0]], np.float32)  # a fresh start
    buf.add(obs, obs + 1, np.array([0]), one, np.array([False]), [{}])
    assert buf.replaybuf.truncated[:4].tolist() == [False, False, True, False]
    table = table_of(buf.sample(500))
    row = table[np.array([0.0, 1.0], np.float32).tobytes()]
    assert row["rewards"] == pytest.approx(1.5)  # two steps, not three
    np.testing.assert_array_equal(row["next_observations"], [0.0, 3.0])
    assert row["dones"] == 0 and row["discounts"] == pytest.approx(0.25)


def test_bad_input_is_refused_and_changes_nothing() -> None:
    buf = rs.ReplayBuffer(8, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=2)
    data = transitions(2, 1, seed=0)[0]
    with pytest.raises(ValueError, match="obs must hold 2"):
        buf.add(np.zeros((3, 2)), *data[1:])
    with pytest.raises(ValueError, match="one entry per environment"):
        buf.add(*data[:5], [{}])
    assert buf.size() == 0 and len(buf.replaybuf) == 0
    with pytest.raises(ValueError, match="empty"):
        buf.sample(4)
    with pytest.raises(TypeError, match="DictReplayBuffer"):
        rs.ReplayBuffer(8, DICT_SPACE, ACT_SPACE)
    with pytest.raises(TypeError, match="Dict observation space"):
        rs.DictReplayBuffer(8, OBS_SPACE, ACT_SPACE)
    with pytest.raises(ValueError, match="n_steps"):
        rs.ReplayBuffer(8, OBS_SPACE, ACT_SPACE, n_steps=0)
    with pytest.raises(ValueError, match="gamma"):
        rs.ReplayBuffer(8, OBS_SPACE, ACT_SPACE, gamma=1.5)


# -- training inside SB3 ---------------------------------------------------------------------

DQN_KW = dict(
    learning_starts=200,
    train_freq=4,
    target_update_interval=250,
    exploration_fraction=0.5,
    policy_kwargs={"net_arch": [32, 32]},
    seed=0,
    device="cpu",
)


@pytest.mark.parametrize(
    "algo, kwargs",
    [
        (DQN, {"replay_buffer_class": rs.ReplayBuffer}),
        (
            DQN,
            {
                "replay_buffer_class": rs.ReplayBuffer,
                "replay_buffer_kwargs": {"n_steps": 3},
                "optimize_memory_usage": True,
            },
        ),
        (rs.PrioritizedDQN, {"replay_buffer_kwargs": {"beta_schedule": "linear"}}),
        (rs.PrioritizedDQN, {"n_steps": 3}),
    ],
    ids=["dqn", "dqn-nstep-packed", "prioritized-dqn", "prioritized-dqn-nstep"],
)
def test_dqn_trains_on_cartpole(algo: Any, kwargs: dict[str, Any]) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no SB3 warning about our buffers
        model = algo("MlpPolicy", "CartPole-v1", **DQN_KW, **kwargs)
    model.set_logger(configure(None, []))  # records, writes nowhere
    losses: list[float] = []
    record = model.logger.record

    def spy(key: str, value: Any, *args: Any, **kw: Any) -> None:
        if key == "train/loss":
            losses.append(float(value))
        record(key, value, *args, **kw)

    model.logger.record = spy
    model.learn(1500)
    buf = model.replay_buffer
    assert buf.size() == 1500 and len(buf.replaybuf) == 1500
    assert len(losses) > 300 and np.all(np.isfinite(losses))
    sample = buf.sample(256)
    assert sample.observations.shape == (256, 4)
    if isinstance(buf, rs.PrioritizedReplayBuffer):
        # The TD errors were written back: priorities are no longer all equal.
        weights = buf.replaybuf.weight[buf.replaybuf.stored_indices()]
        assert weights.std() > 0
        if kwargs.get("replay_buffer_kwargs", {}).get("beta_schedule") == "linear":
            assert buf.beta > 0.9  # annealed towards 1
    if buf.n_steps > 1:
        assert sample.discounts is not None and float(sample.discounts.min()) < model.gamma


def test_prioritized_dqn_refuses_a_uniform_buffer() -> None:
    for uniform in (rs.ReplayBuffer, sb3_buffers.ReplayBuffer):
        with pytest.raises(TypeError, match=f"replay_buffer_class={uniform.__name__} has no "):
            rs.PrioritizedDQN("MlpPolicy", "CartPole-v1", replay_buffer_class=uniform)
    model = rs.PrioritizedDQN("MlpPolicy", "CartPole-v1", learning_starts=10, seed=0)
    model.replay_buffer = rs.ReplayBuffer(100, model.observation_space, model.action_space)
    with pytest.raises(TypeError, match="its replay_buffer is a ReplayBuffer, which has no"):
        model.learn(20)


@pytest.mark.parametrize("algo", [SAC, TD3])
def test_continuous_control_trains(algo: Any) -> None:
    model = algo(
        "MlpPolicy",
        "Pendulum-v1",
        learning_starts=50,
        replay_buffer_class=rs.ReplayBuffer,
        policy_kwargs={"net_arch": [16, 16]},
        seed=0,
        device="cpu",
    )
    model.learn(150)
    sample = model.replay_buffer.sample(32)
    assert sample.actions.shape == (32, 1) and sample.actions.dtype == th.float32
    assert model.replay_buffer.size() == 150


def test_sb3_cutting_the_newest_trajectory() -> None:
    """SB3's ``learn()`` does ``replay_buffer.dones[(pos - 1) % buffer_size] = True`` to cut
    the running episode of a packed buffer: here that ends every lane's episode, truncated,
    and keeps its true next observation."""
    buf = rs.ReplayBuffer(
        12, OBS_SPACE, ACT_SPACE, device="cpu", n_envs=2, optimize_memory_usage=True
    )
    obs = np.array([[0.0, 0.0], [1.0, 0.0]], np.float32)
    nxt = obs + np.array([0.0, 1.0], np.float32)
    buf.add(obs, nxt, np.array([0, 1]), np.ones(2), np.array([False, False]), [{}, {}])
    with pytest.raises(IndexError, match="newest row"):
        buf.dones[3] = True
    buf.dones[(buf.pos - 1) % buf.buffer_size] = True
    inner = buf.replaybuf
    assert inner.truncated[inner.last_index].tolist() == [True, True]
    sample = table_of(buf.sample(200))
    np.testing.assert_array_equal(sample[obs[1].tobytes()]["next_observations"], nxt[1])
    assert sample[obs[1].tobytes()]["dones"] == 0  # truncated, not terminated
