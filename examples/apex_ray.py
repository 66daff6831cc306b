"""Ape-X style DQN on CartPole-v1: explorer actors on Ray write into a sharded prioritized buffer.

The pieces (Horgan et al., 2018, "Distributed Prioritized Experience Replay"):

- ``--actors`` Ray actors (:class:`Explorer`) each step ``--envs-per-actor``
  CartPole environments with their own epsilon (Ape-X's
  ``eps_i = 0.4 ** (1 + 7 i / (N - 1))`` over all N environments, after a
  warm-up decay from 1), and add every transition to a
  :class:`~replaybuf.ray.DistributedReplayBuffer` through the handle they
  were given: environment ``i`` is lane ``i``; lanes are dealt to the
  ``--shards`` prioritized shards.
- The learner (this process) samples n-step double-DQN batches from all
  shards at once, as from one prioritized buffer, through
  ``buffer.prefetch(..., method="sample_nstep")``: ``--prefetch`` batches'
  requests are in flight (one call per shard each) while it trains. It sends
  the TD errors back with ``update_weight``, and hands the explorers fresh weights
  each time one of them returns. ``--replay-ratio`` keeps the updates per
  environment step fixed however the machine shares its cores: an explorer
  waits while the learner is more than one explorer call behind.

Run it with::

    pip install "replaybuf[torch,gym,ray]"
    python examples/apex_ray.py                  # a local Ray; stops once eval reaches 475
    python examples/apex_ray.py --address auto   # an existing cluster (or RAY_ADDRESS=...)

It prints one line per evaluation (greedy policy, ``--eval-episodes``
episodes in this process) and stops as soon as the mean return reaches
``--target``, then confirms on fresh seeds. On a cluster, every node needs
replaybuf, torch and gymnasium installed (or pass them in a runtime_env).
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from typing import Any

import gymnasium as gym
import numpy as np
import ray
import torch
from torch import nn

from replaybuf import Batch, Prefetcher
from replaybuf.ray import DistributedReplayBuffer


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--address", default=None, help="Ray cluster to join (default: start one)")
    p.add_argument("--num-cpus", type=int, default=2, help="CPUs of the local Ray started")
    p.add_argument("--total-steps", type=int, default=150_000, help="environment steps at most")
    p.add_argument("--actors", type=int, default=2, help="explorer actors")
    p.add_argument("--envs-per-actor", type=int, default=4)
    p.add_argument("--shards", type=int, default=2, help="shards of the replay buffer")
    p.add_argument("--steps-per-call", type=int, default=64, help="env steps per explorer call")
    p.add_argument("--eval-episodes", type=int, default=20, help="episodes per evaluation")
    p.add_argument("--eval-every", type=int, default=5_000, help="env steps between evaluations")
    p.add_argument("--target", type=float, default=475.0, help="stop at this mean eval return")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--n-step", type=int, default=3)
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--buffer-size", type=int, default=100_000)
    p.add_argument("--alpha", type=float, default=0.6, help="prioritization exponent")
    p.add_argument("--beta", type=float, default=0.4, help="initial importance exponent (to 1)")
    p.add_argument("--hidden", type=int, default=128)
    p.add_argument("--learning-starts", type=int, default=2_000, help="steps before learning")
    p.add_argument("--replay-ratio", type=float, default=0.5, help="updates per env step")
    p.add_argument("--target-update", type=int, default=500, help="updates per target sync")
    p.add_argument("--warmup-steps", type=int, default=30_000, help="steps of the eps decay")
    p.add_argument(
        "--prefetch",
        type=int,
        default=2,
        help="batches the learner keeps requested ahead (0: plain sample_nstep calls)",
    )
    args = p.parse_args(argv)
    if args.prefetch < 0:
        p.error(f"--prefetch must be >= 0, got {args.prefetch}")
    return args


class QNet(nn.Module):
    """A 2 x ``hidden`` MLP from observations to one value per action."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(obs_dim, hidden),
            nn.ReLU(),
            nn.Linear(hidden, hidden),
            nn.ReLU(),
            nn.Linear(hidden, n_actions),
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


def apex_epsilons(n: int, base: float = 0.4, spread: float = 7.0) -> np.ndarray:
    """Ape-X's per-environment epsilons ``base ** (1 + spread * i / (n - 1))``."""
    if n == 1:
        return np.array([base])
    return base ** (1 + spread * np.arange(n) / (n - 1))


