"""Recurrent DQN with burn-in on CartPole without velocities (a partially observable task).

The agent sees only the cart position and the pole angle: the velocities it
needs must be inferred from how those change, so a feed-forward Q-network
cannot act well and a recurrent one (a GRU) must remember. Training follows
R2D2 (Kapturowski et al., 2019) on a small scale:

- actors step ``--envs`` environments and write one lane each of a
  :class:`~replaybuf.PrioritizedVectorReplayBuffer`;
- the learner draws sequences with ``buffer.sample_sequences(batch, length,
  burn_in=...)``: they never cross an episode start, steps past an episode's
  end are masked, and the first ``burn_in`` steps only warm the GRU's state
  (started from zeros) before the loss counts;
- double-DQN targets within the sequence; the TD errors of shape
  ``(batch, length)`` go back through ``update_weight(starts, td)``, which
  sets each start's priority to ``eta * max|td| + (1 - eta) * mean|td|``.

Run it with::

    pip install "replaybuf[torch,gym]"
    python examples/drqn_cartpole.py          # stops once the evaluation reaches --target

Each evaluation line gives the mean greedy return over ``--eval-episodes``
episodes. A tiny smoke run: ``--total-steps 600 --learning-starts 200
--eval-every 300 --eval-episodes 2``.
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

from replaybuf import Batch, PrioritizedVectorReplayBuffer

VISIBLE = [0, 2]  # cart position, pole angle; the two velocities are hidden
# Their termination thresholds: scaled to [-1, 1], a step's small change of angle is
# a signal the recurrent net can pick up.
SCALE = np.array([2.4, 0.2095], dtype=np.float32)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--envs", type=int, default=8)
    p.add_argument("--total-steps", type=int, default=150_000, help="environment steps, at most")
    p.add_argument("--learning-starts", type=int, default=2_000)
    p.add_argument("--buffer-size", type=int, default=100_000)
    p.add_argument("--batch-size", type=int, default=32, help="sequences per update")
    p.add_argument("--length", type=int, default=30, help="steps per sequence, burn-in included")
    p.add_argument("--burn-in", type=int, default=10)
    p.add_argument("--hidden", type=int, default=32)
    p.add_argument("--lr", type=float, default=5e-4)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--eta", type=float, default=0.9, help="R2D2's priority mix")
    p.add_argument("--alpha", type=float, default=0.6)
    p.add_argument("--beta", type=float, default=0.4)
    p.add_argument("--updates", type=int, default=1, help="updates per step of all envs")
    p.add_argument("--target-update", type=int, default=500, help="updates between syncs")
    p.add_argument("--eps-decay-steps", type=int, default=30_000)
    p.add_argument("--eval-every", type=int, default=5_000)
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--target", type=float, default=475.0)
    p.add_argument("--seed", type=int, default=0)
    return p.parse_args(argv)


class RecurrentQ(nn.Module):
    """obs -> GRU -> Q-values, over sequences ``(batch, time, obs)``."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: int) -> None:
        super().__init__()
        self.encode = nn.Sequential(nn.Linear(obs_dim, hidden), nn.ReLU())
        self.gru = nn.GRU(hidden, hidden, batch_first=True)
        self.head = nn.Linear(hidden, n_actions)
        self.hidden = hidden

    def forward(
        self, obs: torch.Tensor, state: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        out, state = self.gru(self.encode(obs), state)
        return self.head(out), state


def make_env(seed: int) -> gym.Env:
    env = gym.make("CartPole-v1")
    env.reset(seed=seed)
    env.action_space.seed(seed)
    return env


def hide(obs: np.ndarray) -> np.ndarray:
    """What the agent sees of a CartPole observation: position and angle, scaled."""
    return np.asarray(obs, dtype=np.float32)[..., VISIBLE] / SCALE


def net_input(obs: Any, prev_act: Any) -> torch.Tensor:
    """The network's input: the observation and the previous action, one-hot (zeros
    before an episode's first action), as R2D2 feeds it."""
    obs = torch.as_tensor(obs, dtype=torch.float32)
    prev = torch.as_tensor(prev_act, dtype=torch.int64)
    onehot = nn.functional.one_hot(prev.clamp(min=0), 2).to(torch.float32)
    onehot = onehot * (prev >= 0).unsqueeze(-1)
    return torch.cat([obs, onehot], dim=-1)


class Actors:
    """``n`` environments stepped together, each writing its own lane of the buffer."""

    def __init__(self, n: int, q: RecurrentQ, buffer: PrioritizedVectorReplayBuffer, seed: int):
        self.envs = [make_env(seed + i) for i in range(n)]
        self.obs = np.stack([hide(env.reset(seed=seed + i)[0]) for i, env in enumerate(self.envs)])
        self.q, self.buffer = q, buffer
        self.state = torch.zeros(1, n, q.hidden)
        self.prev_act = np.full(n, -1)  # -1: no action yet in this episode
        self.rng = np.random.default_rng(seed)
        self.returns = np.zeros(n)
        self.finished: list[float] = []

    @torch.no_grad()
    def step(self, eps: float) -> None:
        qs, self.state = self.q(net_input(self.obs, self.prev_act)[:, None], self.state)
        act = qs[:, 0].argmax(dim=1).numpy()
        explore = self.rng.random(len(self.envs)) < eps
        act = np.where(explore, self.rng.integers(0, 2, len(self.envs)), act)
        taken = act.copy()
        rows = {k: [] for k in ("obs_next", "rew", "terminated", "truncated")}
        reset_obs = self.obs.copy()
        for i, env in enumerate(self.envs):
            obs, rew, term, trunc, _ = env.step(int(taken[i]))
            rows["obs_next"].append(hide(obs))
            rows["rew"].append(float(rew))
            rows["terminated"].append(bool(term))
            rows["truncated"].append(bool(trunc))
            self.returns[i] += rew
            if term or trunc:
                self.finished.append(self.returns[i])
                self.returns[i] = 0.0
                reset_obs[i] = hide(env.reset()[0])
                self.state[:, i] = 0.0  # a new episode starts from a fresh state
                act[i] = -1
            else:
                reset_obs[i] = hide(obs)
        self.buffer.add(
            Batch(
                obs=self.obs,
                act=taken,
                rew=np.array(rows["rew"]),
                terminated=np.array(rows["terminated"]),
                truncated=np.array(rows["truncated"]),
                obs_next=np.stack(rows["obs_next"]),
            )
        )
        self.obs = reset_obs
        self.prev_act = act


class Learner:
    """Double DQN over sequences, with burn-in and R2D2 priorities."""

    def __init__(
        self, q: RecurrentQ, buffer: PrioritizedVectorReplayBuffer, args: argparse.Namespace
    ):
        self.q, self.buffer, self.args = q, buffer, args
        self.target = copy.deepcopy(q).requires_grad_(False)
        self.opt = torch.optim.Adam(q.parameters(), lr=args.lr)
        self.updates = 0

    def update(self) -> float:
        a = self.args
        seq, starts = self.buffer.sample_sequences(a.batch_size, a.length, burn_in=a.burn_in)
        # Inputs o_0 .. o_L: the sequence's observations, then the last step's obs_next. Where
        # an episode ends inside the sequence, obs_next of that step is its true final
        # observation, which is the input the bootstrap needs at the next position.
        obs = np.concatenate([seq.obs[:, :1], seq.obs_next], axis=1)
        act = torch.as_tensor(seq.act, dtype=torch.int64)
        # The previous action of step 0 is unknown here (-1), as at an episode start.
        prev = np.concatenate([np.full((len(starts), 1), -1), seq.act], axis=1)
        inputs = net_input(obs, prev)
        rew = torch.as_tensor(seq.rew, dtype=torch.float32)
        live = torch.as_tensor(~seq.terminated, dtype=torch.float32)
        train = torch.as_tensor(seq.mask & ~seq.burn_in, dtype=torch.float32)
        b = a.burn_in
        with torch.no_grad():
            _, warm = self.q(inputs[:, :b]) if b else (None, None)
            target_q, _ = self.target(inputs)
        q_rest, _ = self.q(inputs[:, b:], warm)  # gradients flow after the burn-in only
        with torch.no_grad():
            best = q_rest[:, 1:].argmax(dim=2, keepdim=True)  # online net picks, target evaluates
            q_next = target_q[:, b + 1 :].gather(2, best).squeeze(2)
            y = rew[:, b:] + a.gamma * live[:, b:] * q_next
        q_taken = q_rest[:, :-1].gather(2, act[:, b:, None]).squeeze(2)
        td = y - q_taken
        weight = torch.as_tensor(seq.weight, dtype=torch.float32)[:, None]
        per_step = nn.functional.smooth_l1_loss(q_taken, y, reduction="none")
        loss = (weight * per_step * train[:, b:]).sum() / train[:, b:].sum().clamp(min=1.0)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.q.parameters(), 10.0)
        self.opt.step()
        size = td.detach().abs() * train[:, b:]
        errors = np.zeros((len(starts), a.length))
        errors[:, b:] = size.numpy()
        # Burn-in steps have no TD error of their own: give them the row's mean, which
        # leaves the sequence's max and mean (over the steps trained on) as they are.
        errors[:, :b] = (size.sum(1) / train[:, b:].sum(1).clamp(min=1.0)).numpy()[:, None]
        self.buffer.update_weight(starts, errors, eta=a.eta)
        self.updates += 1
        if self.updates % a.target_update == 0:
            self.target.load_state_dict(self.q.state_dict())
        return float(loss.detach())


