"""Adapter for Stable-Baselines3's ``stable_baselines3.common.buffers.ReplayBuffer``.

SB3's buffer is a set of preallocated ``np.zeros`` arrays of shape
``(buffer_size // n_envs, n_envs, ...)``; ``add`` takes arrays with a leading
``n_envs`` axis and ``sample`` returns torch tensors (its only output form).
Filling (untimed) writes real random data straight into those public arrays
and marks the buffer full, which is the state ``buffer_size`` adds leave.
It has no prioritized buffer, no file format of its own and no frame
stacking: for the frame-stack workload it stores pre-stacked observations
with ``optimize_memory_usage=True`` (next obs = the next slot's obs).
n-step returns come from its ``NStepReplayBuffer`` (SB3 >= 2.6), filled the same way.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rbbench.data import Frames, Transitions
from rbbench.harness import Case
from rbbench.libs import ADD_WARMUP, Built, Library, cycle, import_module


class SB3(Library):
    """Stable-Baselines3 ``ReplayBuffer``."""

    name = "sb3"
    distributions = ("stable-baselines3", "gymnasium")

    def __init__(self) -> None:
        self._buffers: Any = None
        self._spaces: Any = None

    def _load(self) -> tuple[Any, Any]:
        if self._buffers is None:
            self._buffers = import_module("stable_baselines3.common.buffers")
            self._spaces = import_module("gymnasium.spaces")
        return self._buffers, self._spaces

    def _make(self, data: Transitions, n_envs: int, cls: str = "ReplayBuffer", **kw: Any) -> Any:
        buffers, spaces = self._load()
        obs_dim = data.obs.shape[1]
        rb = getattr(buffers, cls)(
            len(data),
            spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
            spaces.Discrete(int(data.act.max()) + 1),
            device="cpu",
            n_envs=n_envs,
            **kw,
        )
        rows = rb.buffer_size * n_envs

        def lanes(a: np.ndarray) -> np.ndarray:
            return a[:rows].reshape(rb.buffer_size, n_envs, *a.shape[1:])

        rb.observations[:] = lanes(data.obs)
        rb.next_observations[:] = lanes(data.obs_next)
        rb.actions[:] = lanes(data.act)[..., None]
        rb.rewards[:] = lanes(data.rew)
        rb.dones[:] = lanes(data.done)
        rb.timeouts[:] = lanes(data.truncated)
        rb.full, rb.pos = True, 0
        return rb

    def build_plain(self, data: Transitions) -> Built:
        return Built(self._make(data, 1))

    def build_vector(self, data: Transitions, n_envs: int) -> Built:
        return Built(self._make(data, n_envs))

    def build_nstep(self, data: Transitions, n_step: int, gamma: float) -> Built:
        """``NStepReplayBuffer(n_steps, gamma)`` (SB3 >= 2.6) filled like the plain one.

        It computes the returns at sample time from ``rewards``, cutting the
        window at ``dones`` (terminated or truncated) and bootstrapping where
        ``timeouts`` (truncated) is set, so those arrays hold the data's flags.
        """
        buffers, _ = self._load()
        if not hasattr(buffers, "NStepReplayBuffer"):
            raise self._na("no NStepReplayBuffer before stable-baselines3 2.6")
        return Built(self._make(data, 1, "NStepReplayBuffer", n_steps=n_step, gamma=gamma))

    def build_frames(self, frames: Frames, stack: int) -> Built:
        buffers, spaces = self._load()
        n = len(frames)
        side = frames.frames.shape[1:]
        rb = buffers.ReplayBuffer(
            n,
            spaces.Box(0, 255, (stack, *side), np.uint8),
            spaces.Discrete(int(frames.act.max()) + 1),
            device="cpu",
            n_envs=1,
            optimize_memory_usage=True,
            handle_timeout_termination=False,
        )
        index = frames.stack_index(stack)
        chunk = 5_000
        for start in range(0, n, chunk):
            stop = min(n, start + chunk)
            out = rb.observations[start:stop, 0]
            np.take(frames.frames, index[start:stop], axis=0, out=out, mode="clip")
        rb.actions[:, 0, 0] = frames.act
        rb.rewards[:, 0] = frames.rew
        rb.dones[:, 0] = frames.done
        rb.full, rb.pos = True, 0
        return Built(rb, "pre-stacked obs, optimize_memory_usage=True (no stacking in the buffer)")

    def case_add(self, buf: Built, pool: Transitions) -> Case:
        rb = buf.obj
        rows = cycle(
            [
                (
                    pool.obs[i : i + 1],
                    pool.obs_next[i : i + 1],
                    pool.act[i : i + 1],
                    pool.rew[i : i + 1],
                    pool.done[i : i + 1],
                )
                for i in range(len(pool))
            ]
        )
        add = rb.add

        def op() -> Any:
            o, on, a, r, d = next(rows)
            return add(o, on, a, r, d, [{}])

        return Case(op, note="arrays with a leading n_envs=1 axis", warmup_calls=ADD_WARMUP)

    def case_add_call(self, buf: Built, pool: Transitions) -> Case:
        # SB3's input is its arrays, with nothing to build: the call is the whole add
        return self.case_add(buf, pool)

    def case_vec_add(self, buf: Built, pool: Transitions, n_envs: int) -> Case:
        chunks = cycle(
            [pool.slice(s, s + n_envs) for s in range(0, len(pool) - n_envs + 1, n_envs)]
        )
        add = buf.obj.add
        infos: list[dict[str, Any]] = [{} for _ in range(n_envs)]

        def op() -> Any:
            c = next(chunks)
            return add(c.obs, c.obs_next, c.act, c.rew, c.done, infos)

        return Case(op, items_per_op=n_envs, note=f"n_envs={n_envs}", warmup_calls=ADD_WARMUP)

    def case_vec_add_call(self, buf: Built, pool: Transitions, n_envs: int) -> Case:
        return self.case_vec_add(buf, pool, n_envs)

    def case_sample(self, buf: Built, batch_size: int) -> Case:
        sample = buf.obj.sample
        got = sample(batch_size)
        if got.observations.shape[0] != batch_size:
            raise RuntimeError(f"sample returned obs of shape {tuple(got.observations.shape)}")
        return Case(
            lambda: sample(batch_size),
            items_per_op=batch_size,
            note=buf.note or "returns torch tensors",
        )

    def case_vec_sample(self, buf: Built, batch_size: int) -> Case:
        case = self.case_sample(buf, batch_size)
        case.note = f"n_envs={buf.obj.n_envs}; returns torch tensors"
        return case

    def case_nstep(self, buf: Built, batch_size: int, n_step: int, gamma: float) -> Case:
        sample = buf.obj.sample
        got = sample(batch_size)
        if tuple(got.discounts.shape) != (batch_size, 1):
            raise RuntimeError(f"n-step sample returned discounts {tuple(got.discounts.shape)}")
        return Case(
            lambda: sample(batch_size),
            items_per_op=batch_size,
            note=f"NStepReplayBuffer(n_steps={n_step}).sample; returns torch tensors",
        )

    def case_frames(self, buf: Built, batch_size: int) -> Case:
        return self.case_sample(buf, batch_size)
