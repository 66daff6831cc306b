"""SB3's own replay buffers against replaybuf.sb3's, inside stable-baselines3 training.

Each configuration trains the same model (same seed, same hyperparameters)
twice, once with SB3's buffer and once with replaybuf's, and times every
``add`` and ``sample`` call the algorithm makes (the buffer's methods wrapped
with timers) as well as the whole ``learn()``: DQN on CartPole-v1 (1 env, 8
envs, 3-step returns, ``optimize_memory_usage``, prioritized) and SAC on
Pendulum-v1 (``--sac-steps``; one gradient step per env step). The rows
alternate between the two, ``--rounds`` times; each cell is the fastest
round. Ratios are replaybuf / SB3 (below 1: replaybuf is faster). Before the
rounds, one short run of each replaybuf configuration loads (or, on a fresh
install, compiles) its numba kernels; the first-add figure (the first
``add`` call of each timed run, which loads the compiled commit from numba's
cache in a process that has not used it yet) is printed for each.

    python benchmarks/sb3_training.py                 # ~10 minutes on 2 cores
    python benchmarks/sb3_training.py --steps 5000 --rounds 1 --configs "1 env,SAC"
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

BENCH_DIR = Path(__file__).resolve().parent
if str(BENCH_DIR) not in sys.path:
    sys.path.insert(0, str(BENCH_DIR))

from run import _loadavg  # noqa: E402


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
    """(name, SB3's setup, replaybuf's setup): keyword arguments for the algorithm class
    (``algo`` picks SAC instead of DQN)."""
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
        (
            "SAC",
            {"algo": "SAC", "replay_buffer_class": ReplayBuffer},
            {"algo": "SAC", "replay_buffer_class": rs.ReplayBuffer},
        ),
    ]


# Run in a fresh interpreter: the first 200 adds of a replaybuf.sb3.ReplayBuffer, each
# timed. The layout's commit is compiled after its 64th add (add 65 pays it), or loaded
# from numba's disk cache when an earlier process compiled it; add 1 pays numba's own
# start in the process (its first dispatch loads numba's typing and lowering registries).
FRESH = """
import json, time
import numpy as np
from gymnasium import spaces
from replaybuf.sb3 import ReplayBuffer
buf = ReplayBuffer(10_000, spaces.Box(-1, 1, (4,), np.float32), spaces.Discrete(2), device="cpu")
rng = np.random.default_rng(0)
obs = rng.random((1, 4), dtype=np.float32)
times = []
for t in range(200):
    nxt = rng.random((1, 4), dtype=np.float32)
    args = (obs, nxt, np.array([t % 2]), np.array([1.0], np.float32), np.array([False]), [{}])
    start = time.perf_counter()
    buf.add(*args)
    times.append(time.perf_counter() - start)
    obs = nxt
print(json.dumps({"total_ms": 1e3 * sum(times), "slowest_ms": 1e3 * max(times),
                  "slowest_at": int(np.argmax(times)), "first_ms": 1e3 * times[0],
                  "adds_2_64_ms": 1e3 * sum(times[1:64]), "add_65_ms": 1e3 * times[64],
                  "last_100_us": 1e4 * sum(times[100:])}))