@torch.no_grad()
def evaluate(q: RecurrentQ, episodes: int, seed: int) -> float:
    """Mean greedy return over ``episodes`` fresh episodes."""
    total = 0.0
    for k in range(episodes):
        env = make_env(seed + k)
        obs, _ = env.reset(seed=seed + k)
        state, done, ret, prev = None, False, 0.0, -1
        while not done:
            qs, state = q(net_input(hide(obs)[None], [prev])[:, None], state)
            prev = int(qs[0, 0].argmax())
            obs, rew, term, trunc, _ = env.step(prev)
            ret += float(rew)
            done = term or trunc
        total += ret
    return total / episodes


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.manual_seed(args.seed)
    torch.set_num_threads(1)  # small networks: threads cost more than they give
    q = RecurrentQ(len(VISIBLE) + 2, 2, args.hidden)
    buffer = PrioritizedVectorReplayBuffer(
        args.buffer_size, args.envs, alpha=args.alpha, beta=args.beta, random_seed=args.seed
    )
    actors = Actors(args.envs, q, buffer, args.seed)
    learner = Learner(q, buffer, args)
    print(
        f"DRQN on CartPole-v1 without velocities (sees {VISIBLE}): {args.envs} envs, GRU "
        f"{args.hidden}, sequences of {args.length} with burn-in {args.burn_in}, R2D2 priorities"
    )
    start = time.perf_counter()
    steps, best = 0, 0.0
    next_eval = args.eval_every
    while steps < args.total_steps:
        eps = max(0.05, 1.0 - steps / args.eps_decay_steps)
        actors.step(eps if steps >= args.learning_starts else 1.0)
        steps += args.envs
        if steps >= args.learning_starts:
            for _ in range(args.updates):
                learner.update()
        if steps >= next_eval:
            next_eval += args.eval_every
            score = evaluate(q, args.eval_episodes, seed=10_000 + steps)
            best = max(best, score)
            recent = np.mean(actors.finished[-20:]) if actors.finished else 0.0
            print(
                f"step {steps:>7}  eval return {score:6.1f}  train return {recent:6.1f}  "
                f"eps {eps:.2f}  updates {learner.updates}  {time.perf_counter() - start:5.0f} s",
                flush=True,
            )
            if score >= args.target:
                break
    elapsed = time.perf_counter() - start
    print(f"best eval return {best:.1f} after {steps} steps in {elapsed:.0f} s")
    if best >= args.target:  # confirm on episodes it has not been evaluated on
        confirm = evaluate(q, 2 * args.eval_episodes, seed=99_000)
        print(f"confirmation: eval return {confirm:.1f} over {2 * args.eval_episodes} episodes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
