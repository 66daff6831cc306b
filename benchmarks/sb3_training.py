"""SB3's own replay buffers against replaybuf.sb3's, inside stable-baselines3 DQN training.

Each configuration trains the same DQN (same seed, same hyperparameters) on
CartPole-v1 twice, once with SB3's buffer and once with replaybuf's, and
times every ``add`` and ``sample`` call the algorithm makes (the buffer's
methods wrapped with timers) as well as the whole ``learn()``. The rows
alternate between the two, ``--rounds`` times; each cell is the fastest
round. Ratios are replaybuf / SB3 (below 1: replaybuf is faster).

    python benchmarks/sb3_training.py                 # ~5 minutes on 2 cores
    python benchmarks/sb3_training.py --steps 5000 --rounds 1
"""

from __future__ import annotations

import argparse
import platform
import time
from typing import Any

import numpy as np


class Timed:
    """Wraps a bound method; adds up the seconds and counts the calls."""

    def __init__(self, fn: Any) -> None:
        self.fn = fn
        self.seconds = 0.0
        self.calls = 0

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        out = self.fn(*args, **kwargs)
        self.seconds += time.perf_counter() - start
        self.calls += 1
        return out


def configs() -> list[tuple[str, dict[str, Any], dict[str, Any]]]:
    """(name, SB3's setup, replaybuf's setup): keyword arguments for the DQN class."""
    from stable_baselines3.common.buffers import NStepReplayBuffer, ReplayBuffer

    import replaybuf.sb3 as rs

    packed = {"handle_timeout_termination": False}
    return [
        (
            "1 env",
            {"replay_buffer_class": ReplayBuffer},
            {"replay_buffer_class": rs.ReplayBuffer},
        ),
        (
            "8 envs",
            {"replay_buffer_class": ReplayBuffer, "n_envs": 8},
            {"replay_buffer_class": rs.ReplayBuffer, "n_envs": 8},
        ),
        (
            "n-step 3",
            {"replay_buffer_class": NStepReplayBuffer, "replay_buffer_kwargs": {"n_steps": 3}},
            {"replay_buffer_class": rs.ReplayBuffer, "replay_buffer_kwargs": {"n_steps": 3}},
        ),
        (
            "optimize_memory_usage",
            {
                "replay_buffer_class": ReplayBuffer,
                "optimize_memory_usage": True,
                "replay_buffer_kwargs": packed,
            },
            {
                "replay_buffer_class": rs.ReplayBuffer,
                "optimize_memory_usage": True,
                "replay_buffer_kwargs": packed,
            },
        ),
        (
            "prioritized (PrioritizedDQN)",
            {"replay_buffer_class": ReplayBuffer},
            {"prioritized": True},
        ),
    ]


def train(setup: dict[str, Any], steps: int, seed: int, batch_size: int) -> dict[str, float]:
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.env_util import make_vec_env

    from replaybuf.sb3 import PrioritizedDQN

    torch.set_num_threads(1)
    setup = dict(setup)
    n_envs = setup.pop("n_envs", 1)
    cls = PrioritizedDQN if setup.pop("prioritized", False) else DQN
    env = make_vec_env("CartPole-v1", n_envs=n_envs, seed=seed)
    model = cls(
        "MlpPolicy",
        env,
        learning_starts=1000,
        batch_size=batch_size,
        train_freq=4,
        gradient_steps=max(1, n_envs // 2),
        target_update_interval=500,
        seed=seed,
        device="cpu",
        **setup,
    )
    buf: Any = model.replay_buffer
    add, sample = Timed(buf.add), Timed(buf.sample)
    buf.add, buf.sample = add, sample  # instance attributes shadow the methods
    start = time.perf_counter()
    model.learn(steps)
    total = time.perf_counter() - start
    return {
        "add_us": 1e6 * add.seconds / max(add.calls, 1),
        "sample_us": 1e6 * sample.seconds / max(sample.calls, 1),
        "buffer_s": add.seconds + sample.seconds,
        "total_s": total,
        "adds": add.calls,
        "samples": sample.calls,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000, help="environment steps per run")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    import stable_baselines3
    import torch

    import replaybuf

    print(
        f"stable-baselines3 {stable_baselines3.__version__}, replaybuf {replaybuf.__version__}, "
        f"torch {torch.__version__} (1 thread), numpy {np.__version__}, "
        f"Python {platform.python_version()}, {platform.processor() or platform.machine()}"
    )
    print(
        f"DQN on CartPole-v1, {args.steps} steps, batch {args.batch_size}, train_freq 4, "
        f"best of {args.rounds} round(s)\n"
    )
    header = (
        f"| {'setup':<29} | {'buffer':<9} | {'add µs':>7} | {'sample µs':>9} | "
        f"{'in buffer s':>11} | {'learn() s':>9} | {'buffer share':>12} |"
    )
    print(header)
    print("|" + "|".join("-" * (len(c)) for c in header.split("|")[1:-1]) + "|")
    ratios = []
    for _, _, ours in configs():
        # Loads (or compiles, on a fresh install) replaybuf's numba kernels before timing.
        train(ours, 1100, args.seed, args.batch_size)
    for name, theirs, ours in configs():
        best: dict[str, dict[str, float]] = {}
        for _ in range(args.rounds):
            for lib, setup in (("SB3", theirs), ("replaybuf", ours)):
                got = train(setup, args.steps, args.seed, args.batch_size)
                old = best.get(lib)
                best[lib] = got if old is None else {k: min(v, old[k]) for k, v in got.items()}
        for lib in ("SB3", "replaybuf"):
            r = best[lib]
            print(
                f"| {name if lib == 'SB3' else '':<29} | {lib:<9} | {r['add_us']:>7.1f} | "
                f"{r['sample_us']:>9.1f} | {r['buffer_s']:>11.2f} | {r['total_s']:>9.2f} | "
                f"{100 * r['buffer_s'] / r['total_s']:>11.1f}% |"
            )
        a, b = best["replaybuf"], best["SB3"]
        ratios.append(
            (
                name,
                a["add_us"] / b["add_us"],
                a["sample_us"] / b["sample_us"],
                a["buffer_s"] / b["buffer_s"],
                a["total_s"] / b["total_s"],
            )
        )
    print("\nreplaybuf / SB3 (below 1: replaybuf faster)\n")
    print(f"| {'setup':<29} | add | sample | in buffer | learn() |")
    print(f"|{'-' * 31}|-----|--------|-----------|---------|")
    for name, add, sample, buffer, total in ratios:
        print(f"| {name:<29} | {add:.2f} | {sample:6.2f} | {buffer:9.2f} | {total:7.2f} |")


if __name__ == "__main__":
    main()
