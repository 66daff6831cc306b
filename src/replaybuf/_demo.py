"""``replaybuf demo``: collect CartPole into prioritized replay, sample, save, load, check.

The quick start's main job in one command: a :class:`~replaybuf.collector.Collector`
steps ``--envs`` CartPole-v1 environments (a ``SyncVectorEnv``, random
actions) into a :class:`~replaybuf.PrioritizedVectorReplayBuffer`, then a few
hundred rounds of ``sample`` + ``update_weight`` stand in for a learner, the
buffer is saved to HDF5 (``--out``, default ``replaybuf-demo.h5`` in the
working folder), loaded back and compared with the original; the last line
is the ``replaybuf inspect`` command that opens the file.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys
import time
from typing import Any

import numpy as np

from replaybuf._inspect import _size, find_episodes


class _TimedAdd:
    """Wraps a buffer's ``add`` to time the calls the collector makes (buffer time only)."""

    def __init__(self, add: Any) -> None:
        self.add = add
        self.seconds = 0.0
        self.calls = 0
        self.rows = 0

    def __call__(self, batch: Any, buffer_ids: Any = None, *, timeout: Any = None) -> Any:
        start = time.perf_counter()
        out = self.add(batch, buffer_ids=buffer_ids, timeout=timeout)
        self.seconds += time.perf_counter() - start
        self.calls += 1
        self.rows += len(out[0])
        return out


def _check_same(orig: Any, loaded: Any) -> list[str]:
    """Differences between a buffer and its reloaded copy (empty when they agree)."""
    problems = []
    if type(loaded) is not type(orig):
        problems.append(f"class {type(loaded).__name__} != {type(orig).__name__}")
    if len(loaded) != len(orig) or loaded.maxsize != orig.maxsize:
        problems.append(f"size {len(loaded)}/{loaded.maxsize} != {len(orig)}/{orig.maxsize}")
    if not np.array_equal(loaded.subbuffer_edges, orig.subbuffer_edges):
        problems.append("lane edges differ")
    for key in ("obs", "act", "rew", "terminated", "truncated", "done", "obs_next"):
        if not np.array_equal(getattr(loaded, key), getattr(orig, key)):
            problems.append(f"column {key} differs")
    if not np.array_equal(orig.unfinished_index(), loaded.unfinished_index()):
        problems.append("unfinished episodes differ")
    every = np.arange(orig.maxsize)
    if not np.allclose(loaded.weight[every], orig.weight[every]):
        problems.append("priorities differ")
    # The sampler state travels too: both must now draw the same slots.
    if not np.array_equal(loaded.sample(64)[1], orig.sample(64)[1]):
        problems.append("the reloaded buffer samples different slots")
    return problems


def _warm_up(envs: Any, num: int) -> float:
    """Run every kernel once on a throwaway buffer; returns the seconds it took.

    numba compiles the buffer's kernels on first use (and caches them on disk
    where it can), so the first run of a fresh install would otherwise time
    the compiler instead of the buffer.
    """
    from replaybuf import PrioritizedVectorReplayBuffer
    from replaybuf.collector import Collector

    start = time.perf_counter()
    scratch = PrioritizedVectorReplayBuffer(8 * num, num, alpha=0.6, beta=0.4)
    Collector(None, envs, scratch).collect(n_step=4 * num)
    _, idx = scratch.sample(8)
    scratch.update_weight(idx, np.ones(len(idx)))
    scratch.next(idx)
    return time.perf_counter() - start


