"""Collector: what it stores must be exactly what the environments emitted."""

from __future__ import annotations

import subprocess
import sys
import warnings
from typing import Any

import numpy as np
import pytest

from replaybuf import PrioritizedVectorReplayBuffer, ReplayBuffer, VectorReplayBuffer
from replaybuf.collector import Collector, CollectStats

gym = pytest.importorskip("gymnasium")  # the "gym" (or "test") extra

from gymnasium.vector import AutoresetMode  # noqa: E402

from _envs import (  # noqa: E402
    CounterEnv,
    CyclingPolicy,
    assert_matches_log,
    env_log,
    episodes_of,
    lane_rows,
    make_counter_vec,
)

MODES = [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP, AutoresetMode.DISABLED]


# -- transitions, one by one -------------------------------------------------------------------


def test_single_env_transitions_match_the_env() -> None:
    env = CounterEnv(episode_len=3)
    buf = ReplayBuffer(100)
    policy = CyclingPolicy()
    stats = Collector(policy, env, buf).collect(n_step=11)
    assert stats.n_collected_steps == 11 == len(buf)
    assert_matches_log(buf[:], env.log)
    rows = buf[:]
    # Episode boundaries: every third transition, alternately terminated and truncated.
    np.testing.assert_array_equal(np.flatnonzero(rows.done), [2, 5, 8])
    np.testing.assert_array_equal(rows.terminated[[2, 5, 8]], [True, False, True])
    # Each episode starts at the reset observation (t = 0) of a new episode.
    np.testing.assert_array_equal(rows.obs[[0, 3, 6, 9], 0], [0, 1000, 2000, 3000])
    assert stats.n_collected_episodes == 3
    np.testing.assert_array_equal(stats.lens, [3, 3, 3])
    np.testing.assert_allclose(stats.returns, [r for r, _ in episodes_of(env.log)])
    assert policy.calls == 11  # a single env resets itself: no wasted steps


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.value)
def test_vector_env_transitions_match_each_env(mode: AutoresetMode) -> None:
    lengths = [2, 3, 5]
    venv = make_counter_vec(lengths, mode)
    buf = VectorReplayBuffer(300, 3)
    policy = CyclingPolicy()
    stats = Collector(policy, venv, buf).collect(n_step=60)
    assert 60 <= stats.n_collected_steps < 63
    assert len(buf) == stats.n_collected_steps
    expected: list[tuple[float, int]] = []
    for j, n in enumerate(lengths):
        log = env_log(venv, j)
        rows = lane_rows(buf, j)
        assert_matches_log(rows, log)
        ends = np.flatnonzero(rows.done)
        np.testing.assert_array_equal(ends, np.arange(n - 1, len(rows), n))
        # Every stored episode starts at a reset observation: the autoreset step is not stored.
        starts = np.concatenate([[0], ends[:-1] + 1])
        assert (rows.obs[starts, 0] % 1000 == 0).all()
        # The last transition of an episode leads to its real last observation (t = n).
        assert (rows.obs_next[ends, 0] % 1000 == n).all()
        expected += episodes_of(log)
    assert sorted(zip(stats.returns.tolist(), stats.lens.tolist(), strict=True)) == sorted(expected)
    if mode == AutoresetMode.NEXT_STEP:
        # The env of length 2 spent a third of its steps on autoresets, none stored.
        assert len(env_log(venv, 0)) < policy.calls
    else:
        assert len(env_log(venv, 0)) == policy.calls


def test_vector_env_with_copy_false() -> None:
    fns = [lambda i=i: CounterEnv(3 + i, i) for i in range(2)]
    venv = gym.vector.SyncVectorEnv(fns, copy=False)
    buf = VectorReplayBuffer(100, 2)
    Collector(CyclingPolicy(), venv, buf).collect(n_step=30)
    for j in range(2):
        assert_matches_log(lane_rows(buf, j), env_log(venv, j))


