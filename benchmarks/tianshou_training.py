"""Tianshou's own buffers against replaybuf.tianshou's, inside Tianshou 2.0.1 DQN training.

Each configuration trains the same Tianshou DQN (n-step 3, double Q, CartPole-v1,
4 environments, same seeds, torch on 1 thread) with Tianshou's own Collector and
OffPolicyTrainer, once with Tianshou's buffer and once with replaybuf's, and
times every call the training makes on the buffer: the buffer's class is
subclassed with timers around ``add``, ``sample``, ``update_weight``, the n-step
look-ups Tianshou's ``compute_nstep_return`` and DQN's target make (``next``,
``prev``, ``unfinished_index``, ``buffer[indices]``, column reads such as
``buffer.rew``/``buffer.done``/``buffer.terminated``) and everything else
(``len``, ``hasnull``, ``get_buffer_indices``, ...). Only the outermost call is
counted (a buffer method calling another is not counted twice). The whole
training (``run_training``) is timed as well. The two buffers alternate,
``--rounds`` times; each cell is the fastest round. A short warm-up run per
buffer first loads compiled kernels (replaybuf's and Tianshou's numba code).

Run it with the benchmark venv, which holds the reference::

    benchmarks/.venv/bin/python benchmarks/tianshou_training.py            # ~2-3 minutes
    benchmarks/.venv/bin/python benchmarks/tianshou_training.py --profile  # + where time goes
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import platform
import pstats
import time
from collections.abc import Callable
from typing import Any

import numpy as np

ENVS = 4
# Groups of timed buffer calls; a column read is any public attribute read through __getattr__.
GROUPS = {
    "add": ("add",),
    "sample": ("sample",),
    "update_weight": ("update_weight",),
    "n-step": ("next", "prev", "unfinished_index", "__getitem__", "<column>"),
    "other": ("__len__", "hasnull", "isnull", "get_buffer_indices", "set_array_at_key", "reset"),
}
METHODS = [m for group in GROUPS.values() for m in group if m != "<column>"]


class Timers:
    """Seconds and calls per buffer method; only the outermost call of a nest counts."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self.depth = 0

    def run(self, name: str, fn: Callable[[], Any]) -> Any:
        if self.depth:
            return fn()
        self.depth = 1
        start = time.perf_counter()
        try:
            return fn()
        finally:
            self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - start
            self.calls[name] = self.calls.get(name, 0) + 1
            self.depth = 0


def timed_class(cls: type, timers: Timers) -> type:
    """A subclass of buffer class ``cls`` whose calls are timed into ``timers``."""
    body: dict[str, Any] = {}
    for name in METHODS:
        if not hasattr(cls, name):
            continue

        def method(self: Any, *args: Any, _name: str = name, **kwargs: Any) -> Any:
            base = getattr(super(sub, self), _name)
            return timers.run(_name, lambda: base(*args, **kwargs))

        body[name] = method
    if hasattr(cls, "__getattr__"):

        def getattr_(self: Any, key: str) -> Any:
            base = super(sub, self).__getattr__  # type: ignore[misc]
            if key.startswith("_"):
                return base(key)
            return timers.run("<column>", lambda: base(key))

        body["__getattr__"] = getattr_
    sub = type(f"Timed{cls.__name__}", (cls,), body)
    return sub


def buffer_classes(kind: str) -> tuple[type, type]:
    """(Tianshou's class, replaybuf's class) for ``kind``."""
    import tianshou.data as ts

    import replaybuf.tianshou as rts

    if kind == "prioritized":
        return ts.PrioritizedVectorReplayBuffer, rts.PrioritizedVectorReplayBuffer
    return ts.VectorReplayBuffer, rts.VectorReplayBuffer


def train(cls: type, kind: str, steps: int, seed: int, size: int) -> dict[str, Any]:
    """One seeded DQN run with buffer class ``cls``; its timings and the greedy return."""
    import gymnasium as gym
    import torch
    from tianshou.algorithm import DQN
    from tianshou.algorithm.modelfree.dqn import DiscreteQLearningPolicy
    from tianshou.algorithm.optim import AdamOptimizerFactory
    from tianshou.data import Collector
    from tianshou.env import DummyVectorEnv
    from tianshou.trainer import OffPolicyTrainerParams
    from tianshou.utils.net.common import Net

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    np.random.seed(seed)
    train_envs = DummyVectorEnv([lambda: gym.make("CartPole-v1") for _ in range(ENVS)])
    test_envs = DummyVectorEnv([lambda: gym.make("CartPole-v1") for _ in range(ENVS)])
    train_envs.seed(seed)
    test_envs.seed(seed + 100)
    env = gym.make("CartPole-v1")
    net = Net(state_shape=4, action_shape=2, hidden_sizes=[64, 64])
    policy = DiscreteQLearningPolicy(
        model=net, action_space=env.action_space, eps_training=0.1, eps_inference=0.0
    )
    algorithm = DQN(
        policy=policy,
        optim=AdamOptimizerFactory(lr=1e-3),
        gamma=0.95,
        n_step_return_horizon=3,
        target_update_freq=200,
    )
    timers = Timers()
    timed = timed_class(cls, timers)
    if kind == "prioritized":
        buffer = timed(size, ENVS, alpha=0.6, beta=0.4)
    else:
        buffer = timed(size, ENVS)
    train_collector = Collector(algorithm, train_envs, buffer, exploration_noise=True)
    train_collector.reset()
    train_collector.collect(n_step=256, random=True)
    epochs = 2
    start = time.perf_counter()
    algorithm.run_training(
        OffPolicyTrainerParams(
            training_collector=train_collector,
            test_collector=None,
            max_epochs=epochs,
            epoch_num_steps=steps // epochs,
            collection_step_num_env_steps=8,
            update_step_num_gradient_steps_per_sample=0.25,
            batch_size=64,
            verbose=False,
            show_progress=False,
            test_in_training=False,
        )
    )
    total = time.perf_counter() - start
    policy.is_within_training_step = False
    test_collector = Collector(algorithm, test_envs, exploration_noise=False)
    test_collector.reset()
    ret = float(test_collector.collect(n_episode=5, reset_before_collect=True).returns.mean())
    train_envs.close()
    test_envs.close()
    groups = {g: sum(timers.seconds.get(m, 0.0) for m in members) for g, members in GROUPS.items()}
    return {
        "groups": groups,
        "buffer": sum(groups.values()),
        "total": total,
        "return": ret,
        "calls": dict(timers.calls),
        "seconds": dict(timers.seconds),
    }


