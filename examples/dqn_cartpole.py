"""Double DQN with n-step returns and prioritized replay on CartPole-v1.

Built from replaybuf's pieces: a :class:`~replaybuf.collector.Collector`
steps 8 CartPole environments into a
:class:`~replaybuf.PrioritizedVectorReplayBuffer`; the learner samples it
with ``buffer.prefetch(..., method="sample_nstep")`` (n-step returns computed
by the buffer at sample time, ``--prefetch`` batches prepared ahead in a
background thread while it trains) and feeds the TD errors back with
``buffer.update_weight``. A second collector evaluates
the greedy policy (an even number of episodes per environment, so short
episodes are not over-represented).

Run it with::

    pip install "replaybuf[torch,gym]"
    python examples/dqn_cartpole.py            # stops once the evaluation reaches 475

It prints one line per evaluation and stops as soon as the mean greedy
return over ``--eval-episodes`` episodes reaches ``--target``; it then runs
one more evaluation on fresh seeds to confirm. ``--total-steps`` caps the
run. A tiny smoke run: ``--total-steps 400 --learning-starts 100
--eval-every 200 --eval-episodes 2``.
"""

from __future__ import annotations

import argparse
import copy
import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import nn

from replaybuf import Batch, Prefetcher, PrioritizedVectorReplayBuffer, VectorReplayBuffer
from replaybuf.collector import Collector, CollectStats


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--total-steps", type=int, default=150_000, help="environment steps at most")
    p.add_argument("--envs", type=int, default=8, help="training environments")
    p.add_argument("--eval-envs", type=int, default=10, help="evaluation environments")
    p.add_argument("--eval-episodes", type=int, default=20, help="episodes per evaluation")
    p.add_argument(
        "--eval-every", type=int, default=5_000, help="environment steps between evaluations"
    )
    p.add_argument(
        "--target", type=float, default=475.0, help="stop at this mean evaluation return"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--n-step", type=int, default=3, help="steps of the n-step return")
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--buffer-size", type=int, default=100_000)
    p.add_argument("--alpha", type=float, default=0.6, help="prioritization exponent")
    p.add_argument("--beta", type=float, default=0.4, help="initial importance exponent (to 1)")
    p.add_argument("--hidden", type=int, default=128, help="width of the two hidden layers")
    p.add_argument("--learning-starts", type=int, default=2_000, help="random steps first")
    p.add_argument("--collect-steps", type=int, default=16, help="environment steps per round")
    p.add_argument("--updates", type=int, default=8, help="gradient steps per round")
    p.add_argument("--target-update", type=int, default=500, help="gradient steps per target sync")
    p.add_argument(
        "--prefetch",
        type=int,
        default=2,
        help="batches prepared ahead in a background thread (0: plain sample_nstep calls)",
    )
    p.add_argument("--eps-start", type=float, default=1.0)
    p.add_argument("--eps-end", type=float, default=0.05)
    p.add_argument("--eps-steps", type=int, default=30_000, help="steps of the epsilon decay")
    # One thread: for a network this small a second one gains little, and on a busy
    # 2-core machine torch's threads spin against each other (20x slower updates).
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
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


class DQNPolicy:
    """Greedy actions from a Q network; ``exploration_noise`` makes them epsilon-greedy.

    A :class:`Collector` calls ``policy(obs, info)``, and with
    ``exploration_noise=True`` also ``policy.exploration_noise(act, obs)``: the
    training collector explores, the evaluation collector of the same policy
    does not.
    """

    def __init__(self, q: QNet, n_actions: int, seed: int) -> None:
        self.q = q
        self.n_actions = n_actions
        self.eps = 1.0
        self.rng = np.random.default_rng(seed)

    @torch.no_grad()
    def __call__(self, obs: np.ndarray, info: Any) -> np.ndarray:
        return self.q(torch.as_tensor(obs, dtype=torch.float32)).argmax(dim=1).numpy()

    def exploration_noise(self, act: np.ndarray, obs: np.ndarray) -> np.ndarray:
        explore = self.rng.random(len(act)) < self.eps
        if explore.any():
            act = act.copy()
            act[explore] = self.rng.integers(self.n_actions, size=int(explore.sum()))
        return act


class Learner:
    """Double DQN updates from a prioritized vector buffer, with n-step targets."""

    def __init__(self, q: QNet, buffer: PrioritizedVectorReplayBuffer, args: argparse.Namespace):
        self.q = q
        self.target = copy.deepcopy(q)
        self.target.requires_grad_(False)
        self.opt = torch.optim.Adam(q.parameters(), lr=args.lr, fused=True)
        self.buffer = buffer
        self.gamma = args.gamma
        self.n_step = args.n_step
        self.batch_size = args.batch_size
        self.target_update = args.target_update
        self.depth = args.prefetch
        if self.depth < 0:
            raise ValueError(f"--prefetch must be >= 0, got {self.depth}")
        self.updates = 0
        self._batches: Prefetcher | None = None
        self._timeout: float | None = None

    def sample(self, timeout: float | None = None) -> tuple[Batch, np.ndarray]:
        """The next n-step batch: prepared ahead by the prefetcher, or drawn now."""
        if self.depth == 0:
            return self.buffer.sample_nstep(
                self.batch_size, self.n_step, self.gamma, timeout=timeout
            )
        if self._batches is None or timeout != self._timeout:
            self.close()  # a prefetcher's timeout is fixed: a new one for a new timeout
            self._timeout = timeout
            self._batches = self.buffer.prefetch(
                self.batch_size,
                self.depth,
                method="sample_nstep",
                n_step=self.n_step,
                gamma=self.gamma,
                timeout=timeout,
            )
        return next(self._batches)

    def close(self) -> None:
        """Stop the prefetcher's thread (before the buffer is closed)."""
        if self._batches is not None:
            self._batches.close()
            self._batches = None

    def update(self, timeout: float | None = None) -> float:
        """One gradient step; ``timeout``: how long a rate-limited buffer may hold the sample
        back (then ``TimeoutError``, nothing done; ``apex_cartpole.py`` uses it)."""
        # n-step returns come from the buffer: the window stays in its episode, and
        # bootstrap_discount is 0 after a termination (gamma**m otherwise). A prefetched
        # batch was drawn up to --prefetch updates ago (priorities and beta of then).
        batch, idx = self.sample(timeout)
        obs = torch.as_tensor(batch.obs, dtype=torch.float32)
        act = torch.as_tensor(batch.act, dtype=torch.int64)
        obs_next = torch.as_tensor(batch.obs_next, dtype=torch.float32)  # to bootstrap from
        with torch.no_grad():
            best = self.q(obs_next).argmax(dim=1, keepdim=True)  # double DQN: online picks
            q_next = self.target(obs_next).gather(1, best).squeeze(1)  # target evaluates
            y = (
                torch.as_tensor(batch.returns, dtype=torch.float32)
                + torch.as_tensor(batch.bootstrap_discount, dtype=torch.float32) * q_next
            )
        q = self.q(obs).gather(1, act.unsqueeze(1)).squeeze(1)
        td = y - q
        weight = torch.as_tensor(batch.weight, dtype=torch.float32)
        loss = (weight * nn.functional.smooth_l1_loss(q, y, reduction="none")).mean()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.q.parameters(), 10.0)
        self.opt.step()
        self.buffer.update_weight(idx, td.detach().abs().numpy())
        self.updates += 1
        if self.updates % self.target_update == 0:
            self.target.load_state_dict(self.q.state_dict())
        return float(loss.detach())