class DictCounterEnv(CounterEnv):
    """CounterEnv with a dict observation {"a": counter, "b": 2 * counter}."""

    def __init__(self, episode_len: int, env_id: int = 0) -> None:
        super().__init__(episode_len, env_id)
        box = gym.spaces.Box(0, 10**9, shape=(1,), dtype=np.int64)
        self.observation_space = gym.spaces.Dict({"a": box, "b": box})

    def reset(self, **kw: Any) -> Any:
        obs, info = super().reset(**kw)
        return {"a": obs, "b": 2 * obs}, info

    def step(self, action: Any) -> Any:
        obs, *rest = super().step(action)
        return {"a": obs, "b": 2 * obs}, *rest


class DictPolicy:
    def __call__(self, obs: Any, info: Any) -> np.ndarray:
        return obs["a"][:, 0] % 3


@pytest.mark.parametrize("mode", [AutoresetMode.NEXT_STEP, AutoresetMode.SAME_STEP])
def test_dict_observations(mode: AutoresetMode) -> None:
    venv = gym.vector.SyncVectorEnv(
        [lambda: DictCounterEnv(2, 0), lambda: DictCounterEnv(3, 1)], autoreset_mode=mode
    )
    buf = VectorReplayBuffer(100, 2)
    Collector(DictPolicy(), venv, buf).collect(n_step=20)
    for j in range(2):
        rows, log = lane_rows(buf, j), env_log(venv, j)
        np.testing.assert_array_equal(rows.obs.a, np.stack([e["obs"] for e in log]))
        np.testing.assert_array_equal(rows.obs.b, 2 * np.stack([e["obs"] for e in log]))
        np.testing.assert_array_equal(rows.obs_next.a, np.stack([e["obs_next"] for e in log]))
        np.testing.assert_array_equal(rows.act, [e["act"] for e in log])


def test_async_vector_env() -> None:
    venv = gym.vector.AsyncVectorEnv([lambda: CounterEnv(2, 0), lambda: CounterEnv(4, 1)])
    try:
        buf = VectorReplayBuffer(100, 2)
        stats = Collector(CyclingPolicy(), venv, buf).collect(n_step=20)
    finally:
        venv.close()
    assert len(buf) == stats.n_collected_steps >= 20
    for j, n in enumerate([2, 4]):
        rows = lane_rows(buf, j)
        t, t_next = rows.obs[:, 0] % 1000, rows.obs_next[:, 0] % 1000
        np.testing.assert_array_equal(t_next, t + 1)  # no autoreset step stored
        np.testing.assert_array_equal(rows.done, t_next == n)
        np.testing.assert_allclose(rows.rew, t_next + rows.act / 10)


# -- episode statistics --------------------------------------------------------------------------


def test_episode_statistics_across_collect_calls() -> None:
    env = CounterEnv(episode_len=5)
    collector = Collector(CyclingPolicy(), env, ReplayBuffer(100))
    first = collector.collect(n_step=3)
    assert (first.n_collected_steps, first.n_collected_episodes) == (3, 0)
    assert np.isnan(first.returns_mean) and first.returns.size == 0
    second = collector.collect(n_step=3)
    assert second.n_collected_episodes == 1
    ret, _ = episodes_of(env.log)[0]
    np.testing.assert_array_equal(second.lens, [5])  # counted whole, not 2
    np.testing.assert_allclose(second.returns, [ret])
    third = collector.collect(n_step=7)  # ends the second episode: steps 6..10
    np.testing.assert_array_equal(third.lens, [5])
    np.testing.assert_allclose(third.returns, [episodes_of(env.log)[1][0]])
    assert collector.collect_step == 13 and collector.collect_episode == 2


def test_vector_statistics_across_collect_calls() -> None:
    venv = make_counter_vec([3, 7])
    collector = Collector(CyclingPolicy(), venv, VectorReplayBuffer(200, 2))
    got: list[tuple[float, int]] = []
    for _ in range(9):
        stats = collector.collect(n_step=4)
        got += list(zip(stats.returns.tolist(), stats.lens.tolist(), strict=True))
        assert stats.n_collected_episodes == len(stats.returns) == len(stats.lens)
    expected = episodes_of(env_log(venv, 0)) + episodes_of(env_log(venv, 1))
    assert sorted(got) == sorted(expected)
    assert {n for _, n in got} == {3, 7}


