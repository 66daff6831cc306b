"""Tiny deterministic Gymnasium environments for the collector tests.

:class:`CounterEnv` has episodes of a fixed length. Its observation encodes
who emitted it: ``env_id * 100_000 + episode * 1_000 + t`` (``t`` counts the
steps taken in the episode). The reward of step ``t`` (1-based) is
``t + action / 10``, so a stored reward also checks the stored action.
Episodes alternate between ending by termination (even episodes) and by
truncation (odd ones). Every real step is appended to ``log`` as a dict, so
a test can compare what the buffer holds with what the environment emitted.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np


class CounterEnv(gym.Env[np.ndarray, np.int64]):
    """Episodes of ``episode_len`` steps with self-describing observations."""

    metadata: dict[str, Any] = {"render_modes": []}  # noqa: RUF012 (gymnasium's own layout)

    def __init__(self, episode_len: int = 3, env_id: int = 0) -> None:
        self.episode_len = int(episode_len)
        self.env_id = int(env_id)
        self.observation_space = gym.spaces.Box(0, 10**9, shape=(1,), dtype=np.int64)
        self.action_space = gym.spaces.Discrete(3)
        self.episode = -1
        self.t = 0
        self.log: list[dict[str, Any]] = []
        self.resets = 0

    def _obs(self) -> np.ndarray:
        return np.array([self.env_id * 100_000 + self.episode * 1_000 + self.t], dtype=np.int64)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self.episode += 1
        self.t = 0
        self.resets += 1
        return self._obs(), {"t": self.t, "episode": self.episode}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        obs = self._obs()
        action = int(action)
        self.t += 1
        rew = self.t + action / 10
        ended = self.t >= self.episode_len
        terminated = ended and self.episode % 2 == 0
        truncated = ended and not terminated
        obs_next = self._obs()
        self.log.append(
            {
                "obs": obs,
                "act": action,
                "rew": rew,
                "terminated": terminated,
                "truncated": truncated,
                "obs_next": obs_next,
                "t": self.t,
            }
        )
        return obs_next, rew, terminated, truncated, {"t": self.t, "episode": self.episode}


class CyclingPolicy:
    """Acts ``(obs + k) % 3`` so that actions vary and can be checked; counts its calls."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, obs: Any, info: Any) -> np.ndarray:
        self.calls += 1
        return (np.asarray(obs)[:, 0] + self.calls) % 3


def make_counter_vec(lengths: list[int], autoreset_mode: Any = None) -> gym.vector.SyncVectorEnv:
    """A SyncVectorEnv of CounterEnvs with the given episode lengths."""
    fns = [lambda n=n, i=i: CounterEnv(n, i) for i, n in enumerate(lengths)]
    kwargs = {} if autoreset_mode is None else {"autoreset_mode": autoreset_mode}
    return gym.vector.SyncVectorEnv(fns, **kwargs)


def env_log(venv: Any, j: int) -> list[dict[str, Any]]:
    """The log of sub-environment ``j`` of a SyncVectorEnv of CounterEnvs."""
    env = venv.envs[j]
    assert isinstance(env, CounterEnv)
    return env.log
