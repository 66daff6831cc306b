"""PrioritizedDQN (replaybuf.sb3) against SB3's DQN on CartPole-v1, same seeds: a learning curve.

Both use RL Zoo's tuned CartPole DQN hyperparameters; the only difference
is the replay: SB3's uniform ``ReplayBuffer`` for DQN, replaybuf's
prioritized buffer (alpha 0.6, beta 0.4 annealed to 1) for PrioritizedDQN.
Every ``--eval-every`` steps the greedy policy plays ``--eval-episodes``
episodes on a separately seeded environment. Writes a PNG (mean over seeds,
with the range) and prints the table behind it.

    python benchmarks/sb3_learning_curve.py                      # docs/img/sb3_prioritized_dqn.png
    python benchmarks/sb3_learning_curve.py --steps 20000 --seeds 0 1 2 --workers 2
"""

from __future__ import annotations

import argparse
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

# RL Zoo's hyperparameters for DQN on CartPole-v1.
HYPER: dict[str, Any] = dict(
    learning_rate=2.3e-3,
    batch_size=64,
    buffer_size=100_000,
    learning_starts=1000,
    gamma=0.99,
    target_update_interval=10,
    train_freq=256,
    gradient_steps=128,
    exploration_fraction=0.16,
    exploration_final_eps=0.04,
    policy_kwargs={"net_arch": [256, 256]},
)


def evaluate(model: Any, seed: int, episodes: int) -> float:
    import gymnasium as gym

    env = gym.make("CartPole-v1")
    total = 0.0
    for e in range(episodes):
        obs, _ = env.reset(seed=10_000 + 100 * seed + e)
        done = False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, rew, term, trunc, _ = env.step(int(action))
            total += float(rew)
            done = term or trunc
    env.close()
    return total / episodes


def run(job: tuple[str, int, int, int, int]) -> dict[str, Any]:
    """Train one agent; returns its curve (steps, mean evaluation return) and wall time."""
    algo, seed, steps, every, episodes = job
    import torch
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import BaseCallback

    from replaybuf.sb3 import PrioritizedDQN

    torch.set_num_threads(1)
    extra: dict[str, Any] = {}
    if algo == "PrioritizedDQN":
        extra["replay_buffer_kwargs"] = {"alpha": 0.6, "beta": 0.4, "beta_schedule": "linear"}
    cls = PrioritizedDQN if algo == "PrioritizedDQN" else DQN
    model = cls("MlpPolicy", "CartPole-v1", seed=seed, device="cpu", **HYPER, **extra)
    curve: list[tuple[int, float]] = [(0, evaluate(model, seed, episodes))]

    class Eval(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % every == 0:
                curve.append((self.num_timesteps, evaluate(self.model, seed, episodes)))
            return True

    start = time.perf_counter()
    model.learn(steps, callback=Eval())
    return {"algo": algo, "seed": seed, "curve": curve, "seconds": time.perf_counter() - start}


def plot(results: list[dict[str, Any]], out: Path, steps: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for algo, color in (("DQN", "tab:gray"), ("PrioritizedDQN", "tab:blue")):
        runs = [r for r in results if r["algo"] == algo]
        x = np.array([s for s, _ in runs[0]["curve"]])
        y = np.array([[v for _, v in r["curve"]] for r in runs])
        label = f"{algo} ({'SB3 ReplayBuffer' if algo == 'DQN' else 'replaybuf.sb3'})"
        ax.plot(x, y.mean(axis=0), color=color, lw=2, label=label)
        ax.fill_between(x, y.min(axis=0), y.max(axis=0), color=color, alpha=0.2, lw=0)
    seeds = sorted({r["seed"] for r in results})
    ax.set_xlabel("environment steps")
    ax.set_ylabel("evaluation return (greedy)")
    ax.set_title(
        f"CartPole-v1, RL Zoo DQN hyperparameters, seeds {', '.join(map(str, seeds))}: "
        "mean and range",
        fontsize=9,
    )
    ax.set_xlim(0, steps)
    ax.set_ylim(0, 520)
    ax.legend(loc="upper left", fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--eval-every", type=int, default=2000)
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument(
        "--out", type=Path, default=ROOT / "docs" / "img" / "sb3_prioritized_dqn.png"
    )
    parser.add_argument("--json", type=Path, default=None, help="also write the curves here")
    args = parser.parse_args()
    jobs = [
        (algo, seed, args.steps, args.eval_every, args.eval_episodes)
        for seed in args.seeds
        for algo in ("DQN", "PrioritizedDQN")
    ]
    start = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(pool.map(run, jobs))
    plot(results, args.out, args.steps)
    print(f"{len(jobs)} runs of {args.steps} steps in {time.perf_counter() - start:.0f} s")
    print(
        f"{'algo':<16}{'seed':>5}{'train s':>9}  returns at "
        + ", ".join(str(s) for s, _ in results[0]["curve"])
    )
    for r in results:
        vals = " ".join(f"{v:5.0f}" for _, v in r["curve"])
        print(f"{r['algo']:<16}{r['seed']:>5}{r['seconds']:>9.0f}  {vals}")
    for algo in ("DQN", "PrioritizedDQN"):
        finals = [r["curve"][-1][1] for r in results if r["algo"] == algo]
        areas = [np.mean([v for _, v in r["curve"]]) for r in results if r["algo"] == algo]
        print(
            f"{algo:<16} final return {np.mean(finals):6.1f} (per seed {finals}); "
            f"mean over the curve {np.mean(areas):6.1f}"
        )
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
