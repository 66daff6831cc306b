"""Tiny deterministic Gymnasium environments for the collector tests.

:class:`CounterEnv` has episodes of a fixed length. Its observation encodes
who emitted it: ``env_id * 100_000 + episode * 1_000 + t`` (``t`` counts the
steps taken in the episode). The reward of step ``t`` (1-based) is
``t + action / 10``, so a stored reward also checks the stored action.
Episodes alternate between ending by termination (even episodes) and by
truncation (odd ones). Every real step is appended to ``log`` as a dict, so
a test can compare what the buffer holds with what the environment emitted.

:class:`FaultyCounterEnv` misbehaves at chosen steps (raises, or returns a
malformed observation or reward) and can add info entries at chosen steps;
:class:`CorruptObs` corrupts a vector environment's batched observation at a
chosen step, to test what a collector does when the buffer refuses a step.
"""

from __future__ import annotations

from collections.abc import Mapping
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


# -- faults ------------------------------------------------------------------------------------

FAULTS = ("raise", "raise_after", "obs_shape", "obs_dtype", "rew")


class FaultyCounterEnv(CounterEnv):
    """A CounterEnv that misbehaves at chosen ``step`` calls.

    ``faults`` maps the number of a ``step`` call (1-based, over the env's
    life) to one of :data:`FAULTS`:

    - ``"raise"``: the step raises RuntimeError before anything happens (not logged);
    - ``"raise_after"``: the env moves on (the step is logged), then raises;
    - ``"obs_shape"``: the step returns an observation of shape (2,);
    - ``"obs_dtype"``: it returns the observation as a float with a fraction;
    - ``"rew"``: it returns the reward as a string.

    A malformed step is a real one: the env moves on, and the log entry has
    ``"fault"`` set (None for good steps). ``reset_faults`` holds the numbers
    of the ``reset`` calls that raise. ``extra_info`` maps a step number to
    entries added to that step's info (``0``: to every reset's info).
    """

    def __init__(
        self,
        episode_len: int = 3,
        env_id: int = 0,
        faults: Mapping[int, str] | None = None,
        reset_faults: frozenset[int] = frozenset(),
        extra_info: Mapping[int, dict[str, Any]] | None = None,
    ) -> None:
        super().__init__(episode_len, env_id)
        self.faults = dict(faults or {})
        assert set(self.faults.values()) <= set(FAULTS)
        self.reset_faults = reset_faults
        self.extra_info = dict(extra_info or {})
        self.steps = 0

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if self.resets + 1 in self.reset_faults:
            self.resets += 1
            raise RuntimeError(f"env {self.env_id}: reset {self.resets} failed")
        obs, info = super().reset(seed=seed, options=options)
        return obs, {**info, **self.extra_info.get(0, {})}

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        self.steps += 1
        fault = self.faults.get(self.steps)
        if fault == "raise":
            raise RuntimeError(f"env {self.env_id}: step {self.steps} failed")
        obs, rew, term, trunc, info = super().step(action)
        self.log[-1]["fault"] = fault
        info.update(self.extra_info.get(self.steps, {}))
        if fault == "raise_after":
            raise RuntimeError(f"env {self.env_id}: step {self.steps} failed after moving on")
        out_obs: Any = obs
        out_rew: Any = rew
        if fault == "obs_shape":
            out_obs = np.concatenate([obs, obs])
        elif fault == "obs_dtype":
            out_obs = obs + 0.5
        elif fault == "rew":
            out_rew = "bad"
        return out_obs, out_rew, term, trunc, info


class CorruptObs(gym.vector.VectorWrapper):
    """Corrupts the batched observation of the ``at``-th ``step`` (1-based).

    ``kind`` is ``"shape"`` (a second column) or ``"dtype"`` (floats with a fraction).
    """

    def __init__(self, env: gym.vector.VectorEnv, at: int, kind: str) -> None:
        super().__init__(env)
        self.at, self.kind, self.steps = at, kind, 0

    def step(self, actions: Any) -> Any:
        obs, rew, term, trunc, info = self.env.step(actions)
        self.steps += 1
        if self.steps == self.at:
            obs = np.concatenate([obs, obs], axis=1) if self.kind == "shape" else obs + 0.5
        return obs, rew, term, trunc, info


def make_faulty_vec(
    lengths: list[int], autoreset_mode: Any = None, **per_env: dict[int, Any]
) -> gym.vector.SyncVectorEnv:
    """A SyncVectorEnv of FaultyCounterEnvs; ``per_env[name][i]`` is env ``i``'s argument."""

    def make(i: int, n: int) -> FaultyCounterEnv:
        return FaultyCounterEnv(n, i, **{k: v[i] for k, v in per_env.items() if i in v})

    fns = [lambda n=n, i=i: make(i, n) for i, n in enumerate(lengths)]
    kwargs = {} if autoreset_mode is None else {"autoreset_mode": autoreset_mode}
    return gym.vector.SyncVectorEnv(fns, **kwargs)


# -- comparing the buffer with the logs -----------------------------------------------------------


def lane_rows(buf: Any, lane: int) -> Any:
    """Every stored transition of one lane, oldest first."""
    view = buf.buffers[lane] if buf.buffer_num > 1 else buf
    return view[:]


def assert_matches_log(rows: Any, log: list[dict[str, Any]], info: bool = True) -> None:
    """The stored transitions are the emitted ones, one by one (``info``: their ``t`` too)."""
    assert len(rows) == len(log)
    if not log:
        return
    np.testing.assert_array_equal(rows.obs, np.stack([e["obs"] for e in log]))
    np.testing.assert_array_equal(rows.obs_next, np.stack([e["obs_next"] for e in log]))
    np.testing.assert_array_equal(rows.act, [e["act"] for e in log])
    np.testing.assert_allclose(rows.rew, [e["rew"] for e in log])
    np.testing.assert_array_equal(rows.terminated, [e["terminated"] for e in log])
    np.testing.assert_array_equal(rows.truncated, [e["truncated"] for e in log])
    np.testing.assert_array_equal(rows.done, rows.terminated | rows.truncated)
    if info:
        # The info stored with a transition is that step's info (not the reset's).
        np.testing.assert_array_equal(rows.info.t, [e["t"] for e in log])
        assert rows.info._t.all()


def episodes_of(log: list[dict[str, Any]]) -> list[tuple[float, int]]:
    """(return, length) of each finished episode in an env's log."""
    out, ret, n = [], 0.0, 0
    for e in log:
        ret += e["rew"]
        n += 1
        if e["terminated"] or e["truncated"]:
            out.append((ret, n))
            ret, n = 0.0, 0
    return out
