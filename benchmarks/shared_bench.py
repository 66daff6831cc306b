"""Shared prioritized buffers: writer processes and one learner, replaybuf against cpprb.

One buffer in shared memory, ``W`` writer processes (``W`` = 0, 1, 2, 4) adding
transitions to it and one learner process looping prioritized
``sample(256)`` + priority update of the sampled indices, all at once for
``--seconds``; the figures are the writers' aggregate adds per second and the
learner's iterations per second.

- replaybuf: ``PrioritizedVectorReplayBuffer(total, lanes, alpha=0.6, beta=0.4,
  storage="shared")``; writer ``w`` adds to its own lanes,
  ``add(rows, buffer_ids=its lanes)``; the learner calls ``sample(256)`` and
  ``update_weight(indices, new)``.
- cpprb: ``MPPrioritizedReplayBuffer(total, env_dict, alpha=0.6)`` (shared
  ctypes memory); writers call ``add(**rows)``; the learner
  ``sample(256, beta=0.4)`` and ``update_priorities(indexes, new)``.

Two modes: ``single`` (each call adds one transition; replaybuf has one lane
per writer) and ``batched`` (each call adds ``--k`` transitions: replaybuf
gives every writer ``k`` lanes and adds one row to each, cpprb adds ``k`` rows
in one call, as the vector-add workload of ``run.py`` compares them). Two
observation kinds: ``small`` (obs and obs_next of 4 float32, CartPole-like) and
``frame`` (84×84 uint8 obs and obs_next). Both libraries store the same random
data (obs, act, rew, done flags, obs_next; nothing is zeros) and start from the
same prefilled buffer; every process's input rows are built before the timing.

``--learner with,without``: each writer count runs with the learner beside the
writers and without it (the writers only).

All processes are forked after a warm-up in the parent: the learner's sample and
update, then ``WARM_ADDS`` (128) adds of the writers' exact layout on the same
buffer, past replaybuf's compile of that layout's commit (after its first 64
adds), so that every writer starts on the compiled path. They wait at a barrier,
then run for ``--seconds``. Each
reports its operations, its wall time and its CPU time; ``cores busy`` is the
sum of the CPU times over the wall time (at most 2 on a 2-core machine).
Configurations alternate between the libraries; with ``--rounds`` > 1 each
keeps its best round (the most adds; without writers, the most learner iterations).

Last, the cost of one add call in one process, shared memory against RAM
(``--cost-rounds``): replaybuf's buffer with ``storage="shared"`` and ``"ram"``,
cpprb's ``MPPrioritizedReplayBuffer`` and ``PrioritizedReplayBuffer``, one writer's
layout, warmed up the same way, alternating rounds of 2,000 calls, best of each.

Processes are always stopped and joined, every replaybuf handle is closed,
and the run checks that ``/dev/shm`` holds nothing it made.

Run it with the benchmark venv (its replaybuf is this checkout's ``src/``)::

    benchmarks/.venv/bin/python benchmarks/shared_bench.py              # ~4 minutes
    benchmarks/.venv/bin/python benchmarks/shared_bench.py --seconds 1 --rounds 1 --obs small
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import multiprocessing as mp
import os
import queue
import shutil
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

BENCH_DIR = Path(__file__).resolve().parent
if str(BENCH_DIR) not in sys.path:
    sys.path.insert(0, str(BENCH_DIR))

from run import _loadavg, ensure_replaybuf_importable, git_describe  # noqa: E402

ALPHA, BETA = 0.6, 0.4
BATCH = 256
POOL = 256  # distinct input rows per writer, cycled
WARM_ADDS = 128  # adds of the writers' layout in the parent before the fork (> 64)
COST_CALLS = 2000  # add calls per round of the shared-against-RAM cost
SHM = "/dev/shm"


@dataclass(frozen=True)
class Setup:
    """One configuration: observation kind, mode, writers."""

    obs: str  # "small" or "frame"
    mode: str  # "single" or "batched"
    writers: int
    k: int  # transitions per add call
    learner: bool = True  # False: the writers only, no sampling process beside them

    @property
    def lanes_per_writer(self) -> int:
        return self.k if self.mode == "batched" else 1


@dataclass
class Result:
    library: str
    setup: Setup
    adds_per_s: float = 0.0
    learner_it_per_s: float = 0.0
    cores_busy: float = 0.0
    per_writer: list[float] = field(default_factory=list)
    parent_add_us: float = 0.0  # µs per add call in the parent after the warm-up
    error: str = ""


def obs_shape(kind: str) -> tuple[tuple[int, ...], Any]:
    return ((4,), np.float32) if kind == "small" else ((84, 84), np.uint8)


def random_rows(kind: str, n: int, seed: int) -> dict[str, np.ndarray]:
    """``n`` random transitions (nothing left as zeros)."""
    rng = np.random.default_rng(seed)
    shape, dtype = obs_shape(kind)
    if dtype == np.uint8:
        obs = rng.integers(0, 256, (n, *shape), dtype=np.uint8)
        nxt = rng.integers(0, 256, (n, *shape), dtype=np.uint8)
    else:
        obs = rng.standard_normal((n, *shape), dtype=np.float32)
        nxt = rng.standard_normal((n, *shape), dtype=np.float32)
    term = rng.random(n) < 0.01
    return {
        "obs": obs,
        "act": rng.integers(0, 4, n, dtype=np.int64),
        "rew": rng.standard_normal(n, dtype=np.float32),
        "terminated": term,
        "truncated": np.zeros(n, dtype=bool),
        "obs_next": nxt,
    }


# -- the libraries: build, prefill, one writer's call, one learner iteration --------------------


class ReplaybufShared:
    name = "replaybuf"

    def __init__(self, setup: Setup, capacity: int, storage: str = "shared") -> None:
        from replaybuf import PrioritizedVectorReplayBuffer

        self.lanes = max(1, setup.writers * setup.lanes_per_writer)
        per_lane = capacity // self.lanes
        self.buf = PrioritizedVectorReplayBuffer(
            per_lane * self.lanes, self.lanes, alpha=ALPHA, beta=BETA, storage=storage
        )
        self.path = self.buf.path if storage == "shared" else None

    def prefill(self, rows: dict[str, np.ndarray]) -> None:
        n = len(rows["act"])
        ids = np.arange(self.lanes)
        for start in range(0, n - self.lanes + 1, self.lanes):
            self.buf.add({k: v[start : start + self.lanes] for k, v in rows.items()}, ids)

    def writer_calls(self, setup: Setup, w: int, rows: dict[str, np.ndarray]) -> list[Callable]:
        per = setup.lanes_per_writer
        ids = np.arange(w * per, (w + 1) * per)
        add = self.buf.add
        calls = []
        for start in range(0, len(rows["act"]) - per + 1, per):
            chunk = {k: v[start : start + per] for k, v in rows.items()}
            calls.append(lambda c=chunk: add(c, ids))
        return calls

    def learner_call(self, prios: list[np.ndarray]) -> Callable[[int], None]:
        buf = self.buf

        def step(i: int) -> None:
            _, idx = buf.sample(BATCH)
            buf.update_weight(idx, prios[i % len(prios)])

        return step

    def child_close(self) -> None:
        if self.path is not None:
            self.buf.close()

    def close(self) -> None:
        if self.path is not None:
            self.buf.close()


class CpprbShared:
    name = "cpprb"

    def __init__(self, setup: Setup, capacity: int, storage: str = "shared") -> None:
        import cpprb

        shape, dtype = obs_shape(setup.obs)
        env = {
            "obs": {"shape": shape, "dtype": dtype},
            "next_obs": {"shape": shape, "dtype": dtype},
            "act": {"dtype": np.int64},
            "rew": {"dtype": np.float32},
            "done": {"dtype": np.float32},
        }
        if storage == "shared":
            self.buf = cpprb.MPPrioritizedReplayBuffer(
                capacity, env, alpha=ALPHA, ctx=mp.get_context("fork")
            )
        else:
            self.buf = cpprb.PrioritizedReplayBuffer(capacity, env, alpha=ALPHA)
        self.path = None

    @staticmethod
    def _kw(rows: dict[str, np.ndarray], s: slice) -> dict[str, np.ndarray]:
        return {
            "obs": rows["obs"][s],
            "next_obs": rows["obs_next"][s],
            "act": rows["act"][s],
            "rew": rows["rew"][s],
            "done": (rows["terminated"][s] | rows["truncated"][s]).astype(np.float32),
        }

    def prefill(self, rows: dict[str, np.ndarray]) -> None:
        self.buf.add(**self._kw(rows, slice(None)))

    def writer_calls(self, setup: Setup, w: int, rows: dict[str, np.ndarray]) -> list[Callable]:
        per = setup.k if setup.mode == "batched" else 1
        add = self.buf.add
        calls = []
        for start in range(0, len(rows["act"]) - per + 1, per):
            kw = self._kw(rows, slice(start, start + per))
            calls.append(lambda kw=kw: add(**kw))
        return calls

    def learner_call(self, prios: list[np.ndarray]) -> Callable[[int], None]:
        buf = self.buf

        def step(i: int) -> None:
            s = buf.sample(BATCH, beta=BETA)
            buf.update_priorities(s["indexes"], prios[i % len(prios)])

        return step

    def child_close(self) -> None:
        pass

    def close(self) -> None:
        pass


LIBS: dict[str, type] = {"replaybuf": ReplaybufShared, "cpprb": CpprbShared}


# -- the processes ----------------------------------------------------------------------------


def _loop(op: Callable[[int], None], seconds: float) -> tuple[int, float, float]:
    """Run ``op`` until ``seconds`` have passed: (calls, wall seconds, CPU seconds)."""
    count = 0
    cpu0 = time.process_time()
    t0 = time.perf_counter()
    end = t0 + seconds
    now = t0
    while now < end:
        for _ in range(16):
            op(count)
            count += 1
        now = time.perf_counter()
    return count, now - t0, time.process_time() - cpu0


def child(
    role: str,
    lib: Any,
    op_factory: Callable[[], Callable[[int], None]],
    barrier: Any,
    seconds: float,
    results: Any,
) -> None:
    """A writer or the learner: warm up, wait for everyone, run, report, close the handle."""
    try:
        op = op_factory()
        for i in range(32):
            op(i)
        barrier.wait(60)
        results.put((role, *_loop(op, seconds)))
    except BaseException as exc:  # report any failure to the parent
        results.put((role, "error", f"{type(exc).__name__}: {exc}"))
    finally:
        with contextlib.suppress(Exception):
            lib.child_close()


def run_setup(name: str, setup: Setup, args: argparse.Namespace) -> Result:
    """One configuration of one library: build, prefill, fork, measure, clean up."""
    ctx = mp.get_context("fork")
    res = Result(name, setup)
    capacity = args.capacity if setup.obs == "small" else args.frame_capacity
    prefill = min(capacity, args.prefill if setup.obs == "small" else args.frame_prefill)
    lib = None
    procs: list[Any] = []
    try:
        lib = LIBS[name](setup, capacity)
        lib.prefill(random_rows(setup.obs, prefill, seed=1))
        rng = np.random.default_rng(2)
        prios = [np.abs(rng.standard_normal(BATCH)) + 1e-3 for _ in range(64)]
        learner = lib.learner_call(prios)
        for i in range(8):
            learner(i)  # compiled kernels load here, before the fork
        writer_rows = [
            random_rows(setup.obs, POOL * setup.k, seed=100 + w) for w in range(setup.writers)
        ]
        if setup.writers:
            # The writers' exact layout (keys, dtypes, shapes, lane count), WARM_ADDS times on
            # this buffer before the fork: replaybuf compiles a layout's commit after its
            # first 64 adds, so every forked writer starts on the compiled path.
            calls = lib.writer_calls(setup, 0, writer_rows[0])
            for i in range(WARM_ADDS):
                calls[i % len(calls)]()
            start = time.perf_counter()
            for i in range(WARM_ADDS):
                calls[i % len(calls)]()
            res.parent_add_us = 1e6 * (time.perf_counter() - start) / WARM_ADDS
        roles = setup.writers + (1 if setup.learner else 0)
        barrier = ctx.Barrier(roles + 1)
        results = ctx.Queue()

        def writer_factory(w: int) -> Callable[[], Callable[[int], None]]:
            def make() -> Callable[[int], None]:
                calls = lib.writer_calls(setup, w, writer_rows[w])  # type: ignore[union-attr]
                n = len(calls)
                return lambda i: calls[i % n]()

            return make

        if setup.learner:
            procs.append(
                ctx.Process(
                    target=child,
                    args=("learner", lib, lambda: learner, barrier, args.seconds, results),
                    daemon=True,
                )
            )
        for w in range(setup.writers):
            procs.append(
                ctx.Process(
                    target=child,
                    args=(f"writer{w}", lib, writer_factory(w), barrier, args.seconds, results),
                    daemon=True,
                )
            )
        for p in procs:
            p.start()
        barrier.wait(120)
        got: list[tuple[Any, ...]] = []
        deadline = time.monotonic() + args.seconds + 120
        while len(got) < len(procs):
            try:
                got.append(results.get(timeout=max(0.1, deadline - time.monotonic())))
            except queue.Empty:
                raise RuntimeError(f"only {len(got)} of {len(procs)} processes reported") from None
        for p in procs:
            p.join(30)
        errors = [g for g in got if g[1] == "error"]
        if errors:
            raise RuntimeError(f"{errors[0][0]}: {errors[0][2]}")
        cpu = wall = 0.0
        for role, count, secs, cpu_s in got:
            calls_per_s = count / secs
            cpu += cpu_s
            wall = max(wall, secs)
            if role == "learner":
                res.learner_it_per_s = calls_per_s
            else:
                res.per_writer.append(calls_per_s * setup.k)
        res.adds_per_s = sum(res.per_writer)
        res.cores_busy = cpu / wall if wall else 0.0
    except Exception as exc:
        res.error = f"{type(exc).__name__}: {exc}"[:200]
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
                p.join(5)
            if p.is_alive():
                p.kill()
                p.join(5)
        if lib is not None:
            path = lib.path
            with contextlib.suppress(Exception):
                lib.close()
            if path is not None and os.path.exists(path):
                res.error = res.error or f"{path} was left in {SHM} after every handle closed"
                shutil.rmtree(path, ignore_errors=True)
    return res


# -- the report -------------------------------------------------------------------------------


def _rate(x: float) -> str:
    return f"{x / 1e3:,.1f} k" if x >= 1e3 else f"{x:,.0f}"


def markdown(results: list[Result], costs: list[dict[str, Any]], info: dict[str, Any]) -> str:
    out = [
        f"Measured {info['date']} on {info['machine']}, load average {info['load']}; "
        f"`{info['command']}`.",
        "",
        "| obs | adds per call | learner | writers | library | transitions added/s (all writers) | "
        "learner it/s | cores busy | vs cpprb: adds | vs cpprb: learner |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    by = {(r.setup, r.library): r for r in results}
    setups = list(dict.fromkeys(r.setup for r in results))
    for s in setups:
        for lib in LIBS:
            r = by.get((s, lib))
            if r is None:
                continue
            head = f"| {s.obs} | {s.k} | {'yes' if s.learner else 'no'} | {s.writers} | {lib} |"
            if r.error:
                out.append(f"{head} error: {r.error} | | | | |")
                continue
            other = by.get((s, "cpprb"))
            ra = rl = "-"
            if lib == "replaybuf" and other is not None and not other.error:
                if other.adds_per_s and r.adds_per_s:
                    ra = f"{r.adds_per_s / other.adds_per_s:.2f}×"
                if other.learner_it_per_s and s.learner:
                    rl = f"{r.learner_it_per_s / other.learner_it_per_s:.2f}×"
            adds = _rate(r.adds_per_s) if s.writers else "-"
            it = _rate(r.learner_it_per_s) if s.learner else "-"
            out.append(f"{head} {adds} | {it} | {r.cores_busy:.2f} | {ra} | {rl} |")
    scaling = _scaling_lines(results)
    if scaling:
        out += ["", "More writers, more adds? (adds/s at 1, 2, 4 writers)", "", *scaling]
    if costs:
        out += [
            "",
            "One add call in one process (no other process), µs (best of the rounds): shared "
            "memory against the same buffer in RAM",
            "",
            "| obs | adds per call | library | shared µs | RAM µs | shared / RAM |",
            "|---|---|---|---|---|---|",
        ]
        for c in costs:
            if c.get("error"):
                out.append(f"| {c['obs']} | {c['k']} | {c['library']} | error: {c['error']} | | |")
                continue
            out.append(
                f"| {c['obs']} | {c['k']} | {c['library']} | {c['shared_us']:.1f} | "
                f"{c['ram_us']:.1f} | {c['shared_us'] / c['ram_us']:.2f}× |"
            )
    return "\n".join(out) + "\n"


def _scaling_lines(results: list[Result]) -> list[str]:
    """Per library and configuration: the adds/s by writer count, and whether they never fall."""
    groups: dict[tuple[str, str, int, bool, str], list[Result]] = {}
    for r in results:
        if r.setup.writers and not r.error:
            s = r.setup
            groups.setdefault((s.obs, s.mode, s.k, s.learner, r.library), []).append(r)
    lines = []
    for (obs, _, k, learner, lib), rs in groups.items():
        rs.sort(key=lambda r: r.setup.writers)
        rates = [r.adds_per_s for r in rs]
        rising = all(b >= a for a, b in itertools.pairwise(rates))
        lines.append(
            f"- {lib}, {obs}, {k} per call, {'with' if learner else 'without'} learner: "
            + " / ".join(_rate(x) for x in rates)
            + (" (never fewer)" if rising else " (**fewer with more writers**)")
        )
    return lines


def _repeat(calls: list[Callable[[], Any]], n: int) -> Callable[[], None]:
    """One op: ``n`` calls, cycling through ``calls``."""
    cycle = [calls[i % len(calls)] for i in range(n)]

    def op() -> None:
        for call in cycle:
            call()

    return op


def add_costs(kind: str, k: int, capacity: int, prefill: int, rounds: int) -> list[dict[str, Any]]:
    """µs per add call of one writer's layout, shared memory against RAM, in this process.

    replaybuf: ``PrioritizedVectorReplayBuffer(storage="shared")`` against the same buffer
    with ``storage="ram"``; cpprb: ``MPPrioritizedReplayBuffer`` against
    ``PrioritizedReplayBuffer``. Each buffer is prefilled, warmed up with ``WARM_ADDS`` adds
    of the layout (past replaybuf's compile), then the four alternate in ``rounds`` rounds
    of ``COST_CALLS`` calls; each keeps its best round.
    """
    mode = "batched" if k > 1 else "single"
    setup = Setup(kind, mode, 1, k)
    rows = random_rows(kind, POOL * k, seed=100)
    pre = random_rows(kind, prefill, seed=1)
    out: list[dict[str, Any]] = []
    made: list[Any] = []
    try:
        ops: dict[tuple[str, str], Callable[[], None]] = {}
        for lib in ("replaybuf", "cpprb"):
            for storage in ("shared", "ram"):
                obj = (ReplaybufShared if lib == "replaybuf" else CpprbShared)(
                    setup, capacity, storage=storage
                )
                made.append(obj)
                obj.prefill(pre)
                calls = obj.writer_calls(setup, 0, rows)
                for i in range(WARM_ADDS):
                    calls[i % len(calls)]()
                ops[(lib, storage)] = _repeat(calls, COST_CALLS)
        best = {key: float("inf") for key in ops}
        for r in range(rounds):
            keys = list(ops)
            keys = keys[r % len(keys) :] + keys[: r % len(keys)]
            for key in keys:
                start = time.perf_counter()
                ops[key]()
                best[key] = min(best[key], (time.perf_counter() - start) / COST_CALLS)
        for lib in ("replaybuf", "cpprb"):
            out.append(
                {
                    "obs": kind,
                    "k": k,
                    "library": lib,
                    "shared_us": 1e6 * best[(lib, "shared")],
                    "ram_us": 1e6 * best[(lib, "ram")],
                }
            )
    except Exception as exc:
        out.append({"obs": kind, "k": k, "library": "?", "error": f"{type(exc).__name__}: {exc}"})
    finally:
        for obj in made:
            with contextlib.suppress(Exception):
                obj.close()
    return out


def _score(r: Result) -> float:
    """What "best round" means: the most adds (learner iterations when nobody adds)."""
    return r.adds_per_s if r.setup.writers else r.learner_it_per_s


def _shm_entries() -> set[str]:
    try:
        return set(os.listdir(SHM))
    except OSError:
        return set()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seconds", type=float, default=3.0, help="measured seconds per run")
    ap.add_argument("--rounds", type=int, default=2, help="rounds; each cell keeps its best")
    ap.add_argument("--writers", default="0,1,2,4", help="writer counts (0: the learner alone)")
    ap.add_argument("--obs", default="small,frame", help="small (4 float32) and/or frame (84x84)")
    ap.add_argument("--modes", default="single,batched", help="single and/or batched adds")
    ap.add_argument("--k", type=int, default=8, help="transitions per call in batched mode")
    ap.add_argument(
        "--learner",
        default="with,without",
        help="with and/or without a sampling learner beside the writers",
    )
    ap.add_argument(
        "--cost-rounds", type=int, default=7, help="rounds of the shared-vs-RAM add cost (0: skip)"
    )
    ap.add_argument("--capacity", type=int, default=1_000_000, help="capacity, small obs")
    ap.add_argument("--frame-capacity", type=int, default=100_000, help="capacity, frames")
    ap.add_argument("--prefill", type=int, default=20_000, help="prefilled transitions, small")
    ap.add_argument("--frame-prefill", type=int, default=10_000, help="prefilled, frames")
    ap.add_argument("--libs", default="replaybuf,cpprb")
    ap.add_argument("--out", default=str(BENCH_DIR / "results-shared"), help="output prefix")
    args = ap.parse_args(argv)
    writers = [int(x) for x in args.writers.split(",") if x != ""]
    kinds = [x for x in args.obs.split(",") if x]
    modes = [x for x in args.modes.split(",") if x]
    libs = [x for x in args.libs.split(",") if x]
    learners = [x for x in args.learner.split(",") if x]
    if set(kinds) - {"small", "frame"} or set(modes) - {"single", "batched"}:
        ap.error("--obs takes small,frame and --modes single,batched")
    if not learners or set(learners) - {"with", "without"}:
        ap.error("--learner takes with,without")
    if set(libs) - set(LIBS) or any(w < 0 for w in writers) or args.k < 1:
        ap.error(f"--libs takes {','.join(LIBS)}; --writers >= 0; --k >= 1")

    origin = ensure_replaybuf_importable()
    # A SIGTERM runs the finally blocks (processes stopped, handles closed).
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    shm_before = _shm_entries()
    setups = []
    for kind in kinds:
        for mode in modes:
            for learner in learners:
                for w in writers:
                    if w == 0 and (mode == "batched" or learner == "without"):
                        continue  # the learner alone: once (and never nobody at all)
                    if mode == "batched" and kind == "frame":
                        continue  # frames: the single-add case only (RAM and time)
                    k = args.k if mode == "batched" else 1
                    setups.append(Setup(kind, mode, w, k, learner == "with"))
    print(
        f"replaybuf from {origin}; {len(setups)} configurations x {len(libs)} libraries", flush=True
    )
    load_start = _loadavg()
    started = time.perf_counter()
    best: dict[tuple[Setup, str], Result] = {}
    for rnd in range(args.rounds):
        for i, s in enumerate(setups):
            order = libs if (i + rnd) % 2 == 0 else libs[::-1]  # alternate who goes first
            for name in order:
                r = run_setup(name, s, args)
                key = (s, name)
                old = best.get(key)
                if old is None or old.error or (not r.error and _score(r) > _score(old)):
                    best[key] = r
                print(
                    f"round {rnd + 1} {s.obs:5} k={s.k} W={s.writers} "
                    f"{'L' if s.learner else '-'} {name:9}: "
                    + (
                        f"error {r.error}"
                        if r.error
                        else f"adds/s {r.adds_per_s:10,.0f}  "
                        f"learner it/s {r.learner_it_per_s:8,.0f}  cores {r.cores_busy:.2f}"
                    ),
                    flush=True,
                )
    costs: list[dict[str, Any]] = []
    if args.cost_rounds > 0:
        for kind in kinds:
            for mode in modes:
                if mode == "batched" and kind == "frame":
                    continue
                cap = args.capacity if kind == "small" else args.frame_capacity
                pre = min(cap, args.prefill if kind == "small" else args.frame_prefill)
                k = args.k if mode == "batched" else 1
                got = add_costs(kind, k, cap, pre, args.cost_rounds)
                for c in got:
                    print(f"add cost {kind} k={k}: {c}", flush=True)
                costs += got
    elapsed = time.perf_counter() - started
    # Only what this process made (the name holds its pid): others' buffers are not ours to touch.
    mine = f"replaybuf-{os.getpid()}-"
    leaked = sorted(e for e in _shm_entries() - shm_before if e.startswith(mine))
    for e in leaked:
        print(f"warning: {SHM}/{e} was left behind; removing it", flush=True)
        shutil.rmtree(os.path.join(SHM, e), ignore_errors=True)
    import platform

    from rbbench.libs import dist_version

    info = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": f"{os.cpu_count()} cores, Python {platform.python_version()}",
        "versions": {d: dist_version(d) for d in ("replaybuf", "cpprb", "numpy")},
        "load": f"{load_start} at start, {_loadavg()} at end",
        "command": "benchmarks/.venv/bin/python benchmarks/shared_bench.py"
        + "".join(f" {a}" for a in (argv if argv is not None else sys.argv[1:])),
        "repo": git_describe(),
        "elapsed_s": round(elapsed, 1),
        "shm_left_behind": leaked,
    }
    results = [best[(s, n)] for s in setups for n in libs if (s, n) in best]
    md = markdown(results, costs, info)
    print("\n" + md)
    Path(args.out + ".md").write_text(md, encoding="utf-8")
    doc = {
        "info": info,
        "args": vars(args),
        "results": [{**r.__dict__, "setup": r.setup.__dict__} for r in results],
        "add_costs": costs,
    }
    Path(args.out + ".json").write_text(json.dumps(doc, indent=2), encoding="utf-8")
    print(f"wrote {args.out}.md and .json ({elapsed:.0f} s)", flush=True)
    return 1 if leaked else 0


if __name__ == "__main__":
    sys.exit(main())