def test_stats_object() -> None:
    stats = Collector(None, CounterEnv(4), ReplayBuffer(50)).collect(n_episode=2)
    assert isinstance(stats, CollectStats)
    with pytest.raises(AttributeError):
        stats.n_collected_steps = 0  # type: ignore[misc]
    assert stats.n_collected_steps == 8
    assert stats.lens_mean == 4.0 and stats.lens_std == 0.0
    assert stats.returns_mean == pytest.approx(stats.returns.mean())
    assert stats.collect_time > 0 and stats.steps_per_s == pytest.approx(8 / stats.collect_time)


# -- n_episode ---------------------------------------------------------------------------------


def test_n_episode_is_exact_and_not_biased_to_short_episodes() -> None:
    venv = make_counter_vec([2, 10])
    buf = VectorReplayBuffer(200, 2)
    collector = Collector(CyclingPolicy(), venv, buf)
    stats = collector.collect(n_episode=4)
    assert stats.n_collected_episodes == 4
    assert sorted(stats.lens.tolist()) == [2, 2, 10, 10]  # not four episodes of length 2
    assert stats.n_collected_steps == len(buf) == 24
    for j in range(2):
        rows = lane_rows(buf, j)
        assert rows.done.sum() == 2 and rows.done[-1]  # whole episodes only
    # The next collection starts fresh episodes (the environments were reset).
    collector.collect(n_step=4)
    for j in range(2):
        rows = lane_rows(buf, j)
        assert rows.obs[-2, 0] % 1000 == 0


@pytest.mark.parametrize(
    ("n_episode", "lengths", "expected"),
    [(3, [2, 10], [2, 2, 10]), (2, [2, 3, 4], [2, 3]), (7, [2, 3, 5], [2, 2, 2, 3, 3, 5, 5])],
)
def test_n_episode_quotas(n_episode: int, lengths: list[int], expected: list[int]) -> None:
    buf = VectorReplayBuffer(300, len(lengths))
    stats = Collector(None, make_counter_vec(lengths), buf).collect(n_episode=n_episode)
    assert sorted(stats.lens.tolist()) == expected
    assert len(buf) == sum(expected)


@pytest.mark.parametrize("mode", MODES, ids=lambda m: m.value)
def test_n_episode_every_mode_and_repeated(mode: AutoresetMode) -> None:
    venv = make_counter_vec([2, 3, 6], mode)
    collector = Collector(CyclingPolicy(), venv, VectorReplayBuffer(600, 3))
    for _ in range(3):
        stats = collector.collect(n_episode=6)
        assert sorted(stats.lens.tolist()) == [2, 2, 3, 3, 6, 6]


def test_n_episode_finishes_episodes_under_way() -> None:
    venv = make_counter_vec([4, 4])
    buf = VectorReplayBuffer(100, 2)
    collector = Collector(CyclingPolicy(), venv, buf)
    collector.collect(n_step=2)  # both lanes now hold half an episode
    stats = collector.collect(n_episode=1)
    # Documented exception: both lanes finish their episode rather than leaving one cut off.
    np.testing.assert_array_equal(stats.lens, [4, 4])
    assert buf.unfinished_index().size == 0


def test_n_episode_single_env() -> None:
    env = CounterEnv(3)
    buf = ReplayBuffer(100)
    stats = Collector(CyclingPolicy(), env, buf).collect(n_episode=3)
    assert stats.n_collected_episodes == 3 and len(buf) == 9
    assert_matches_log(buf[:], env.log)