def evaluate(collector: Collector, episodes: int, seed: int) -> CollectStats:
    collector.reset(reset_buffer=True, seed=seed)
    return collector.collect(n_episode=episodes)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    start = time.perf_counter()

    train_envs = gym.make_vec("CartPole-v1", num_envs=args.envs, vectorization_mode="sync")
    eval_envs = gym.make_vec("CartPole-v1", num_envs=args.eval_envs, vectorization_mode="sync")
    action_space = train_envs.single_action_space
    assert isinstance(action_space, gym.spaces.Discrete)
    obs_dim = gym.spaces.flatdim(train_envs.single_observation_space)
    n_actions = int(action_space.n)

    q = QNet(obs_dim, n_actions, args.hidden)
    policy = DQNPolicy(q, n_actions, args.seed)
    buffer = PrioritizedVectorReplayBuffer(
        args.buffer_size, args.envs, alpha=args.alpha, beta=args.beta, random_seed=args.seed
    )
    learner = Learner(q, buffer, args)
    train = Collector(policy, train_envs, buffer, exploration_noise=True)
    # Evaluation episodes only feed the statistics; a small buffer is enough.
    evaluator = Collector(
        policy, eval_envs, VectorReplayBuffer(args.eval_envs * 500, args.eval_envs)
    )

    try:
        return run(args, train, evaluator, policy, learner, buffer, start)
    finally:
        learner.close()
        train.close()
        evaluator.close()