def _best(runs: list[dict[str, Any]]) -> dict[str, Any]:
    best = dict(min(runs, key=lambda r: r["buffer"]))
    best["total"] = min(r["total"] for r in runs)
    best["groups"] = {g: min(r["groups"][g] for r in runs) for g in GROUPS}
    return best


def _profile(cls: type, kind: str, steps: int, seed: int, size: int) -> str:
    prof = cProfile.Profile()
    prof.enable()
    train(cls, kind, steps, seed, size)
    prof.disable()
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(18)
    return out.getvalue()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=4000, help="environment steps of training")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", type=int, default=20000, help="buffer size")
    parser.add_argument("--kinds", default="uniform,prioritized")
    parser.add_argument("--profile", action="store_true", help="profile one run of each buffer")
    args = parser.parse_args()

    import tianshou
    import torch

    import replaybuf

    load_before = os.getloadavg()
    kinds = args.kinds.split(",")
    results: dict[str, dict[str, dict[str, Any]]] = {}
    for kind in kinds:
        ts_cls, rb_cls = buffer_classes(kind)
        for cls in (ts_cls, rb_cls):  # warm-up: compiled kernels load here, untimed
            train(cls, kind, 200, args.seed, args.size)
        runs: dict[str, list[dict[str, Any]]] = {"Tianshou": [], "replaybuf": []}
        for _ in range(args.rounds):
            runs["Tianshou"].append(train(ts_cls, kind, args.steps, args.seed, args.size))
            runs["replaybuf"].append(train(rb_cls, kind, args.steps, args.seed, args.size))
        results[kind] = {name: _best(r) for name, r in runs.items()}
    load_after = os.getloadavg()

    print(
        f"Tianshou {tianshou.__version__}, replaybuf {replaybuf.__version__} "
        f"({os.path.dirname(replaybuf.__file__)}), torch {torch.__version__} (1 thread), "
        f"numpy {np.__version__}, Python {platform.python_version()}, {platform.machine()}; "
        f"DQN n-step 3 on CartPole-v1, {ENVS} envs, {args.steps} steps, batch 64, "
        f"buffer {args.size}, best of {args.rounds}; load average "
        f"{load_before[0]:.2f} before, {load_after[0]:.2f} after (1 min), "
        f"{os.cpu_count()} CPUs\n"
    )
    head = "| setup | buffer | add s | sample s | update_weight s | n-step s | other s "
    print(head + "| in buffer s | training s | buffer share | greedy return |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for kind, by in results.items():
        for name, r in by.items():
            g = r["groups"]
            print(
                f"| {kind} | {name} | {g['add']:.3f} | {g['sample']:.3f} | "
                f"{g['update_weight']:.3f} | {g['n-step']:.3f} | {g['other']:.3f} | "
                f"{r['buffer']:.3f} | {r['total']:.2f} | {r['buffer'] / r['total']:.1%} | "
                f"{r['return']:.1f} |"
            )
    print("\nTianshou / replaybuf (above 1: replaybuf faster):\n")
    print("| setup | add | sample | update_weight | n-step | in buffer | training |")
    print("|---|---|---|---|---|---|---|")
    for kind, by in results.items():
        t, r = by["Tianshou"], by["replaybuf"]

        def ratio(a: float, b: float) -> str:
            return f"{a / b:.2f}" if b > 0 else "-"

        cells = [ratio(t["groups"][g], r["groups"][g]) for g in ("add", "sample")]
        cells += [ratio(t["groups"][g], r["groups"][g]) for g in ("update_weight", "n-step")]
        cells += [ratio(t["buffer"], r["buffer"]), ratio(t["total"], r["total"])]
        print(f"| {kind} | " + " | ".join(cells) + " |")
    print("\nSeconds and calls per method (the fastest round):\n")
    for kind, by in results.items():
        for name, r in by.items():
            cells = ", ".join(
                f"{m} {r['seconds'][m]:.3f} s/{r['calls'][m]}" for m in sorted(r["seconds"])
            )
            print(f"- {kind}, {name}: {cells}")
    if args.profile:
        for kind in kinds:
            ts_cls, rb_cls = buffer_classes(kind)
            for name, cls in (("replaybuf", rb_cls), ("Tianshou", ts_cls)):
                print(f"\n## profile: {kind}, {name}\n")
                print(_profile(cls, kind, args.steps, args.seed, args.size))


if __name__ == "__main__":
    main()