def test_cartpole_vector_env() -> None:
    envs = gym.make_vec("CartPole-v1", num_envs=4, vectorization_mode="sync")
    buf = PrioritizedVectorReplayBuffer(4000, 4, alpha=0.6, beta=0.4)
    collector = Collector(None, envs, buf)
    collector.reset_env(seed=1)
    stats = collector.collect(n_step=1000)
    assert 1000 <= stats.n_collected_steps < 1004 == 1000 + 4
    assert len(buf) == stats.n_collected_steps
    np.testing.assert_array_equal(stats.returns, stats.lens)  # reward 1 per step
    lens = []
    for j in range(4):
        rows = lane_rows(buf, j)
        ends = np.flatnonzero(rows.done)
        inner = np.setdiff1d(np.arange(len(rows) - 1), ends)
        # Within an episode, the next transition starts where this one led.
        np.testing.assert_array_equal(rows.obs[inner + 1], rows.obs_next[inner])
        # After an episode end comes a reset state (CartPole draws it from ±0.05).
        assert np.abs(rows.obs[ends[ends < len(rows) - 1] + 1]).max() <= 0.05
        # Terminations are real: the pole fell or the cart left the track.
        x, theta = rows.obs_next[rows.terminated, 0], rows.obs_next[rows.terminated, 2]
        assert ((np.abs(x) > 2.4) | (np.abs(theta) > 12 * 2 * np.pi / 360)).all()
        lens += np.diff(np.concatenate([[-1], ends])).tolist()
    assert sorted(lens) == sorted(stats.lens.tolist())
    stats = collector.collect(n_episode=8)
    assert stats.n_collected_episodes == 8
    np.testing.assert_array_equal(stats.returns, stats.lens)


# -- construction and arguments ------------------------------------------------------------------


def test_fewer_lanes_than_envs_is_an_error() -> None:
    with pytest.raises(ValueError, match="lane"):
        Collector(None, make_counter_vec([2, 2, 2]), VectorReplayBuffer(30, 2))
    with pytest.raises(ValueError, match="lane"):
        Collector(None, make_counter_vec([2, 2]), ReplayBuffer(30))
    Collector(None, make_counter_vec([2, 2]), VectorReplayBuffer(30, 3))  # more is fine


def test_default_buffer() -> None:
    collector = Collector(None, make_counter_vec([2, 3, 4]))
    assert isinstance(collector.buffer, VectorReplayBuffer)
    assert collector.buffer.buffer_num == 3 and collector.buffer.maxsize >= 10_000
    single = Collector(None, CounterEnv(3))
    assert single.buffer.buffer_num == 1


def test_not_an_env() -> None:
    with pytest.raises(TypeError, match="gymnasium"):
        Collector(None, object(), ReplayBuffer(10))  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"n_step": 5, "n_episode": 1}, {"n_step": 0}, {"n_episode": -1}, {"n_step": 2.5}],
)
def test_collect_arguments(kwargs: dict[str, Any]) -> None:
    collector = Collector(None, CounterEnv(3), ReplayBuffer(10))
    with pytest.raises(ValueError):
        collector.collect(**kwargs)


def test_random_ignores_the_policy() -> None:
    policy = CyclingPolicy()
    venv = make_counter_vec([3, 3], AutoresetMode.SAME_STEP)  # no autoreset steps
    collector = Collector(policy, venv, VectorReplayBuffer(50, 2))
    collector.collect(n_step=10, random=True)
    assert policy.calls == 0
    collector.collect(n_step=10)
    assert policy.calls == 5


class NoisyPolicy:
    def __call__(self, obs: Any, info: Any) -> np.ndarray:
        return np.zeros(len(obs), dtype=np.int64)

    def exploration_noise(self, act: np.ndarray, obs: Any) -> np.ndarray:
        return act + 2


def test_exploration_noise() -> None:
    buf = VectorReplayBuffer(50, 2)
    Collector(NoisyPolicy(), make_counter_vec([3, 3]), buf, exploration_noise=True).collect(
        n_step=6
    )
    assert (buf.act[buf.sample_indices(0)] == 2).all()
    quiet = VectorReplayBuffer(50, 2)
    Collector(NoisyPolicy(), make_counter_vec([3, 3]), quiet).collect(n_step=6)
    assert (quiet.act[quiet.sample_indices(0)] == 0).all()
    with pytest.raises(TypeError, match="exploration_noise"):
        Collector(CyclingPolicy(), CounterEnv(3), exploration_noise=True)