@ray.remote(num_cpus=0)
class Explorer:
    """Steps CartPole environments epsilon-greedily and adds what it sees to the buffer."""

    def __init__(
        self,
        buffer: DistributedReplayBuffer,
        lanes: list[int],
        epsilons: list[float],
        hidden: int,
        seed: int,
    ) -> None:
        torch.set_num_threads(1)
        self.buffer = buffer
        self.lanes = np.asarray(lanes)
        self.floor = np.asarray(epsilons)
        self.envs = [gym.make("CartPole-v1") for _ in lanes]
        self.obs = np.stack(
            [env.reset(seed=seed + j)[0] for j, env in enumerate(self.envs)]
        ).astype(np.float32)
        self.returns = np.zeros(len(lanes))
        self.q = QNet(self.obs.shape[1], 2, hidden)
        self.rng = np.random.default_rng(seed)

    def run(self, weights: dict[str, torch.Tensor], warmup: float, steps: int) -> tuple[int, list]:
        """``steps`` environment steps (over all its environments) with these weights.

        ``warmup`` in [0, 1] is how far the epsilon decay from 1 to each
        environment's Ape-X epsilon has gone. Returns the steps and the
        returns of the episodes that ended.
        """
        self.q.load_state_dict(weights)
        eps = 1.0 + min(warmup, 1.0) * (self.floor - 1.0)
        finished: list[float] = []
        n = len(self.envs)
        for _ in range(max(1, steps // n)):
            with torch.no_grad():
                greedy = self.q(torch.as_tensor(self.obs)).argmax(dim=1).numpy()
            explore = self.rng.random(n) < eps
            act = np.where(explore, self.rng.integers(2, size=n), greedy)
            obs_next = np.empty_like(self.obs)
            rew = np.empty(n)
            term = np.empty(n, dtype=bool)
            trunc = np.empty(n, dtype=bool)
            for j, env in enumerate(self.envs):
                o, r, term[j], trunc[j], _ = env.step(int(act[j]))
                obs_next[j], rew[j] = o, r
            self.buffer.add(
                Batch(
                    obs=self.obs,
                    act=act,
                    rew=rew,
                    terminated=term,
                    truncated=trunc,
                    obs_next=obs_next,
                ),
                buffer_ids=self.lanes,
            )
            self.returns += rew
            self.obs = obs_next
            for j in np.flatnonzero(term | trunc):
                finished.append(float(self.returns[j]))
                self.returns[j] = 0.0
                self.obs[j] = self.envs[j].reset()[0]
        self.buffer.flush()  # everything it added is stored when it returns
        return max(1, steps // n) * n, finished


class Learner:
    """Double DQN updates with n-step targets from the sharded prioritized buffer."""

    def __init__(self, q: QNet, buffer: DistributedReplayBuffer, args: argparse.Namespace):
        self.q = q
        self.target = copy.deepcopy(q)
        self.target.requires_grad_(False)
        self.opt = torch.optim.Adam(q.parameters(), lr=args.lr)
        self.buffer = buffer
        self.args = args
        self.updates = 0
        self._batches: Prefetcher | None = None

    def sample(self) -> tuple[Batch, np.ndarray]:
        """The next n-step batch: requested ahead by the prefetcher, or drawn now."""
        a = self.args
        if a.prefetch == 0:
            return self.buffer.sample_nstep(a.batch_size, a.n_step, a.gamma)
        if self._batches is None:
            self._batches = self.buffer.prefetch(
                a.batch_size, a.prefetch, method="sample_nstep", n_step=a.n_step, gamma=a.gamma
            )
        return next(self._batches)

    def close(self) -> None:
        """Stop the prefetcher (before the buffer is closed)."""
        if self._batches is not None:
            self._batches.close()
            self._batches = None

    def update(self) -> float:
        a = self.args
        # A prefetched batch was drawn up to --prefetch updates ago (see prefetch's
        # docstring for how stale the shards' totals behind it may be).
        batch, idx = self.sample()
        obs = torch.as_tensor(batch.obs, dtype=torch.float32)
        act = torch.as_tensor(batch.act, dtype=torch.int64)
        obs_next = torch.as_tensor(batch.obs_next, dtype=torch.float32)
        with torch.no_grad():
            best = self.q(obs_next).argmax(dim=1, keepdim=True)
            q_next = self.target(obs_next).gather(1, best).squeeze(1)
            y = (
                torch.as_tensor(batch.returns, dtype=torch.float32)
                + torch.as_tensor(batch.bootstrap_discount, dtype=torch.float32) * q_next
            )
        q = self.q(obs).gather(1, act.unsqueeze(1)).squeeze(1)
        weight = torch.as_tensor(batch.weight, dtype=torch.float32)
        loss = (weight * nn.functional.smooth_l1_loss(q, y, reduction="none")).mean()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.q.parameters(), 10.0)
        self.opt.step()
        self.buffer.update_weight(idx, (y - q).detach().abs().numpy())
        self.updates += 1
        if self.updates % a.target_update == 0:
            self.target.load_state_dict(self.q.state_dict())
        return float(loss.detach())


@torch.no_grad()
def evaluate(q: QNet, episodes: int, seed: int) -> np.ndarray:
    """Returns of ``episodes`` greedy episodes (run side by side, 10 at a time)."""
    out: list[float] = []
    while len(out) < episodes:
        n = min(10, episodes - len(out))
        envs = [gym.make("CartPole-v1") for _ in range(n)]
        obs = np.stack([env.reset(seed=seed + len(out) + j)[0] for j, env in enumerate(envs)])
        ret, alive = np.zeros(n), np.ones(n, dtype=bool)
        while alive.any():
            act = q(torch.as_tensor(obs, dtype=torch.float32)).argmax(dim=1).numpy()
            for j in np.flatnonzero(alive):
                obs[j], r, term, trunc, _ = envs[j].step(int(act[j]))
                ret[j] += r
                alive[j] = not (term or trunc)
        out.extend(ret.tolist())
    return np.asarray(out)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    if __name__ != "__main__":  # imported (as the tests do): Ray's workers get it by value
        ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    started_here = not ray.is_initialized()
    if started_here:
        if args.address is None:
            ray.init(num_cpus=args.num_cpus, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=args.address, log_to_driver=False)
    try:
        return train(args)
    finally:
        if started_here:
            ray.shutdown()


def train(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    n_envs = args.actors * args.envs_per_actor
    buffer = DistributedReplayBuffer(
        args.buffer_size,
        buffer_num=n_envs,
        num_shards=args.shards,
        prioritized=True,
        alpha=args.alpha,
        beta=args.beta,
        random_seed=args.seed,
    )
    epsilons = apex_epsilons(n_envs)
    per = args.envs_per_actor
    explorers = [
        Explorer.remote(  # type: ignore[attr-defined]
            buffer,
            list(range(i * per, (i + 1) * per)),
            epsilons[i * per : (i + 1) * per].tolist(),
            args.hidden,
            args.seed + 1000 * i,
        )
        for i in range(args.actors)
    ]
    q = QNet(4, 2, args.hidden)
    learner = Learner(q, buffer, args)
    print(
        f"Ape-X DQN on CartPole-v1: {args.actors} explorer actors x {args.envs_per_actor} envs, "
        f"a {args.shards}-shard prioritized DistributedReplayBuffer (alpha={args.alpha}), "
        f"{args.n_step}-step double DQN, {args.replay_ratio} updates per step",
        flush=True,
    )

    def launch(explorer: Any, steps_done: int) -> Any:
        weights = {k: v.clone() for k, v in q.state_dict().items()}
        return explorer.run.remote(weights, steps_done / args.warmup_steps, args.steps_per_call)

    running = {launch(e, 0): e for e in explorers}
    idle: list[Any] = []  # explorers that wait while the learner catches up
    steps, next_eval, losses, recent = 0, args.eval_every, [0.0], [0.0]
    reached, result = False, np.zeros(1)
    while steps < args.total_steps:
        due = args.replay_ratio * (steps - args.learning_starts)
        if running and (steps < args.learning_starts or learner.updates >= due):
            ready, _ = ray.wait(list(running), num_returns=1)  # more data first
        else:
            ready, _ = ray.wait(list(running), num_returns=len(running), timeout=0)
        for ref in ready:
            n, finished = ray.get(ref)
            steps += n
            recent = (recent + finished)[-20:]
            idle.append(running.pop(ref))
        due = args.replay_ratio * (steps - args.learning_starts)
        if steps >= args.learning_starts and learner.updates < due:
            buffer.set_beta(args.beta + (1 - args.beta) * min(1.0, steps / args.total_steps))
            losses.append(learner.update())
        # An explorer goes on once the learner is within one explorer call of its ratio,
        # so the updates per environment step hold however the machine shares its cores.
        lead = args.replay_ratio * args.steps_per_call
        while idle and (steps < args.learning_starts or learner.updates >= due - lead):
            explorer = idle.pop()
            running[launch(explorer, steps)] = explorer
        if steps >= next_eval:
            next_eval += args.eval_every
            result = evaluate(q, args.eval_episodes, seed=10_000 + steps)
            print(
                f"step {steps:7d} | {time.perf_counter() - start:6.1f} s | updates "
                f"{learner.updates:6d} | loss {np.mean(losses[-200:]):7.4f} | train return "
                f"{np.mean(recent):6.1f} | eval return {result.mean():6.1f} ± {result.std():5.1f}",
                flush=True,
            )
            if result.mean() >= args.target:
                reached = True
                break
    elapsed = time.perf_counter() - start
    ray.get(list(running))  # the explorers' last calls, so nothing is left in flight
    confirm = evaluate(q, args.eval_episodes, seed=20_000 + steps)
    status = "reached" if reached else "did not reach"
    print(
        f"{status} the target {args.target:g}: eval return {result.mean():.1f} after {steps} "
        f"steps, {learner.updates} updates, {elapsed:.1f} s; {len(buffer)} transitions in "
        f"{args.shards} shards; confirmation on fresh seeds: {confirm.mean():.1f} ± "
        f"{confirm.std():.1f} over {len(confirm)} episodes",
        flush=True,
    )
    learner.close()
    for explorer in explorers:
        ray.kill(explorer)
    buffer.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
