"""Loading a Minari dataset into a replay buffer: ``from_minari`` against the idioms users write.

Run with an interpreter that has replaybuf and the ``minari`` extra::

    python benchmarks/minari_load.py [--steps 1000000] [--episode-len 1000]

A synthetic dataset (observations (17,) float32 and actions (6,) float32, as
in the MuJoCo datasets; random episode ends) is written with Minari's own
``create_dataset_from_buffers`` into a temporary ``MINARI_DATASETS_PATH``,
then loaded into a ``ReplayBuffer`` holding every step:

- ``from_minari``: ``replaybuf.from_minari(dataset)``;
- ``per-step add``: the loop a user writes, ``for ep in
  dataset.iterate_episodes()`` and one ``buf.add(Batch(...))`` per step;
- ``concatenate + from_data``: the episodes' arrays concatenated, then
  ``ReplayBuffer.from_data`` (the bulk path a user can build by hand);
- ``Minari iteration only``: ``iterate_episodes`` reading every episode, the
  floor every loader pays.

The per-step loop runs once (it takes tens of seconds); the others keep the
best of ``--rounds``. Each loaded buffer is checked against the first.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "src"))

import replaybuf
from replaybuf import Batch, ReplayBuffer

OBS_DIM, ACT_DIM = 17, 6


def _write_dataset(steps: int, episode_len: int, seed: int) -> Any:
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    rng = np.random.default_rng(seed)
    episodes, left, k = [], steps, 0
    while left:
        n = min(left, int(rng.integers(episode_len // 2, episode_len * 3 // 2 + 1)))
        terminated = np.zeros(n, dtype=bool)
        truncated = np.zeros(n, dtype=bool)
        (terminated if rng.random() < 0.5 else truncated)[-1] = True
        episodes.append(
            EpisodeBuffer(
                id=k,
                observations=rng.standard_normal((n + 1, OBS_DIM), dtype=np.float32),
                actions=rng.uniform(-1, 1, (n, ACT_DIM)).astype(np.float32),
                rewards=rng.standard_normal(n),
                terminations=terminated,
                truncations=truncated,
            )
        )
        left -= n
        k += 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return minari.create_dataset_from_buffers(
            "bench/synthetic-v0",
            episodes,
            observation_space=gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32),
            action_space=gym.spaces.Box(-1, 1, (ACT_DIM,), np.float32),
            algorithm_name="synthetic",
            author="replaybuf benchmarks",
            author_email="bench@example.org",
            code_permalink="benchmarks/minari_load.py",
            description="random transitions",
        )


def per_step_add(dataset: Any) -> ReplayBuffer:
    buf = ReplayBuffer(dataset.total_steps)
    for ep in dataset.iterate_episodes():
        obs = ep.observations
        for t in range(len(ep)):
            buf.add(
                Batch(
                    obs=obs[t],
                    act=ep.actions[t],
                    rew=ep.rewards[t],
                    terminated=ep.terminations[t],
                    truncated=ep.truncations[t],
                    obs_next=obs[t + 1],
                )
            )
    return buf


def concatenate_from_data(dataset: Any) -> ReplayBuffer:
    eps = list(dataset.iterate_episodes())
    return ReplayBuffer.from_data(
        obs=np.concatenate([ep.observations[:-1] for ep in eps]),
        act=np.concatenate([ep.actions for ep in eps]),
        rew=np.concatenate([ep.rewards for ep in eps]),
        terminated=np.concatenate([ep.terminations for ep in eps]),
        truncated=np.concatenate([ep.truncations for ep in eps]),
        obs_next=np.concatenate([ep.observations[1:] for ep in eps]),
    )


def iterate_only(dataset: Any) -> int:
    return sum(len(ep) for ep in dataset.iterate_episodes())


def _best(fn: Callable[[Any], Any], arg: Any, rounds: int) -> tuple[float, Any]:
    best, out = float("inf"), None
    for _ in range(rounds):
        start = time.perf_counter()
        out = fn(arg)
        best = min(best, time.perf_counter() - start)
    return best, out


def _same(a: ReplayBuffer, b: ReplayBuffer) -> None:
    for key in ("obs", "obs_next", "act", "rew", "terminated", "truncated", "done"):
        if not np.array_equal(a[key], b[key]):
            raise AssertionError(f"the loaded buffers differ in '{key}'")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=1_000_000)
    parser.add_argument("--episode-len", type=int, default=1000, help="mean episode length")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--skip-per-step", action="store_true", help="leave the slow loop out")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as home:
        os.environ["MINARI_DATASETS_PATH"] = home
        start = time.perf_counter()
        dataset = _write_dataset(args.steps, args.episode_len, seed=0)
        print(
            f"dataset: {dataset.total_steps:,} steps in {dataset.total_episodes:,} episodes, "
            f"obs ({OBS_DIM},) float32, act ({ACT_DIM},) float32; "
            f"written in {time.perf_counter() - start:.1f} s"
        )
        rows: list[tuple[str, float]] = []
        t_iter, _ = _best(iterate_only, dataset, args.rounds)
        rows.append(("Minari iteration only", t_iter))
        t_bulk, loaded = _best(replaybuf.from_minari, dataset, args.rounds)
        rows.append(("from_minari", t_bulk))
        t_cat, by_hand = _best(concatenate_from_data, dataset, args.rounds)
        _same(loaded, by_hand)
        rows.append(("concatenate + from_data", t_cat))
        if not args.skip_per_step:
            t_add, added = _best(per_step_add, dataset, 1)
            _same(loaded, added)
            rows.append(("per-step add", t_add))
    print("\n| loader | seconds | steps/s | from_minari is ... × faster |\n|---|---|---|---|")
    for name, secs in rows:
        ratio = "" if name == "from_minari" else f"{secs / t_bulk:.1f}×"
        print(f"| {name} | {secs:.2f} | {args.steps / secs:,.0f} | {ratio} |")


if __name__ == "__main__":
    main()
