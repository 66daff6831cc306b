"""``prefetch``: a training loop that does not wait on the buffer, and cold memory-mapped reads.

Two parts (``--part train``, ``--part memmap``, ``--part sample``; all by default):

**train**: a learner's loop on a RAM ``ReplayBuffer`` of 84×84 uint8 frames with
``stack_num=4`` (each sampled transition gathers 4 frames of obs and 4 of
obs_next). A step is a batch of 32 plus ``--compute-ms`` of compute: a NumPy
float32 matmul loop calibrated to that time, single-threaded, which releases the
GIL as a real model's step does. Three loops, alternated ``--rounds`` times,
the median round of each reported:

- *ideal*: the compute alone (sampling free);
- *plain*: ``buf.sample(32)`` then the compute;
- *prefetch*: ``next(it)`` of ``buf.prefetch(32, depth=2)`` then the compute.

The target is prefetch >= 95% of ideal steps/s. The prefetch worker needs a core
of its own while the compute runs: on a machine whose other cores are busy its
copies take turns with other work, and the figure says so.

**memmap**: a memory-mapped ``ReplayBuffer(n, ignore_obs_next=True)`` of
``--frames`` 84×84 frames in ``--dir``, sampled with its page cache cold. The
files are dropped from the page cache as ``memmap_bench.py`` does
(``MADV_DONTNEED`` of this process's mappings, ``fsync``,
``posix_fadvise(POSIX_FADV_DONTNEED)``, residency reported) before each of:

- ``sample(32)`` one call after another (batches/s);
- ``prefetch(32, depth=8)`` consumed as fast as it hands out batches (batches/s);
- the same without the read-ahead hints (the worker's overlap alone);
- cpprb's memory-mapped ``ReplayBuffer`` (``mmap_prefix``) ``sample(32)``, where
  cpprb is installed (the benchmark venv), filled with the same frames.

Each sampled transition reads two frames (obs and the next slot's frame); 32
random rows of a file much larger than the page cache are about 64 page faults,
which plain ``sample`` takes one after another and the prefetcher's hints hand
to the kernel together, batches ahead.

**sample**: plain ``sample(32)`` and ``sample_nstep(32, 3, 0.99)`` of the
frame-stack buffer and of a plain (``stack_num=1``) one, µs per call, median
of ``--rounds`` rounds: run it with ``PYTHONPATH=<other checkout>/src`` to
compare plain ``sample`` across checkouts (prefetch must leave it as fast).

Run it with the benchmark venv or the project's::

    benchmarks/.venv/bin/python benchmarks/prefetch_bench.py --dir /var/tmp
    python benchmarks/prefetch_bench.py --part train --steps 400
"""

from __future__ import annotations

import os

# Before NumPy loads: its BLAS single-threaded, as the learner's compute is meant to
# take one core (the prefetch worker takes the other).
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import shutil  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable, Iterator  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

BENCH_DIR = Path(__file__).resolve().parent
if str(BENCH_DIR) not in sys.path:
    sys.path.insert(0, str(BENCH_DIR))

from memmap_bench import (  # noqa: E402
    cpprb_adapter,
    episodes_of_pool,
    evict,
    replaybuf_adapter,
    stream,
)
from run import _loadavg, ensure_replaybuf_importable, git_describe  # noqa: E402

BATCH = 32


# -- the compute of a training step -----------------------------------------------------------


class Compute:
    """A busy step of about ``ms`` milliseconds that releases the GIL (float32 matmuls)."""

    def __init__(self, ms: float, n: int = 128) -> None:
        rng = np.random.default_rng(0)
        self.a = rng.random((n, n), dtype=np.float32)
        self.b = rng.random((n, n), dtype=np.float32)
        self.out = np.empty((n, n), dtype=np.float32)
        self.reps = 1
        # Calibrated on the quietest of several tries: the loops run on a shared machine.
        for _ in range(3):
            per = min(self._time(200) for _ in range(5)) / 200
            self.reps = max(1, round(ms / 1e3 / per))
        self.ms = self.reps * per * 1e3

    def _time(self, reps: int) -> float:
        t0 = time.perf_counter()
        for _ in range(reps):
            np.matmul(self.a, self.b, out=self.out)
        return time.perf_counter() - t0

    def __call__(self) -> None:
        for _ in range(self.reps):
            np.matmul(self.a, self.b, out=self.out)


