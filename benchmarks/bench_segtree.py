"""Benchmark replaybuf's SegmentTree against the reference's, in one process.

Run with an interpreter that has the reference installed (tianshou 2.x)::

    /work/refvenv/bin/python benchmarks/bench_segtree.py [--size 1000000] [--batch 256]

``--src`` names the directory that holds the ``replaybuf`` package (default:
this repository's ``src``).  Both trees are filled with the same random
priorities; the rounds alternate between the two implementations (and flip
their order every round), and each operation keeps its best round.  Every
call gets its own pre-generated input array, because the reference's
``get_prefix_sum_idx`` overwrites its argument.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np


def _per_call_us(fn: Callable[..., Any], args: Sequence[tuple[Any, ...]]) -> float:
    start = time.perf_counter()
    for a in args:
        fn(*a)
    return (time.perf_counter() - start) / len(args) * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--size", type=int, default=1_000_000)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--calls", type=int, default=2000, help="calls per round")
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--src", type=Path, default=Path(__file__).resolve().parent.parent / "src")
    opts = parser.parse_args()
    sys.path.insert(0, str(opts.src))

    from tianshou.data import SegmentTree as RefTree

    from replaybuf import _tree_kernels as kernels
    from replaybuf.core.segtree import SegmentTree

    n, b, calls = opts.size, opts.batch, opts.calls
    rng = np.random.default_rng(opts.seed)
    prio = rng.random(n) + 1e-3
    ours, ref = SegmentTree(n), RefTree(n)
    ours[np.arange(n)] = prio
    ref[np.arange(n)] = prio

    # Same leaves, same float operations: the sums and the searches agree bit for bit.
    assert ours.reduce() == ref.reduce(), (ours.reduce(), ref.reduce())
    probe = rng.random(100_000) * ours.reduce()
    assert np.array_equal(ours.get_prefix_sum_idx(probe), ref.get_prefix_sum_idx(probe.copy()))

    def search_args() -> list[tuple[np.ndarray]]:
        # The set rounds move the totals (differently in each tree): stay below both.
        top = min(ours.reduce(), ref.reduce()) * (1 - 1e-9)
        return [(rng.random(b) * top,) for _ in range(calls)]

    def set_args() -> list[tuple[np.ndarray, np.ndarray]]:
        return [(rng.integers(0, n, b), rng.random(b) + 1e-3) for _ in range(calls)]

    def uniform_args() -> list[tuple[np.ndarray]]:
        return [(rng.random(b),) for _ in range(calls)]

    def ref_step(u: np.ndarray, idx: np.ndarray, p: np.ndarray) -> None:
        ref.get_prefix_sum_idx(u * ref.reduce())
        ref[idx] = p

    def our_step(u: np.ndarray, idx: np.ndarray, p: np.ndarray) -> None:
        ours.sample_proportional(u)
        ours[idx] = p

    def step_args() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        return [(u, i, p) for (u,), (i, p) in zip(uniform_args(), set_args(), strict=True)]

    out = np.empty(b, np.int64)

    def raw_search(x: np.ndarray) -> None:  # the kernel alone, no Python wrapper
        kernels.search(ours._sum, ours._bound, x, np.inf, 1.0, out)

    def raw_set(idx: np.ndarray, p: np.ndarray) -> None:
        kernels.set_many(ours._sum, ours._min, ours._bound, n, idx, p)

    # (label, reference callable or None, ours, argument factory)
    ops: list[tuple[str, Callable[..., Any] | None, Callable[..., Any], Callable[[], Any]]] = [
        (f"get_prefix_sum_idx({b})", ref.get_prefix_sum_idx, ours.get_prefix_sum_idx, search_args),
        (f"tree[{b} idx] = {b} prio", ref.__setitem__, ours.__setitem__, set_args),
        (f"sample {b} + update {b}", ref_step, our_step, step_args),
        (f"sample_proportional({b})", None, ours.sample_proportional, uniform_args),
        (f"  kernel only: search({b})", None, raw_search, search_args),
        (f"  kernel only: set_many({b})", None, raw_set, set_args),
    ]
    best: dict[tuple[str, str], float] = {}
    for r in range(opts.rounds):
        for label, ref_fn, our_fn, make in ops:
            pair = [("ours", our_fn), ("ref", ref_fn)]
            for who, fn in pair if r % 2 == 0 else pair[::-1]:
                if fn is None:
                    continue
                us = _per_call_us(fn, make())
                best[label, who] = min(best.get((label, who), np.inf), us)

    print(
        f"SegmentTree, {n:,} leaves, batch {b}: best of {opts.rounds} rounds x {calls} calls"
        f" (numpy {np.__version__})"
    )
    print(f"{'operation':34s} {'reference µs':>13s} {'replaybuf µs':>13s} {'speed-up':>9s}")
    for label, ref_fn, _, _ in ops:
        mine = best[label, "ours"]
        if ref_fn is None:
            print(f"{label:34s} {'':>13s} {mine:13.2f}")
        else:
            theirs = best[label, "ref"]
            print(f"{label:34s} {theirs:13.2f} {mine:13.2f} {theirs / mine:8.2f}x")


if __name__ == "__main__":
    main()
