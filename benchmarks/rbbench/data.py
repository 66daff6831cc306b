"""Random transition data shared by all libraries of a workload.

Everything here is real random data: buffers filled from it have every page
written, so a sample reads memory that exists instead of the lazily mapped
zero pages an untouched ``np.zeros`` array gives (which read as if cached).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SEED = 20240601


@dataclass
class Transitions:
    """Columns of ``n`` transitions with vector observations.

    ``done`` is ``terminated | truncated``. Episodes have random lengths.
    """

    obs: np.ndarray
    obs_next: np.ndarray
    act: np.ndarray
    rew: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    done: np.ndarray

    def __len__(self) -> int:
        return len(self.obs)

    def copy(self) -> Transitions:
        """Fresh arrays, so no two libraries share (and warm each other's) memory."""
        return Transitions(
            self.obs.copy(),
            self.obs_next.copy(),
            self.act.copy(),
            self.rew.copy(),
            self.terminated.copy(),
            self.truncated.copy(),
            self.done.copy(),
        )

    def slice(self, start: int, stop: int) -> Transitions:
        """Rows ``start:stop`` as views."""
        s = slice(start, stop)
        return Transitions(
            self.obs[s],
            self.obs_next[s],
            self.act[s],
            self.rew[s],
            self.terminated[s],
            self.truncated[s],
            self.done[s],
        )


def episode_ends(n: int, rng: np.random.Generator, low: int = 20, high: int = 400) -> np.ndarray:
    """A boolean array with ``True`` at the last step of each episode of random length."""
    ends = np.zeros(n, dtype=bool)
    pos = -1
    while True:
        pos += int(rng.integers(low, high))
        if pos >= n:
            break
        ends[pos] = True
    ends[-1] = True
    return ends


def make_transitions(n: int, obs_dim: int = 4, seed: int = SEED, n_actions: int = 4) -> Transitions:
    """``n`` transitions with ``(obs_dim,)`` float32 observations, random everywhere."""
    rng = np.random.default_rng(seed)
    ends = episode_ends(n, rng)
    truncated = ends & (rng.random(n) < 0.2)
    terminated = ends & ~truncated
    return Transitions(
        obs=rng.random((n, obs_dim), dtype=np.float32),
        obs_next=rng.random((n, obs_dim), dtype=np.float32),
        act=rng.integers(0, n_actions, n, dtype=np.int64),
        rew=rng.standard_normal(n, dtype=np.float32),
        terminated=terminated,
        truncated=truncated,
        done=terminated | truncated,
    )


@dataclass
class Frames:
    """``n`` single 84×84 uint8 frames with episode boundaries, for frame stacking."""

    frames: np.ndarray
    act: np.ndarray
    rew: np.ndarray
    done: np.ndarray

    def __len__(self) -> int:
        return len(self.frames)

    def stack_index(self, stack: int) -> np.ndarray:
        """``(n, stack)`` frame indices of each step's stack, oldest first.

        A stack never reaches back into the previous episode: at an episode's
        start the first frame is repeated (the reference's convention).
        """
        n = len(self.frames)
        starts = np.zeros(n, dtype=bool)
        starts[0] = True
        starts[1:] = self.done[:-1]
        start_of = np.maximum.accumulate(np.where(starts, np.arange(n), 0))
        offsets = np.arange(stack - 1, -1, -1)
        idx = np.arange(n)[:, None] - offsets[None, :]
        return np.maximum(idx, start_of[:, None])


def make_frames(n: int, side: int = 84, seed: int = SEED + 1) -> Frames:
    """``n`` random ``side``×``side`` uint8 frames in episodes of random length."""
    rng = np.random.default_rng(seed)
    frames = np.empty((n, side, side), dtype=np.uint8)
    chunk = 10_000
    for start in range(0, n, chunk):
        stop = min(n, start + chunk)
        frames[start:stop] = rng.integers(0, 256, (stop - start, side, side), dtype=np.uint8)
    return Frames(
        frames=frames,
        act=rng.integers(0, 6, n, dtype=np.int64),
        rew=rng.standard_normal(n, dtype=np.float32),
        done=episode_ends(n, rng, low=50, high=1000),
    )


def pool(n: int = 1024, obs_dim: int = 4, seed: int = SEED + 2) -> Transitions:
    """A small pool of rows that add-workloads cycle through (pre-generated, not timed)."""
    return make_transitions(n, obs_dim=obs_dim, seed=seed)