"""


def fresh_process_adds() -> list[dict[str, float]]:
    """The first 200 adds in two fresh processes, one after the other (the second one
    finds whatever the first compiled in numba's cache)."""
    import json
    import subprocess

    out = []
    for _ in range(2):
        got = subprocess.run(
            [sys.executable, "-c", FRESH], capture_output=True, text=True, check=True
        )
        out.append(json.loads(got.stdout.strip().splitlines()[-1]))
    return out


class FirstCall(Timed):
    """``Timed`` that also keeps the first call's seconds."""

    first = 0.0

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        before = self.seconds
        out = super().__call__(*args, **kwargs)
        if self.calls == 1:
            self.first = self.seconds - before
        return out


def train(setup: dict[str, Any], steps: int, seed: int, batch_size: int) -> dict[str, float]:
    import torch
    from stable_baselines3 import DQN, SAC
    from stable_baselines3.common.env_util import make_vec_env

    from replaybuf.sb3 import PrioritizedDQN

    torch.set_num_threads(1)
    setup = dict(setup)
    n_envs = setup.pop("n_envs", 1)
    if setup.pop("algo", "DQN") == "SAC":
        env = make_vec_env("Pendulum-v1", n_envs=n_envs, seed=seed)
        model: Any = SAC(
            "MlpPolicy",
            env,
            learning_starts=1000,
            batch_size=batch_size,
            seed=seed,
            device="cpu",
            **setup,
        )
    else:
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
    add, sample = FirstCall(buf.add), Timed(buf.sample)
    buf.add, buf.sample = add, sample  # instance attributes shadow the methods
    start = time.perf_counter()
    model.learn(steps)
    total = time.perf_counter() - start
    return {
        "add_us": 1e6 * add.seconds / max(add.calls, 1),
        "sample_us": 1e6 * sample.seconds / max(sample.calls, 1),
        "buffer_s": add.seconds + sample.seconds,
        "total_s": total,
        "first_add_ms": 1e3 * add.first,
        "adds": add.calls,
        "samples": sample.calls,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000, help="environment steps per run")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sac-steps", type=int, default=3_000, help="environment steps, SAC")
    parser.add_argument(
        "--configs", default="", help="comma-separated setups to run (default: all)"
    )
    args = parser.parse_args()
    chosen = [c for c in configs() if not args.configs or c[0] in args.configs.split(",")]
    if not chosen:
        parser.error(f"--configs takes {', '.join(c[0] for c in configs())}")

    import stable_baselines3
    import torch

    import replaybuf

    print(
        f"stable-baselines3 {stable_baselines3.__version__}, replaybuf {replaybuf.__version__}, "
        f"torch {torch.__version__} (1 thread), numpy {np.__version__}, "
        f"Python {platform.python_version()}, {platform.processor() or platform.machine()}"
    )
    print(
        f"DQN on CartPole-v1, {args.steps} steps, batch {args.batch_size}, train_freq 4; "
        f"SAC on Pendulum-v1, {args.sac_steps} steps, batch {args.batch_size}; "
        f"best of {args.rounds} round(s); load average {_loadavg()}\n"
    )
    header = (
        f"| {'setup':<29} | {'buffer':<9} | {'add µs':>7} | {'sample µs':>9} | "
        f"{'in buffer s':>11} | {'learn() s':>9} | {'buffer share':>12} |"
    )
    print(header)
    print("|" + "|".join("-" * (len(c)) for c in header.split("|")[1:-1]) + "|")
    for i, got in enumerate(fresh_process_adds()):
        print(
            f"fresh process {i + 1}: first 200 adds of replaybuf.sb3.ReplayBuffer "
            f"{got['total_ms']:.1f} ms: add 1 {got['first_ms']:.1f} ms, adds 2-64 "
            f"{got['adds_2_64_ms']:.1f} ms, add 65 (the layout's commit) "
            f"{got['add_65_ms']:.2f} ms, adds 101-200 {got['last_100_us']:.1f} µs each"
        )
    print()
    ratios = []
    first_adds: list[float] = []
    firsts: list[float] = []
    for _, _, ours in chosen:
        # Loads (or compiles, on a fresh install) replaybuf's numba kernels before timing.
        first_adds.append(train(ours, 1100, args.seed, args.batch_size)["first_add_ms"])
    for name, theirs, ours in chosen:
        best: dict[str, dict[str, float]] = {}
        steps = args.sac_steps if theirs.get("algo") == "SAC" else args.steps
        for _ in range(args.rounds):
            for lib, setup in (("SB3", theirs), ("replaybuf", ours)):
                got = train(setup, steps, args.seed, args.batch_size)
                old = best.get(lib)
                best[lib] = got if old is None else {k: min(v, old[k]) for k, v in got.items()}
        for lib in ("SB3", "replaybuf"):
            r = best[lib]
            print(
                f"| {name if lib == 'SB3' else '':<29} | {lib:<9} | {r['add_us']:>7.1f} | "
                f"{r['sample_us']:>9.1f} | {r['buffer_s']:>11.2f} | {r['total_s']:>9.2f} | "
                f"{100 * r['buffer_s'] / r['total_s']:>11.1f}% |"
            )
        firsts.append(best["replaybuf"]["first_add_ms"])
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
    print(
        "\nreplaybuf's first add() of a run (ms), warm-up run / best timed round: "
        + ", ".join(
            f"{name} {w:.1f} / {f:.1f}"
            for (name, _, _), w, f in zip(chosen, first_adds, firsts, strict=True)
        )
    )


if __name__ == "__main__":
    main()
