"""Benchmark replaybuf's Batch against the reference's (Tianshou 2.x), in one process.

Run with an interpreter that has the reference installed::

    /work/refvenv/bin/python benchmarks/bench_batch.py [--rounds 9] [--target 0.2]

``--src`` names the directory that holds the ``replaybuf`` package (default:
this repository's ``src``; used only when replaybuf is not installed).

Two operations, both on the hot path of an RL loop:

* ``construct``: one env step's transition,
  ``Batch(obs=..., act=0, rew=1.0, terminated=False, truncated=False,
  obs_next=..., info={})`` (the two 4-float observations are made beforehand:
  only the Batch is timed);
* ``index256``: 256 rows, by a 256-long int index array, of a 256-row Batch with
  those 7 keys (obs/obs_next of shape (256, 4)) and ``info=Batch()``, filled with
  random values.

Each operation is warmed up, then the iteration count that fills one
``--target`` second round is calibrated per library.  Rounds alternate between
the libraries (the order flips every round), run timeit-style (garbage
collection off inside the loop) and each library keeps its best round.
"""

from __future__ import annotations

import argparse
import gc
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


def _loop_seconds(fn: Callable[[], Any], number: int) -> float:
    gc.collect()
    enabled = gc.isenabled()
    gc.disable()
    try:
        start = time.perf_counter()
        for _ in range(number):
            fn()
        return time.perf_counter() - start
    finally:
        if enabled:
            gc.enable()


def _calibrate(fn: Callable[[], Any], target: float) -> int:
    _loop_seconds(fn, 1000)  # warm-up
    number = 1000
    while True:
        took = _loop_seconds(fn, number)
        if took >= target / 4:
            return max(1, int(number * target / took))
        number *= 4


def _best_us(ops: dict[str, Callable[[], Any]], rounds: int, target: float) -> dict[str, float]:
    numbers = {name: _calibrate(fn, target) for name, fn in ops.items()}
    best = dict.fromkeys(ops, float("inf"))
    names = list(ops)
    for r in range(rounds):
        for name in names if r % 2 == 0 else names[::-1]:
            per_call = _loop_seconds(ops[name], numbers[name]) / numbers[name]
            best[name] = min(best[name], per_call * 1e6)
    return best


def _index_source(batch_cls: Any, rng: np.random.Generator, n: int) -> Any:
    return batch_cls(
        obs=rng.standard_normal((n, 4)),
        act=rng.integers(0, 4, n),
        rew=rng.standard_normal(n),
        terminated=rng.random(n) < 0.1,
        truncated=rng.random(n) < 0.05,
        obs_next=rng.standard_normal((n, 4)),
        info=batch_cls(),
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=9)
    parser.add_argument("--target", type=float, default=0.2, help="seconds per round")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--src", type=Path, default=Path(__file__).resolve().parent.parent / "src")
    opts = parser.parse_args()
    try:
        import replaybuf  # noqa: F401
    except ImportError:
        sys.path.insert(0, str(opts.src))

    from tianshou.data import Batch as RefBatch

    from replaybuf.batch import Batch

    rng = np.random.default_rng(opts.seed)
    obs, obs_next = rng.standard_normal(4), rng.standard_normal(4)

    def construct(cls: Any) -> Callable[[], Any]:
        def op() -> Any:
            return cls(
                obs=obs,
                act=0,
                rew=1.0,
                terminated=False,
                truncated=False,
                obs_next=obs_next,
                info={},
            )

        return op

    n = 256
    ours_src = _index_source(Batch, np.random.default_rng(opts.seed), n)
    ref_src = _index_source(RefBatch, np.random.default_rng(opts.seed), n)
    index = rng.integers(0, n, n)

    # Same inputs, same rows out.
    mine, theirs = ours_src[index], ref_src[index]
    for key in ("obs", "act", "rew", "terminated", "truncated", "obs_next"):
        assert np.array_equal(mine[key], theirs[key]), key
    assert mine.info.is_empty() and len(theirs.info.get_keys()) == 0
    built = construct(Batch)()
    assert repr(built) == repr(construct(RefBatch)()), (built, construct(RefBatch)())

    results = {
        "construct": _best_us(
            {"replaybuf": construct(Batch), "tianshou": construct(RefBatch)},
            opts.rounds,
            opts.target,
        ),
        "index256": _best_us(
            {"replaybuf": lambda: ours_src[index], "tianshou": lambda: ref_src[index]},
            opts.rounds,
            opts.target,
        ),
    }

    print(f"python {sys.version.split()[0]}, numpy {np.__version__}, {opts.rounds} rounds")
    print(f"{'operation':<12} {'replaybuf µs':>13} {'tianshou µs':>12} {'speed-up':>9}")
    for name, res in results.items():
        ours_us, ref_us = res["replaybuf"], res["tianshou"]
        print(f"{name:<12} {ours_us:>13.2f} {ref_us:>12.2f} {ref_us / ours_us:>8.1f}x")


if __name__ == "__main__":
    main()