def fill(buf: Any, frames: int, pool: int) -> None:
    """``frames`` transitions of the pool's episodes, cycled (extend per episode)."""
    prepare = replaybuf_adapter("ram").prepare
    for ep in stream(episodes_of_pool(pool), frames):
        buf.extend(prepare(ep))


def steps_per_second(step: Callable[[], None], steps: int) -> float:
    step()  # warm: the first call compiles or fills caches
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    return steps / (time.perf_counter() - t0)


def part_train(args: argparse.Namespace) -> dict[str, Any]:
    import replaybuf

    compute = Compute(args.compute_ms)
    buf = replaybuf.ReplayBuffer(args.train_frames, stack_num=4, ignore_obs_next=True)
    fill(buf, args.train_frames, min(args.train_frames, 20_000))
    batches = buf.prefetch(BATCH, depth=2)

    def ideal() -> None:
        compute()

    def plain() -> None:
        buf.sample(BATCH)
        compute()

    def prefetched() -> None:
        next(batches)
        compute()

    rounds: dict[str, list[float]] = {"ideal": [], "plain": [], "prefetch": []}
    try:
        for _ in range(args.rounds):
            rounds["ideal"].append(steps_per_second(ideal, args.steps))
            rounds["plain"].append(steps_per_second(plain, args.steps))
            rounds["prefetch"].append(steps_per_second(prefetched, args.steps))
    finally:
        batches.close()
    sample_us = _median_us(lambda: buf.sample(BATCH), args.rounds, 200)
    med = {k: statistics.median(v) for k, v in rounds.items()}
    return {
        "compute_ms": round(compute.ms, 3),
        "sample_us": sample_us,
        "steps_per_s": {k: round(v, 1) for k, v in med.items()},
        "rounds": {k: [round(x, 1) for x in v] for k, v in rounds.items()},
        "plain_of_ideal": round(med["plain"] / med["ideal"], 3),
        "prefetch_of_ideal": round(med["prefetch"] / med["ideal"], 3),
    }


def _median_us(fn: Callable[[], Any], rounds: int, calls: int) -> float:
    fn()
    per = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        per.append((time.perf_counter() - t0) / calls * 1e6)
    return round(statistics.median(per), 1)


def part_sample(args: argparse.Namespace) -> dict[str, Any]:
    import replaybuf

    out = {}
    for name, kw in (("stack4", {"stack_num": 4}), ("plain", {})):
        buf = replaybuf.ReplayBuffer(args.train_frames, ignore_obs_next=True, **kw)
        fill(buf, args.train_frames, min(args.train_frames, 20_000))
        out[f"sample_us_{name}"] = _median_us(lambda b=buf: b.sample(BATCH), args.rounds, 500)
        out[f"sample_nstep_us_{name}"] = _median_us(
            lambda b=buf: b.sample_nstep(BATCH, 3, 0.99), args.rounds, 500
        )
    return out


# -- cold memory-mapped reads -----------------------------------------------------------------


def _rate(fn: Callable[[], Any], count: int) -> float:
    t0 = time.perf_counter()
    for _ in range(count):
        fn()
    return count / (time.perf_counter() - t0)


def _hinted(batches: Any, on: bool) -> None:
    batches._plan._hinted = on  # the benchmark's switch: the same worker, with or without