def test_policy_gets_the_observations_and_info() -> None:
    seen: list[tuple[Any, Any]] = []

    def policy(obs: np.ndarray, info: Any) -> np.ndarray:
        seen.append((obs.copy(), info))
        return np.zeros(len(obs), dtype=np.int64)

    Collector(policy, make_counter_vec([5, 5]), VectorReplayBuffer(50, 2)).collect(n_step=4)
    np.testing.assert_array_equal(seen[0][0][:, 0], [0, 100_000])
    np.testing.assert_array_equal(seen[1][0][:, 0], [1, 100_001])
    np.testing.assert_array_equal(seen[1][1]["t"], [1, 1])


def test_policy_with_wrong_number_of_actions() -> None:
    collector = Collector(lambda obs, info: np.zeros(1), make_counter_vec([3, 3]))
    with pytest.raises(ValueError, match="shape"):
        collector.collect(n_step=2)


def test_store_info_false() -> None:
    buf = VectorReplayBuffer(50, 2)
    Collector(None, make_counter_vec([3, 3]), buf, store_info=False).collect(n_step=6)
    assert len(buf.info.keys()) == 0


def test_reset_and_reset_env() -> None:
    env = CounterEnv(5)
    buf = ReplayBuffer(50)
    collector = Collector(CyclingPolicy(), env, buf)
    collector.collect(n_step=2)
    collector.reset_env()  # cuts the episode: the buffer ends it there, truncated
    assert buf.truncated[1] and buf.done[1] and not buf.truncated[0]
    stats = collector.collect(n_step=5)  # a fresh episode: counted from its reset
    np.testing.assert_array_equal(stats.lens, [5])
    assert buf.next(1) == 1  # the two episodes are not joined
    collector.reset(seed=3)
    assert len(buf) == 0 and collector.collect_step == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        collector.collect(n_step=5, reset_before_collect=True)  # nothing under way: no warning
    assert buf[:].obs[0, 0] % 1000 == 0


def test_reset_mid_episode_empties_the_buffer_quietly() -> None:
    collector = Collector(CyclingPolicy(), CounterEnv(5), ReplayBuffer(50))
    collector.collect(n_step=2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        collector.reset()
    assert len(collector.buffer) == 0
    np.testing.assert_array_equal(collector.collect(n_step=5).lens, [5])


def test_interrupted_n_episode_collection_resets_next_time() -> None:
    class Failing(CyclingPolicy):
        def __call__(self, obs: Any, info: Any) -> np.ndarray:
            if self.calls == 4:
                raise RuntimeError("policy failed")
            return super().__call__(obs, info)

    venv = make_counter_vec([2, 10], AutoresetMode.SAME_STEP)
    buf = VectorReplayBuffer(100, 2)
    collector = Collector(Failing(), venv, buf)
    with pytest.raises(RuntimeError, match="policy failed"):
        collector.collect(n_episode=2)
    # Lane 0 finished its quota, then stepped unstored; lane 1 holds 4 steps of an episode.
    assert len(lane_rows(buf, 0)) == 2 and len(lane_rows(buf, 1)) == 4
    collector.policy = CyclingPolicy()
    stats = collector.collect(n_step=2)  # resets first: only lane 1 is cut off
    assert stats.cut_lanes == (1,)
    assert lane_rows(buf, 1).truncated[3]  # ended there, not joined to the next episode
    assert lane_rows(buf, 0).obs[-1, 0] % 1000 == 0


def test_progress_bar(capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("tqdm")
    collector = Collector(None, make_counter_vec([3, 3]), VectorReplayBuffer(100, 2))
    assert collector.collect(n_step=20, progress=True).n_collected_steps >= 20
    assert collector.collect(n_episode=4, progress=True).n_collected_episodes == 4


def test_importing_replaybuf_does_not_import_gymnasium() -> None:
    code = (
        "import sys, replaybuf, replaybuf.collector, replaybuf.cli\n"
        "assert 'gymnasium' not in sys.modules, 'gymnasium was imported'\n"
        "assert 'tqdm' not in sys.modules and 'matplotlib' not in sys.modules\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
