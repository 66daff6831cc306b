"""Ape-X on CartPole-v1: actor processes fill one shared prioritized buffer, one learner trains.

Distributed prioritized experience replay (Horgan et al., 2018) on one machine:

- ``--actors`` processes each step ``--envs-per-actor`` CartPole environments
  with a CPU copy of the Q-network, epsilon-greedy at a rate of their own,
  ``eps_i = eps_base ** (1 + eps_alpha * i / (N - 1))`` (Ape-X's schedule:
  0.4 for actor 0 down to 0.4 ** 8 for the last), and add their transitions to
  lanes of their own of ONE :class:`~replaybuf.PrioritizedVectorReplayBuffer`
  built with ``storage="shared"`` (it lives in ``/dev/shm``; the buffer object
  passed to a process re-attaches there). One add per step of all its
  environments: every call takes the buffer's cross-process lock, so 16
  environments per actor make 16 times fewer calls than one;
- the learner (this process) samples it with ``buffer.prefetch(...,
  method="sample_nstep")`` (3-step returns, ``--prefetch`` batches prepared
  ahead in a thread while it trains), takes double-DQN steps (the learner of
  ``dqn_cartpole.py``), sets
  the priorities with ``buffer.update_weight``, and publishes its weights to a
  shared array that the actors copy every ``--sync-every`` of their steps;
- a :class:`~replaybuf.SampleToInsertRatio` rate limiter holds
  ``--samples-per-insert`` sampled rows per added row: actors wait for the
  learner instead of flooding the buffer (``--samples-per-insert 0``: no limit,
  actors run as fast as they can).

It stops, as ``dqn_cartpole.py`` does, when the mean greedy return over
``--eval-episodes`` episodes reaches ``--target``, then confirms on fresh seeds.
Whatever ends the run (the target, an error, a dead actor, Ctrl-C), the actors
are stopped and joined and the buffer is closed, so ``/dev/shm`` is left clean.

Run it with::

    pip install "replaybuf[torch,gym]"
    python examples/apex_cartpole.py          # 2 actors + the learner: 3 processes

The defaults suit a 2-core machine (the one its README figures come from): the
learner's updates take most of one core, the actors share the other. A tiny
smoke run: ``--total-steps 3000 --learning-starts 500 --eval-every 1000
--eval-episodes 2 --eval-envs 2``.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import math
import multiprocessing as mp
import signal
import sys
import time
from collections import deque
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch.nn.utils import parameters_to_vector, vector_to_parameters

from dqn_cartpole import DQNPolicy, Learner, QNet, evaluate  # the single-process example
from replaybuf import Batch, PrioritizedVectorReplayBuffer, SampleToInsertRatio, VectorReplayBuffer
from replaybuf.collector import Collector

ENV_ID = "CartPole-v1"


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--actors", type=int, default=2, help="actor processes")
    p.add_argument("--envs-per-actor", type=int, default=16, help="environments of each actor")
    p.add_argument("--total-steps", type=int, default=300_000, help="environment steps at most")
    p.add_argument("--eval-envs", type=int, default=10, help="evaluation environments")
    p.add_argument("--eval-episodes", type=int, default=20, help="episodes per evaluation")
    p.add_argument("--eval-every", type=int, default=5_000, help="env steps between evaluations")
    p.add_argument("--target", type=float, default=475.0, help="stop at this mean eval return")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--n-step", type=int, default=3, help="steps of the n-step return")
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--buffer-size", type=int, default=100_000)
    p.add_argument("--alpha", type=float, default=0.6, help="prioritization exponent")
    p.add_argument("--beta", type=float, default=0.4, help="initial importance exponent (to 1)")
    p.add_argument("--hidden", type=int, default=128, help="width of the two hidden layers")
    p.add_argument("--learning-starts", type=int, default=2_000, help="stored steps first")
    p.add_argument("--target-update", type=int, default=500, help="updates per target sync")
    p.add_argument(
        "--samples-per-insert",
        type=float,
        default=32.0,
        help="sampled rows per added row the rate limiter holds (0: no limiter)",
    )
    p.add_argument(
        "--prefetch",
        type=int,
        default=2,
        help="batches the learner keeps prepared in a thread (0: plain sample_nstep calls)",
    )
    p.add_argument("--eps-base", type=float, default=0.4, help="Ape-X's epsilon base")
    p.add_argument("--eps-alpha", type=float, default=7.0, help="Ape-X's epsilon exponent")
    p.add_argument("--publish-every", type=int, default=10, help="updates between publishes")
    p.add_argument("--sync-every", type=int, default=25, help="actor steps between weight copies")
    p.add_argument(
        "--start-method",
        choices=("fork", "spawn", "forkserver"),
        # fork starts an actor in milliseconds (spawn re-imports torch: seconds); it is
        # safe here since nothing has started threads yet (the learner's prefetch thread
        # starts after the actors). Elsewhere fork is not.
        default="fork" if sys.platform == "linux" else "spawn",
        help="how actor processes start",
    )
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads per process")
    args = p.parse_args(argv)
    for name in ("actors", "envs_per_actor", "eval_envs", "eval_episodes", "eval_every"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    for name in ("batch_size", "learning_starts", "publish_every", "sync_every"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.buffer_size < max(args.learning_starts, args.actors * args.envs_per_actor):
        p.error("--buffer-size must hold --learning-starts and a slot for every environment")
    if not args.samples_per_insert >= 0:
        p.error(f"--samples-per-insert must be >= 0, got {args.samples_per_insert}")
    if args.prefetch < 0:
        p.error(f"--prefetch must be >= 0, got {args.prefetch}")
    return args


def actor_epsilons(n: int, base: float = 0.4, alpha: float = 7.0) -> list[float]:
    """Ape-X's exploration rates: ``base ** (1 + alpha * i / (n - 1))`` for actor ``i``.

    Examples
    --------
    >>> [round(e, 4) for e in actor_epsilons(3)]
    [0.4, 0.0162, 0.0007]
    >>> actor_epsilons(1)
    [0.4]
    """
    if n == 1:
        return [base]
    return [base ** (1 + alpha * i / (n - 1)) for i in range(n)]


class SharedWeights:
    """A network's parameters as one float32 array in shared memory, under a seqlock.

    The learner publishes (the one writer); actors fetch a copy when the version
    moved. The version is odd while a publish is under way, and a
    reader that sees it change during its copy drops the copy: no lock, so no
    process can leave one held by dying.
    """

    def __init__(self, ctx: Any, size: int) -> None:
        self.data = ctx.RawArray(ctypes.c_float, size)
        self.version = ctx.RawValue(ctypes.c_int64, 0)

    def publish(self, net: torch.nn.Module) -> None:
        flat = parameters_to_vector(net.parameters()).detach().numpy()
        self.version.value += 1
        np.frombuffer(self.data, dtype=np.float32)[:] = flat
        self.version.value += 1

    def fetch(self, net: torch.nn.Module, seen: int) -> int:
        """Load the published weights into ``net`` if newer than ``seen``; the version held."""
        version = self.version.value
        if version == seen or version % 2:
            return seen
        flat = np.frombuffer(self.data, dtype=np.float32).copy()
        if self.version.value != version:
            return seen  # torn by a publish; the next fetch gets it
        with torch.no_grad():
            vector_to_parameters(torch.from_numpy(flat), net.parameters())
        return version


class Progress:
    """What the actors and the learner tell each other, in shared memory: each actor's
    environment steps and recent training return, and the learner's stop flag.

    Plain shared values, one writer each and no lock: an actor killed at any moment
    cannot leave a lock held (as it could that of a ``multiprocessing.Event``).
    """

    def __init__(self, ctx: Any, actors: int) -> None:
        self.steps = ctx.RawArray(ctypes.c_int64, actors)
        self.returns = ctx.RawArray(ctypes.c_double, [math.nan] * actors)
        self.stop = ctx.RawValue(ctypes.c_bool, False)

    def total_steps(self) -> int:
        return int(sum(self.steps))

    def train_return(self) -> float:
        known = [r for r in self.returns if not math.isnan(r)]
        return float(np.mean(known)) if known else math.nan


def run_actor(
    index: int,
    args: argparse.Namespace,
    buffer: PrioritizedVectorReplayBuffer,
    weights: SharedWeights,
    progress: Progress,
) -> None:
    """Actor ``index``: step its environments into its lanes until told to stop (or orphaned)."""
    parent = mp.parent_process()  # its sentinel tells when the learner is gone
    torch.set_num_threads(args.threads)
    eps = actor_epsilons(args.actors, args.eps_base, args.eps_alpha)[index]
    n = args.envs_per_actor
    lanes = list(range(index * n, (index + 1) * n))
    first_seed = args.seed * 10_000 + index * n
    envs = [gym.make(ENV_ID) for _ in lanes]
    try:
        space = envs[0].action_space
        assert isinstance(space, gym.spaces.Discrete)
        obs_dim = gym.spaces.flatdim(envs[0].observation_space)
        q = QNet(obs_dim, int(space.n), args.hidden)
        version = weights.fetch(q, -1)
        policy = DQNPolicy(q, int(space.n), seed=first_seed)
        policy.eps = eps
        obs = np.stack([env.reset(seed=first_seed + j)[0] for j, env in enumerate(envs)])
        running = np.zeros(n)
        finished: deque[float] = deque(maxlen=20)
        limited = buffer.rate_limiter is not None
        t = 0
        while not progress.stop.value:
            if t % args.sync_every == 0:
                if not learner_alive(parent):
                    return  # the learner is gone
                version = weights.fetch(q, version)
            act = policy.exploration_noise(policy(obs, {}), obs)
            obs_next = np.empty_like(obs)
            rew, term, trunc = np.empty(n), np.empty(n, bool), np.empty(n, bool)
            following = np.empty_like(obs)
            for j, env in enumerate(envs):
                o, r, te, tr, _ = env.step(int(act[j]))
                obs_next[j], rew[j], term[j], trunc[j] = o, r, te, tr
                running[j] += r
                if te or tr:
                    finished.append(running[j])
                    running[j] = 0.0
                    o, _ = env.reset()
                following[j] = o
            batch = Batch(
                obs=obs, act=act, rew=rew, terminated=term, truncated=trunc, obs_next=obs_next
            )
            if limited:
                if not add_when_allowed(buffer, batch, lanes, progress, parent):
                    return
            else:
                buffer.add(batch, buffer_ids=lanes)
            progress.steps[index] += n
            if finished:
                progress.returns[index] = float(np.mean(finished))
            obs = following
            t += 1
    finally:
        for env in envs:
            env.close()
        buffer.close()


def learner_alive(parent: Any) -> bool:
    """Whether the process that started this actor still runs (None: not started as one)."""
    return parent is None or parent.is_alive()


def add_when_allowed(
    buffer: PrioritizedVectorReplayBuffer,
    batch: Batch,
    lanes: list[int],
    progress: Progress,
    parent: Any,
) -> bool:
    """Add once the rate limiter allows it; False if told to stop (or orphaned) meanwhile."""
    while True:
        try:
            buffer.add(batch, buffer_ids=lanes, timeout=0.5)
            return True
        except TimeoutError:
            if progress.stop.value or not learner_alive(parent):
                return False


@contextlib.contextmanager
def sigint_ignored() -> Iterator[None]:
    """Ignore Ctrl-C while actors start: they inherit it (spawn and fork alike), so the
    learner alone handles it and stops them in order."""
    try:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    except ValueError:  # not the main thread: nothing to inherit
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def start_actors(
    ctx: Any,
    args: argparse.Namespace,
    buffer: PrioritizedVectorReplayBuffer,
    weights: SharedWeights,
    progress: Progress,
) -> list[Any]:
    procs = []
    with sigint_ignored():
        for i in range(args.actors):
            proc = ctx.Process(
                target=run_actor,
                args=(i, args, buffer, weights, progress),
                name=f"apex-actor-{i}",
                daemon=True,  # a backstop: multiprocessing ends daemons at exit
            )
            proc.start()
            procs.append(proc)
    return procs


def stop_actors(procs: list[Any], progress: Progress, wait: float = 10.0) -> None:
    """Ask the actors to stop, then terminate and kill what is still running."""
    progress.stop.value = True
    deadline = time.monotonic() + wait
    for proc in procs:
        proc.join(max(0.0, deadline - time.monotonic()))
    for proc in procs:
        if proc.is_alive():
            proc.terminate()
            proc.join(2.0)
        if proc.is_alive():
            proc.kill()
            proc.join()


def check_actors(procs: list[Any]) -> None:
    for proc in procs:
        if proc.exitcode is not None:
            raise RuntimeError(f"{proc.name} (pid {proc.pid}) exited with code {proc.exitcode}")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    start = time.perf_counter()
    ctx = mp.get_context(args.start_method)

    eval_envs = gym.make_vec(ENV_ID, num_envs=args.eval_envs, vectorization_mode="sync")
    space = eval_envs.single_action_space
    assert isinstance(space, gym.spaces.Discrete)
    obs_dim = gym.spaces.flatdim(eval_envs.single_observation_space)
    n_actions = int(space.n)
    q = QNet(obs_dim, n_actions, args.hidden)
    greedy = DQNPolicy(q, n_actions, args.seed)
    evaluator = Collector(
        greedy, eval_envs, VectorReplayBuffer(args.eval_envs * 500, args.eval_envs)
    )

    limiter = None
    if args.samples_per_insert > 0:
        spi = args.samples_per_insert
        # Slack of a few learner batches and actor steps each way (Reverb's error_buffer).
        slack = max(2 * max(1.0, spi), 4 * args.batch_size + spi * 4 * args.envs_per_actor)
        limiter = SampleToInsertRatio(spi, args.learning_starts, error_buffer=slack)
    lanes = args.actors * args.envs_per_actor
    procs: list[Any] = []
    learner: Learner | None = None
    progress = Progress(ctx, args.actors)
    buffer = PrioritizedVectorReplayBuffer(
        args.buffer_size,
        lanes,
        alpha=args.alpha,
        beta=args.beta,
        random_seed=args.seed,
        storage="shared",
        rate_limiter=limiter,
    )
    try:
        weights = SharedWeights(ctx, sum(p.numel() for p in q.parameters()))
        weights.publish(q)
        epsilons = actor_epsilons(args.actors, args.eps_base, args.eps_alpha)
        procs = start_actors(ctx, args, buffer, weights, progress)
        learner = Learner(q, buffer, args)  # after the actors: its first optimizer takes seconds
        print(
            f"Ape-X on {ENV_ID}: {args.actors} actor processes (pids "
            f"{' '.join(str(p.pid) for p in procs)}) x {args.envs_per_actor} envs, epsilons "
            f"{' '.join(f'{e:.4g}' for e in epsilons)}; shared buffer in {buffer.path}; "
            f"double DQN, {args.n_step}-step returns, "
            + (f"{args.samples_per_insert:g} samples per insert" if limiter else "no rate limit"),
            flush=True,
        )
        while len(buffer) < args.learning_starts:
            check_actors(procs)
            time.sleep(0.02)
        print(
            f"{len(buffer)} transitions stored after {time.perf_counter() - start:.1f} s; "
            "the learner starts",
            flush=True,
        )

        losses: deque[float] = deque(maxlen=200)
        best, result, reached = -math.inf, None, False
        next_eval = args.eval_every
        steps = progress.total_steps()
        training_began, evaluating = time.perf_counter(), 0.0
        while steps < args.total_steps:
            if learner.updates % 50 == 0:
                check_actors(procs)
                buffer.set_beta(args.beta + (1 - args.beta) * min(1.0, steps / args.total_steps))
            try:
                # Held back by the limiter until the actors have added enough; a timeout
                # lets the loop look at the actors meanwhile (a dead one would never add).
                losses.append(learner.update(timeout=0.1 if limiter else None))
            except TimeoutError:
                check_actors(procs)
                steps = progress.total_steps()
                continue
            if learner.updates % args.publish_every == 0:
                weights.publish(q)
            steps = progress.total_steps()
            if steps >= next_eval:
                next_eval = steps + args.eval_every
                now = time.perf_counter()
                result = evaluate(evaluator, args.eval_episodes, seed=10_000 + steps)
                evaluating += time.perf_counter() - now
                best = max(best, result.returns_mean)
                print(
                    f"step {steps:7d} | {time.perf_counter() - start:6.1f} s | updates "
                    f"{learner.updates:6d} | loss {np.mean(losses):7.4f} | train return "
                    f"{progress.train_return():6.1f} | eval return {result.returns_mean:6.1f} "
                    f"± {result.returns_std:5.1f} ({result.n_collected_episodes} episodes)",
                    flush=True,
                )
                if result.returns_mean >= args.target:
                    reached = True
                    break
        elapsed = time.perf_counter() - start
        training = time.perf_counter() - training_began - evaluating
        stop_actors(procs, progress)
        if result is None:
            result = evaluate(evaluator, args.eval_episodes, seed=10_000 + steps)
            best = max(best, result.returns_mean)
        confirm = evaluate(evaluator, args.eval_episodes, seed=20_000 + steps)
        status = "reached" if reached else "did not reach"
        print(
            f"{status} the target {args.target:g}: eval return {result.returns_mean:.1f} "
            f"(best {best:.1f}) after {steps} steps, {learner.updates} updates, {elapsed:.1f} s; "
            f"confirmation on fresh seeds: {confirm.returns_mean:.1f} ± {confirm.returns_std:.1f} "
            f"over {confirm.n_collected_episodes} episodes",
            flush=True,
        )
        line = f"learner: {training:.1f} s training, {evaluating:.1f} s evaluating"
        if limiter is not None:
            held = limiter.stats()
            line += (
                f"; the limiter held the learner back {held['sample_wait_seconds']:.1f} s, "
                f"the actors {held['insert_wait_seconds']:.1f} s in all"
            )
        print(line, flush=True)
    finally:
        if learner is not None:
            learner.close()  # its thread reads the buffer: stopped before the buffer closes
        stop_actors(procs, progress)
        buffer.close()
        evaluator.close()
    return 0


def _terminated(signum: int, frame: Any) -> None:
    raise SystemExit(128 + signum)  # unwinds through main's clean-up


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, _terminated)
    try:
        raise SystemExit(main())
    except KeyboardInterrupt:
        print("interrupted: actors stopped, buffer closed", file=sys.stderr, flush=True)
        raise SystemExit(130) from None