def run(args: argparse.Namespace) -> int:
    """Run the demo; returns the exit status (0 when the reloaded buffer checks out)."""
    try:
        import gymnasium as gym
    except ImportError:
        print(
            'replaybuf demo: error: needs gymnasium: pip install "replaybuf[gym]"', file=sys.stderr
        )
        return 1
    from replaybuf import PrioritizedVectorReplayBuffer
    from replaybuf.collector import Collector

    progress = not args.no_progress
    if progress:
        try:
            import tqdm  # noqa: F401
        except ImportError:
            progress = False
    size = args.buffer_size or args.steps + args.steps // 4 + args.envs
    started = time.perf_counter()
    envs = gym.make_vec("CartPole-v1", num_envs=args.envs, vectorization_mode="sync")
    warmup = _warm_up(envs, args.envs)
    buf = PrioritizedVectorReplayBuffer(size, args.envs, alpha=0.6, beta=0.4, random_seed=args.seed)
    collector = Collector(None, envs, buf)
    collector.reset_env(seed=args.seed)
    print(
        f"replaybuf demo: CartPole-v1 x {args.envs} (SyncVectorEnv, random actions, "
        f"seed {args.seed}) -> PrioritizedVectorReplayBuffer(total_size={size}, "
        f"buffer_num={args.envs}, alpha=0.6, beta=0.4)",
        flush=True,
    )
    timed = _TimedAdd(buf.add)
    buf.add = timed  # type: ignore[method-assign]  # shadows the method while we time it
    try:
        stats = collector.collect(n_step=args.steps, progress=progress)
    finally:
        del buf.add
    collector.close()

    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    for r in range(args.rounds):
        buf.set_beta(0.4 + 0.6 * r / max(1, args.rounds - 1))
        batch, idx = buf.sample(args.batch_size)
        td = np.abs(batch.rew - 1.0 + 0.5 * rng.standard_normal(len(idx)))  # a learner's TD errors
        buf.update_weight(idx, td)
    sample_time = time.perf_counter() - t0

    path = args.out
    t0 = time.perf_counter()
    try:
        buf.save_hdf5(path, compression=args.compression)
    except OSError as exc:
        print(f"replaybuf demo: error: cannot write {path}: {exc}", file=sys.stderr)
        return 2
    save_time = time.perf_counter() - t0
    file_size = os.path.getsize(path)
    t0 = time.perf_counter()
    loaded = type(buf).load_hdf5(path)
    load_time = time.perf_counter() - t0
    problems = _check_same(buf, loaded)
    from_file = find_episodes(loaded)

    rows = stats.n_collected_steps
    lines = [
        f"collected      {rows} transitions, {stats.n_collected_episodes} episodes in "
        f"{stats.collect_time:.2f} s ({stats.steps_per_s:,.0f} steps/s, environments included)",
        f"returns        {stats.returns_mean:.1f} ± {stats.returns_std:.1f} "
        f"(min {stats.returns.min():.0f}, max {stats.returns.max():.0f})"
        if stats.n_collected_episodes
        else "returns        n/a (no episode ended)",
        f"lengths        {stats.lens_mean:.1f} ± {stats.lens_std:.1f}",
        f"buffer add     {timed.calls} calls of up to {args.envs} rows: "
        f"{timed.rows / max(timed.seconds, 1e-9):,.0f} rows/s "
        f"({1e6 * timed.seconds / max(timed.calls, 1):.1f} µs per call)",
        f"sample+update  {args.rounds} rounds of {args.batch_size}: "
        f"{args.rounds / max(sample_time, 1e-9):,.0f} rounds/s "
        f"({args.rounds * args.batch_size / max(sample_time, 1e-9):,.0f} transitions/s)",
        f"saved          {path} ({_size(file_size)}, "
        f"{'uncompressed' if args.compression is None else args.compression}) "
        f"in {save_time:.2f} s; loaded in {load_time:.2f} s",
    ]
    if from_file.cut == 0 and from_file.returns.size == stats.n_collected_episodes:
        same = np.allclose(np.sort(from_file.returns), np.sort(stats.returns))
        if not same:
            problems.append("episode returns recomputed from the file differ from the collector's")
    if problems:
        lines.append("check          FAILED: " + "; ".join(problems))
    else:
        lines.append(
            "check          OK: columns, lanes, priorities and sampler state match"
            + (
                ", episode returns recomputed from the file match"
                if from_file.cut == 0 and from_file.returns.size == stats.n_collected_episodes
                else ""
            )
        )
    lines.append(
        f"total          {time.perf_counter() - started:.1f} s "
        f"(of which {warmup:.1f} s warming up the compiled kernels)"
    )
    if not problems:
        lines.append(f"look inside    replaybuf inspect {shlex.quote(path)} --plot")
    print("\n".join(lines))
    return 1 if problems else 0