def run(
    args: argparse.Namespace,
    train: Collector,
    evaluator: Collector,
    policy: DQNPolicy,
    learner: Learner,
    buffer: PrioritizedVectorReplayBuffer,
    start: float,
) -> int:
    """The training loop of :func:`main`: random steps, then rounds of collect and update."""
    train.reset_env(seed=args.seed)
    steps = train.collect(n_step=args.learning_starts, random=True).n_collected_steps
    print(
        f"DQN on CartPole-v1: {args.envs} envs, double DQN, {args.n_step}-step returns, "
        f"prioritized replay (alpha={args.alpha}); {steps} random steps first",
        flush=True,
    )
    recent: list[float] = []
    losses: list[float] = []
    next_eval = args.eval_every
    reached = False
    result = None
    while steps < args.total_steps:
        frac = min(1.0, steps / args.eps_steps)
        policy.eps = args.eps_start + frac * (args.eps_end - args.eps_start)
        buffer.set_beta(args.beta + (1.0 - args.beta) * min(1.0, steps / args.total_steps))
        stats = train.collect(n_step=args.collect_steps)
        steps += stats.n_collected_steps
        recent.extend(stats.returns.tolist())
        for _ in range(args.updates):
            losses.append(learner.update())
        if steps >= next_eval or steps >= args.total_steps:
            next_eval += args.eval_every
            result = evaluate(evaluator, args.eval_episodes, seed=10_000 + steps)
            train_ret = float(np.mean(recent[-20:])) if recent else float("nan")
            print(
                f"step {steps:7d} | {time.perf_counter() - start:6.1f} s | eps {policy.eps:.3f} "
                f"| loss {np.mean(losses[-200:]):7.4f} | train return {train_ret:6.1f} "
                f"| eval return {result.returns_mean:6.1f} ± {result.returns_std:5.1f} "
                f"({result.n_collected_episodes} episodes)",
                flush=True,
            )
            if result.returns_mean >= args.target:
                reached = True
                break
    elapsed = time.perf_counter() - start
    if result is None:
        result = evaluate(evaluator, args.eval_episodes, seed=10_000 + steps)
    confirm = evaluate(evaluator, args.eval_episodes, seed=20_000 + steps)
    status = "reached" if reached else "did not reach"
    print(
        f"{status} the target {args.target:g}: eval return {result.returns_mean:.1f} after "
        f"{steps} steps, {learner.updates} updates, {elapsed:.1f} s; confirmation on fresh "
        f"seeds: {confirm.returns_mean:.1f} ± {confirm.returns_std:.1f} "
        f"over {confirm.n_collected_episodes} episodes",
        flush=True,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