def part_memmap(args: argparse.Namespace) -> dict[str, Any]:
    root = tempfile.mkdtemp(prefix="prefetch_bench_", dir=args.dir)
    out: dict[str, Any] = {"frames": args.frames, "dir": root}
    episodes = episodes_of_pool(min(args.frames, 20_000))
    try:
        rb = replaybuf_adapter("memmap")
        folder = os.path.join(root, "replaybuf")
        if rb.warm is not None:
            rb.warm(os.path.join(root, "warm"), episodes)
        buf = rb.build(args.frames, folder)
        try:
            for ep in stream(episodes, args.frames):
                rb.add_episode(buf, rb.prepare(ep))
            buf.sample(BATCH)  # warm the gather (kernels loaded) before the cold runs
            out["evict_plain"] = evict(folder)
            out["plain_batches_per_s"] = round(_rate(lambda: buf.sample(BATCH), args.samples), 1)
            for hints in (True, False):
                key = "prefetch8" if hints else "prefetch8_no_hints"
                with buf.prefetch(BATCH, depth=8) as batches:
                    _hinted(batches, hints)
                    next(batches)
                    out[f"evict_{key}"] = evict(folder)
                    # The 8 prepared before the eviction are handed out untimed; the 8
                    # drawn meanwhile are read cold: the timing starts in the steady state.
                    for _ in range(8):
                        next(batches)
                    rate = _rate(lambda b=batches: next(b), args.samples)
                out[f"{key}_batches_per_s"] = round(rate, 1)
        finally:
            rb.close(buf)
        shutil.rmtree(folder, ignore_errors=True)
        try:
            cp = cpprb_adapter()
        except ImportError:
            out["cpprb"] = "not installed"
        else:
            folder = os.path.join(root, "cpprb")
            rb2 = cp.build(args.frames, folder)
            for ep in stream(episodes, args.frames):
                cp.add_episode(rb2, cp.prepare(ep))
            cp.sample(rb2)
            out["evict_cpprb"] = evict(folder)
            out["cpprb_batches_per_s"] = round(_rate(lambda: cp.sample(rb2), args.samples), 1)
            del rb2
        plain = out["plain_batches_per_s"]
        out["prefetch8_over_plain"] = round(out["prefetch8_batches_per_s"] / plain, 2)
        if "cpprb_batches_per_s" in out:
            out["prefetch8_over_cpprb"] = round(
                out["prefetch8_batches_per_s"] / out["cpprb_batches_per_s"], 2
            )
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return out


# -- main ---------------------------------------------------------------------------------------


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--part", choices=("all", "train", "memmap", "sample"), default="all")
    p.add_argument("--compute-ms", type=float, default=5.0, help="compute of a training step")
    p.add_argument("--steps", type=int, default=300, help="steps of each timed loop")
    p.add_argument("--rounds", type=int, default=3, help="rounds of the loops (median kept)")
    p.add_argument("--train-frames", type=int, default=50_000, help="frames of the RAM buffer")
    p.add_argument("--frames", type=int, default=300_000, help="frames of the memmap buffer")
    p.add_argument("--samples", type=int, default=300, help="batches timed per cold run")
    p.add_argument("--dir", default=None, help="where the memmap files go (a real disk)")
    p.add_argument("--out", default=None, help="write the results as JSON here")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    where = ensure_replaybuf_importable()
    import replaybuf

    info = {
        "replaybuf": str(Path(replaybuf.__file__).resolve().parent),
        "from": where,
        "commit": git_describe(),
        "load_before": _loadavg(),
        "cpus": os.cpu_count(),
    }
    results: dict[str, Any] = {"info": info}
    parts: Iterator[str] = iter(
        ("sample", "train", "memmap") if args.part == "all" else (args.part,)
    )
    for part in parts:
        results[part] = {"sample": part_sample, "train": part_train, "memmap": part_memmap}[part](
            args
        )
        results[part]["load_after"] = _loadavg()
        print(json.dumps({part: results[part]}, indent=1), flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
