"""Adapter for cpprb (C++/Cython replay buffers with dict-of-arrays I/O).

cpprb stores ``done`` (no terminated/truncated split) and keeps ``next_obs``
as its own column unless ``next_of`` shares it with ``obs``. For frame
stacking it takes the *stacked* observation (stack on the last axis) and, with
``stack_compress="obs"`` and ``next_of="obs"``, stores the overlapping frames
only once (its documented memory compression). It has no per-environment
lanes, no Batch type and no HDF5: ``save_transitions``/``load_transitions``
(a NumPy ``.npz``) is its nearest equivalent.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from rbbench.data import Frames, Transitions
from rbbench.harness import Case, NotAvailable, Op
from rbbench.libs import ADD_WARMUP, Built, Library, cycle, import_module

CHUNK = 100_000


def _env_dict(obs_dim: int) -> dict[str, dict[str, Any]]:
    return {
        "obs": {"shape": (obs_dim,), "dtype": np.float32},
        "next_obs": {"shape": (obs_dim,), "dtype": np.float32},
        "act": {"dtype": np.int64},
        "rew": {"dtype": np.float32},
        "done": {"dtype": np.float32},
    }


def _fill(rb: Any, data: Transitions) -> None:
    """Add ``data`` in chunks of many rows (cpprb's bulk path)."""
    for start in range(0, len(data), CHUNK):
        c = data.slice(start, min(len(data), start + CHUNK))
        rb.add(obs=c.obs, next_obs=c.obs_next, act=c.act, rew=c.rew, done=c.done)


def _stack_last(frames: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """``frames[idx]`` with the stack moved to the last axis: shape (T, H, W, stack)."""
    out = np.empty((len(idx), *frames.shape[1:], idx.shape[1]), dtype=frames.dtype)
    for k in range(idx.shape[1]):
        out[..., k] = frames[idx[:, k]]
    return out


class Cpprb(Library):
    """cpprb ``ReplayBuffer`` / ``PrioritizedReplayBuffer``."""

    name = "cpprb"
    distributions = ("cpprb",)
    save_suffix = ".npz"

    def __init__(self) -> None:
        self._mod: Any = None

    @property
    def mod(self) -> Any:
        if self._mod is None:
            self._mod = import_module("cpprb")
        return self._mod

    def build_plain(self, data: Transitions) -> Built:
        rb = self.mod.ReplayBuffer(len(data), _env_dict(data.obs.shape[1]))
        _fill(rb, data)
        if rb.get_stored_size() != len(data):
            raise RuntimeError(f"cpprb holds {rb.get_stored_size()} of {len(data)}")
        return Built(rb)

    def build_vector(self, data: Transitions, n_envs: int) -> Built:
        # the same buffer; vector add is one add() call with n_envs rows
        return self.build_plain(data)

    def build_prio(self, data: Transitions, alpha: float, beta: float) -> Built:
        n = len(data)
        rb = self.mod.PrioritizedReplayBuffer(n, _env_dict(data.obs.shape[1]), alpha=alpha)
        _fill(rb, data)
        rng = np.random.default_rng(7)
        rb.update_priorities(np.arange(n), np.abs(rng.standard_normal(n)) + 1e-3)
        return Built((rb, beta))

    def build_nstep(self, data: Transitions, n_step: int, gamma: float) -> Built:
        """``ReplayBuffer(n, env_dict, Nstep=...)``: the returns are computed as rows are added.

        cpprb knows one ``done`` flag, so a truncation ends the window like a
        termination (no bootstrap); its next n-1 rows are flushed by
        ``on_episode_end()``.
        """
        n = len(data)
        nstep = {"size": n_step, "gamma": gamma, "rew": "rew", "next": "next_obs"}
        rb = self.mod.ReplayBuffer(n, _env_dict(data.obs.shape[1]), Nstep=nstep)
        _fill(rb, data)
        rb.on_episode_end()
        if rb.get_stored_size() != n:
            raise RuntimeError(f"cpprb holds {rb.get_stored_size()} of {n}")
        return Built(rb, f"Nstep={{'size': {n_step}}}: returns computed at add time")

    def build_frames(self, frames: Frames, stack: int) -> Built:
        """One ``add`` per episode of stacked (84, 84, stack) obs, then ``on_episode_end()``."""
        n = len(frames)
        side = frames.frames.shape[1:]
        rb = self.mod.ReplayBuffer(
            n,
            {
                "obs": {"shape": (*side, stack), "dtype": np.uint8},
                "act": {"dtype": np.int64},
                "rew": {"dtype": np.float32},
                "done": {"dtype": np.float32},
            },
            next_of="obs",
            stack_compress="obs",
        )
        index = frames.stack_index(stack)
        ends = np.flatnonzero(frames.done)
        start = 0
        for end in ends:
            idx = index[start : end + 1]
            # next obs of step t is the stack of t+1; the last step's is its own (reference rule)
            next_idx = np.concatenate([idx[1:], idx[-1:]])
            obs = _stack_last(frames.frames, idx)
            next_obs = _stack_last(frames.frames, next_idx)
            s = slice(start, end + 1)
            rb.add(
                obs=obs,
                next_obs=next_obs,
                act=frames.act[s],
                rew=frames.rew[s],
                done=frames.done[s].astype(np.float32),
            )
            rb.on_episode_end()
            start = end + 1
        if rb.get_stored_size() != n:
            raise RuntimeError(f"cpprb holds {rb.get_stored_size()} of {n}")
        return Built(rb, "stack_compress='obs', next_of='obs'; stacked obs on the last axis")

    def case_add(self, buf: Built, pool: Transitions) -> Case:
        rb = buf.obj
        rows = cycle(
            list(
                zip(
                    list(pool.obs),
                    list(pool.obs_next),
                    pool.act.tolist(),
                    pool.rew.tolist(),
                    pool.done.tolist(),
                    strict=True,
                )
            )
        )
        add = rb.add

        def op() -> Any:
            o, on, a, r, d = next(rows)
            return add(obs=o, act=a, rew=r, next_obs=on, done=d)

        return Case(op, warmup_calls=ADD_WARMUP)

    def case_add_call(self, buf: Built, pool: Transitions) -> Case:
        # cpprb's natural input is keywords: the same call as case_add, the dict of
        # keywords built beforehand
        kws = cycle(
            [
                {"obs": o, "act": a, "rew": r, "next_obs": on, "done": d}
                for o, on, a, r, d in zip(
                    list(pool.obs),
                    list(pool.obs_next),
                    pool.act.tolist(),
                    pool.rew.tolist(),
                    pool.done.tolist(),
                    strict=True,
                )
            ]
        )
        add = buf.obj.add
        return Case(lambda: add(**next(kws)), note="add(**keywords)", warmup_calls=ADD_WARMUP)

    def case_vec_add_call(self, buf: Built, pool: Transitions, n_envs: int) -> Case:
        kws = cycle(
            [
                {"obs": c.obs, "act": c.act, "rew": c.rew, "next_obs": c.obs_next, "done": c.done}
                for c in (
                    pool.slice(s, s + n_envs) for s in range(0, len(pool) - n_envs + 1, n_envs)
                )
            ]
        )
        add = buf.obj.add
        return Case(
            lambda: add(**next(kws)),
            items_per_op=n_envs,
            note="one add(**keywords) of n_envs rows (no lanes)",
            warmup_calls=ADD_WARMUP,
        )

    def case_vec_add(self, buf: Built, pool: Transitions, n_envs: int) -> Case:
        chunks = cycle(
            [pool.slice(s, s + n_envs) for s in range(0, len(pool) - n_envs + 1, n_envs)]
        )
        add = buf.obj.add

        def op() -> Any:
            c = next(chunks)
            return add(obs=c.obs, act=c.act, rew=c.rew, next_obs=c.obs_next, done=c.done)

        return Case(
            op,
            items_per_op=n_envs,
            note="one add() of n_envs rows (no lanes)",
            warmup_calls=ADD_WARMUP,
        )

    def case_sample(self, buf: Built, batch_size: int) -> Case:
        sample = buf.obj.sample
        got = sample(batch_size)
        if got["obs"].shape[0] != batch_size:
            raise RuntimeError(f"sample returned obs of shape {got['obs'].shape}")
        return Case(lambda: sample(batch_size), items_per_op=batch_size)

    def case_nstep(self, buf: Built, batch_size: int, n_step: int, gamma: float) -> Case:
        case = self.case_sample(buf, batch_size)
        case.note = buf.note + "; sample is a plain gather; truncations count as terminations"
        return case

    def case_vec_sample(self, buf: Built, batch_size: int) -> Case:
        raise NotAvailable("no per-environment lanes (a vector sample is a uniform sample)")

    def case_prio(self, buf: Built, batch_size: int, weights: list[np.ndarray]) -> Case:
        rb, beta = buf.obj
        ws = cycle(weights)
        sample = rb.sample
        update = rb.update_priorities

        def op() -> None:
            s = sample(batch_size, beta=beta)
            update(s["indexes"], next(ws))

        got = sample(batch_size, beta=beta)
        if got["weights"].shape[0] != batch_size:
            raise RuntimeError(f"prioritized sample returned weights {got['weights'].shape}")
        return Case(op, items_per_op=batch_size, note="sample(beta) + update_priorities")

    def case_frames(self, buf: Built, batch_size: int) -> Case:
        sample = buf.obj.sample
        got = sample(batch_size)
        if got["obs"].shape[0] != batch_size or got["next_obs"].shape != got["obs"].shape:
            raise RuntimeError(f"stacked sample has obs {got['obs'].shape}")
        return Case(lambda: sample(batch_size), items_per_op=batch_size, note=buf.note)

    def save_op(self, buf: Built, path: str) -> Op:
        rb = buf.obj
        return lambda: rb.save_transitions(path)

    def load_op(self, path: str, capacity: int) -> Op:
        cls = self.mod.ReplayBuffer

        def op() -> Any:
            rb = cls(capacity, _env_dict(4))
            rb.load_transitions(path)
            if rb.get_stored_size() != capacity:
                raise RuntimeError(f"loaded {rb.get_stored_size()} transitions of {capacity}")
            return rb

        return op
