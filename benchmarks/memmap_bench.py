"""Memory-mapped buffers of 84×84 frames larger than RAM: replaybuf against cpprb and TorchRL.

Every library stores the same random uint8 frames (one frame per transition,
with ``act``, ``rew`` and ``done``) in files of its own directory under
``--dir``, one library at a time (each one's files are deleted before the next
starts, so the disk holds one buffer at a time):

- replaybuf: ``ReplayBuffer(n, ignore_obs_next=True, storage="memmap", path=...)``
  (the next obs is the next slot's frame);
- cpprb: ``ReplayBuffer(n, env_dict, next_of="obs", mmap_prefix=...)`` (the
  same sharing of obs and next obs);
- torchrl: ``ReplayBuffer(storage=LazyMemmapStorage(n, scratch_dir=...),
  batch_size=32)`` (stores obs only: a sample returns no next obs).

For each, in this order:

1. **fill**: ``n`` frames added episode by episode (episodes of 50-1000
   frames), each library through its bulk path: replaybuf
   ``extend(episode)`` (a dict of the episode's columns, built beforehand like
   cpprb's keywords; it copies each column once), cpprb ``add(**episode)`` +
   ``on_episode_end()``, torchrl ``extend(TensorDict)`` (the TensorDict
   construction is timed); replaybuf first warms its kernels up on a scratch
   buffer of the same kind (extends, and more than 64 single adds);
2. **flush**: ``fsync`` of every file of the directory (what was still dirty
   in the page cache when the fill returned);
3. **single add**: ``--adds`` frames, one call each, into the full buffer
   (overwriting the oldest frames, which left the page cache long ago);
4. **cold sample**: this process's mappings of the directory's files are
   dropped (``madvise(MADV_DONTNEED)``: the data stays in the page cache),
   the files are ``fsync``-ed and dropped from the page cache
   (``posix_fadvise(POSIX_FADV_DONTNEED)``; the residency left is measured with
   ``mincore`` and reported), then ``--samples`` calls of ``sample(32)`` are
   timed one by one: the pages they read come from the disk;
5. replaybuf only, after another eviction: a frame-stack-4 read of 32
   transitions from the same files, ``get(idx, "obs", stack_num=4)`` for
   ``idx = sample_indices(32)`` and for ``next(idx)``. (cpprb stacks only with
   ``stack_compress``, whose stacked input costs about 100 µs per frame to add,
   about 7 minutes for 4×10⁶ frames; TorchRL stacks with a transform, not in
   the buffer.)

Before them, replaybuf's RAM buffer (``storage="ram"``) and its memory-mapped
buffer at ``--ram-frames`` (which fits in the page cache: sampled warm, no
eviction) give the cost of going to disk.

``echo 3 > /proc/sys/vm/drop_caches`` is refused in this container (even as
root), hence the per-file eviction, which needs no privilege.

Run it with the benchmark venv (its replaybuf is this checkout's ``src/``)::

    benchmarks/.venv/bin/python benchmarks/memmap_bench.py      # 4e6 frames, ~28 GB: ~15 minutes
    benchmarks/.venv/bin/python benchmarks/memmap_bench.py --frames 200000 --ram-frames 100000
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import gc
import json
import mmap
import os
import shutil
import statistics
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

BENCH_DIR = Path(__file__).resolve().parent
if str(BENCH_DIR) not in sys.path:
    sys.path.insert(0, str(BENCH_DIR))

from rbbench.data import make_frames  # noqa: E402
from run import _loadavg, ensure_replaybuf_importable, git_describe, single_threaded_torch  # noqa: E402

FRAME_BYTES = 84 * 84
BATCH = 32
STACK = 4
LIBRARIES = ("replaybuf", "cpprb", "torchrl")


# -- the page cache ---------------------------------------------------------------------------

_libc = ctypes.CDLL(None, use_errno=True)
_libc.madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
_libc.mincore.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p]
_libc.mmap.argtypes = [
    ctypes.c_void_p,
    ctypes.c_size_t,
    ctypes.c_int,
    ctypes.c_int,
    ctypes.c_int,
    ctypes.c_long,
]
_libc.mmap.restype = ctypes.c_void_p
_libc.munmap.argtypes = [ctypes.c_void_p, ctypes.c_size_t]
MADV_DONTNEED = 4
PAGE = mmap.PAGESIZE


def _files(folder: str) -> list[str]:
    out = []
    for base, _, names in os.walk(folder):
        out += [os.path.join(base, n) for n in names if os.path.isfile(os.path.join(base, n))]
    return out


def _mappings(folder: str) -> list[tuple[int, int, str, str]]:
    """(start, end, permissions, path) of this process's mappings of files under ``folder``."""
    prefix = os.path.realpath(folder) + os.sep
    found = []
    with open("/proc/self/maps") as fh:
        for line in fh:
            parts = line.split(maxsplit=5)
            if len(parts) == 6 and parts[5].strip().startswith(prefix):
                lo, hi = (int(x, 16) for x in parts[0].split("-"))
                found.append((lo, hi, parts[1], parts[5].strip()))
    return found


def flush(folder: str) -> float:
    """``fsync`` every file of ``folder`` (dirty mapped pages included); seconds taken."""
    t0 = time.perf_counter()
    for path in _files(folder):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    return time.perf_counter() - t0


def evict(folder: str) -> dict[str, Any]:
    """Drop ``folder``'s files from this process's page tables and from the page cache.

    Only shared mappings are dropped (``MADV_DONTNEED`` on a private one would
    discard its changes); the report says how much stayed resident.
    """
    private = 0
    for lo, hi, perms, _ in _mappings(folder):
        if "s" not in perms:
            private += hi - lo
            continue
        if _libc.madvise(ctypes.c_void_p(lo), hi - lo, MADV_DONTNEED) != 0:
            raise OSError(ctypes.get_errno(), "madvise(MADV_DONTNEED) failed")
    flush(folder)
    for path in _files(folder):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)
    total, resident = residency(folder)
    return {
        "file_bytes": total,
        "resident_bytes": resident,
        "resident_fraction": resident / total if total else 0.0,
        "private_mapped_bytes": private,
    }


def residency(folder: str) -> tuple[int, int]:
    """(bytes in ``folder``'s files, bytes of them in the page cache), from ``mincore``."""
    total = resident = 0
    for path in _files(folder):
        size = os.path.getsize(path)
        if not size:
            continue
        total += size
        fd = os.open(path, os.O_RDONLY)
        try:
            addr = _libc.mmap(None, size, mmap.PROT_READ, mmap.MAP_SHARED, fd, 0)
            if addr in (None, ctypes.c_void_p(-1).value):
                raise OSError(ctypes.get_errno(), f"mmap of {path} failed")
            try:
                pages = (size + PAGE - 1) // PAGE
                vec = (ctypes.c_ubyte * pages)()
                if _libc.mincore(ctypes.c_void_p(addr), size, vec) != 0:
                    raise OSError(ctypes.get_errno(), "mincore failed")
                resident += int(np.count_nonzero(np.frombuffer(vec, dtype=np.uint8) & 1)) * PAGE
            finally:
                _libc.munmap(ctypes.c_void_p(addr), size)
        finally:
            os.close(fd)
    return total, min(resident, total)


# -- the data ---------------------------------------------------------------------------------


@dataclass
class Episode:
    """One episode of the pool: its frames, the frames after them, actions, rewards, ends."""

    obs: np.ndarray
    obs_next: np.ndarray
    act: np.ndarray
    rew: np.ndarray
    done: np.ndarray
    scalars: list[tuple[int, float, bool]] = field(default_factory=list)

    def __post_init__(self) -> None:
        # Python scalars for the single adds, as the anchors' add workloads use
        # (replaybuf takes a slower path for NumPy scalars).
        self.scalars = list(
            zip(self.act.tolist(), self.rew.tolist(), self.done.tolist(), strict=True)
        )


def episodes_of_pool(pool_frames: int) -> list[Episode]:
    """The pool's random frames cut into its episodes (the last step's next obs is its own)."""
    fr = make_frames(pool_frames)
    out, start = [], 0
    for end in np.flatnonzero(fr.done):
        obs = fr.frames[start : end + 1]
        nxt = np.concatenate([obs[1:], obs[-1:]])
        s = slice(start, end + 1)
        out.append(Episode(obs, nxt, fr.act[s], fr.rew[s], fr.done[s]))
        start = end + 1
    return out


def stream(episodes: list[Episode], total: int) -> Iterator[Episode]:
    """Episodes of the pool, cycled, cut so that exactly ``total`` frames come out."""
    left = total
    while left > 0:
        for ep in episodes:
            if left <= 0:
                return
            k = min(left, len(ep.act))
            if k < len(ep.act):
                ep = Episode(ep.obs[:k], ep.obs_next[:k], ep.act[:k], ep.rew[:k], ep.done[:k])
            left -= k
            yield ep


# -- the libraries ----------------------------------------------------------------------------


@dataclass
class Adapter:
    """How one library builds, fills, adds to and samples its buffer."""

    name: str
    build: Callable[[int, str | None], Any]
    prepare: Callable[[Episode], Any]  # the episode in the library's input form (untimed)
    add_episode: Callable[[Any, Any], None]  # (buffer, prepared) -> add it (timed)
    add_one: Callable[[Any, Episode, int], None]  # (buffer, episode, i): frame i alone
    sample: Callable[[Any], Any]
    close: Callable[[Any], None]
    stack: Callable[[Any], Any] | None = None
    note: str = ""
    # Run before anything is timed, on a scratch buffer of the same kind (folder: a
    # scratch directory or None): replaybuf compiles or loads its commit kernels there.
    warm: Callable[[str | None, list[Episode]], None] | None = None


def replaybuf_adapter(storage: str) -> Adapter:
    import replaybuf

    def build(n: int, folder: str | None) -> Any:
        kw: dict[str, Any] = {"storage": storage}
        if storage == "memmap":
            kw["path"] = folder
        return replaybuf.ReplayBuffer(n, ignore_obs_next=True, **kw)

    def prepare(ep: Episode) -> Any:
        # the episode's columns as extend takes them (built beforehand, as cpprb's keywords)
        return {
            "obs": ep.obs,
            "act": ep.act,
            "rew": ep.rew,
            "terminated": ep.done,
            "truncated": np.zeros(len(ep.done), dtype=bool),
        }

    def add_episode(buf: Any, steps: Any) -> None:
        buf.extend(steps)

    def add_one(buf: Any, ep: Episode, i: int) -> None:
        a, r, d = ep.scalars[i]
        buf.add({"obs": ep.obs[i], "act": a, "rew": r, "terminated": d, "truncated": False})

    def warm(folder: str | None, episodes: list[Episode]) -> None:
        # More than COMPILE_AFTER (64) single adds of the layout and a few extends, so
        # that the kernels are compiled (or loaded from numba's cache) before the timing.
        scratch = build(4_096, folder)
        try:
            for ep in episodes[:8]:
                add_episode(scratch, prepare(ep))
            for i in range(200):
                add_one(scratch, episodes[0], i % len(episodes[0].act))
        finally:
            close(scratch)

    def sample(buf: Any) -> Any:
        batch, _ = buf.sample(BATCH)
        return batch

    def stack(buf: Any) -> Any:
        idx = buf.sample_indices(BATCH)
        return buf.get(idx, "obs", stack_num=STACK), buf.get(buf.next(idx), "obs", stack_num=STACK)

    def close(buf: Any) -> None:
        buf.close()

    return Adapter(
        "replaybuf" if storage == "memmap" else f"replaybuf ({storage})",
        build,
        prepare,
        add_episode,
        add_one,
        sample,
        close,
        stack,
        "extend(episode) of a dict of the episode's columns; sample(32) gives obs and obs_next",
        warm,
    )


def cpprb_adapter() -> Adapter:
    import cpprb

    def build(n: int, folder: str | None) -> Any:
        env = {
            "obs": {"shape": (84, 84), "dtype": np.uint8},
            "act": {"dtype": np.int64},
            "rew": {"dtype": np.float32},
            "done": {"dtype": np.float32},
        }
        assert folder is not None
        os.makedirs(folder, exist_ok=True)
        return cpprb.ReplayBuffer(n, env, next_of="obs", mmap_prefix=os.path.join(folder, "rb"))

    def prepare(ep: Episode) -> Any:
        return {
            "obs": ep.obs,
            "next_obs": ep.obs_next,
            "act": ep.act,
            "rew": ep.rew,
            "done": ep.done.astype(np.float32),
        }

    def add_episode(rb: Any, kw: Any) -> None:
        rb.add(**kw)
        rb.on_episode_end()

    def add_one(rb: Any, ep: Episode, i: int) -> None:
        a, r, d = ep.scalars[i]
        rb.add(obs=ep.obs[i], next_obs=ep.obs_next[i], act=a, rew=r, done=float(d))

    return Adapter(
        "cpprb",
        build,
        prepare,
        add_episode,
        add_one,
        lambda rb: rb.sample(BATCH),
        lambda rb: None,
        None,
        "add(**episode) + on_episode_end(); sample(32) gives obs and next_obs",
    )


def torchrl_adapter() -> Adapter:
    import logging

    import torch
    from tensordict import TensorDict
    from torchrl.data import LazyMemmapStorage, ReplayBuffer

    logging.getLogger("torchrl").setLevel(logging.WARNING)

    def build(n: int, folder: str | None) -> Any:
        return ReplayBuffer(storage=LazyMemmapStorage(n, scratch_dir=folder), batch_size=BATCH)

    def prepare(ep: Episode) -> Any:
        return tuple(torch.from_numpy(a) for a in (ep.obs, ep.act, ep.rew, ep.done))

    def add_episode(rb: Any, t: Any) -> None:
        obs, act, rew, done = t
        rb.extend(
            TensorDict({"obs": obs, "act": act, "rew": rew, "done": done}, batch_size=[len(act)])
        )

    tensors: dict[int, Any] = {}

    def add_one(rb: Any, ep: Episode, i: int) -> None:
        t = tensors.get(id(ep))
        if t is None:
            t = tensors[id(ep)] = prepare(ep)
        obs, act, rew, done = t
        rb.add(TensorDict({"obs": obs[i], "act": act[i], "rew": rew[i], "done": done[i]}, []))

    def close(rb: Any) -> None:
        tensors.clear()

    return Adapter(
        "torchrl",
        build,
        prepare,
        add_episode,
        add_one,
        lambda rb: rb.sample(),
        close,
        None,
        "extend(TensorDict(episode)); sample() of 32 gives obs only (no next obs stored)",
    )


# -- measuring --------------------------------------------------------------------------------


@dataclass
class Row:
    """One library's figures."""

    library: str
    frames: int
    where: str
    figures: dict[str, Any] = field(default_factory=dict)
    error: str = ""


def _timed_calls(fn: Callable[[], Any], count: int) -> list[float]:
    out = []
    for _ in range(count):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _latency(times: list[float]) -> dict[str, float]:
    s = sorted(times)
    return {
        "mean_us": statistics.fmean(s) * 1e6,
        "median_us": statistics.median(s) * 1e6,
        "p90_us": s[int(0.9 * (len(s) - 1))] * 1e6,
        "calls": len(s),
    }


def measure(
    adapter: Adapter,
    frames: int,
    folder: str | None,
    episodes: list[Episode],
    prepared: dict[int, Any],
    adds: int,
    samples: int,
    cold: bool,
    log: Callable[[str], None],
) -> Row:
    """Fill, single adds and samples of one buffer (see the module docstring)."""
    where = "ram" if folder is None else ("disk" if cold else "page cache")
    row = Row(adapter.name, frames, where, note_of(adapter))
    buf = None
    try:
        if folder is not None:
            need = frames * (FRAME_BYTES + 64) + (1 << 30)
            free = shutil.disk_usage(os.path.dirname(folder)).free
            if free < need:
                raise RuntimeError(f"{free / 1e9:.1f} GB free, {need / 1e9:.1f} GB needed")
        if adapter.warm is not None:
            scratch = None if folder is None else folder + "-warm"
            try:
                adapter.warm(scratch, episodes)
            finally:
                if scratch is not None:
                    shutil.rmtree(scratch, ignore_errors=True)
        buf = adapter.build(frames, folder)
        gc.collect()
        gc.disable()
        try:
            t0 = time.perf_counter()
            for ep in stream(episodes, frames):
                got = prepared.get(id(ep))
                adapter.add_episode(buf, adapter.prepare(ep) if got is None else got)
            fill = time.perf_counter() - t0
        finally:
            gc.enable()
        row.figures["fill_s"] = fill
        row.figures["fill_frames_per_s"] = frames / fill
        log(f"   {adapter.name}: filled {frames:,} frames in {fill:.1f} s")
        if folder is not None:
            fl = flush(folder)
            row.figures["flush_s"] = fl
            row.figures["fill_and_flush_frames_per_s"] = frames / (fill + fl)
            row.figures["disk_bytes"] = sum(os.path.getsize(p) for p in _files(folder))
        # single adds into the full buffer: frames of the pool, one call each
        ep_cycle = (ep for _ in iter(int, 1) for ep in episodes)
        t0 = time.perf_counter()
        done = 0
        while done < adds:
            ep = next(ep_cycle)
            for i in range(min(len(ep.act), adds - done)):
                adapter.add_one(buf, ep, i)
            done += min(len(ep.act), adds - done)
        one = time.perf_counter() - t0
        row.figures["single_add_us"] = one / adds * 1e6
        row.figures["single_add_frames_per_s"] = adds / one
        log(f"   {adapter.name}: {adds:,} single adds, {one / adds * 1e6:.1f} µs each")
        if cold and folder is not None:
            row.figures["eviction"] = evict(folder)
        else:
            for _ in range(10):
                adapter.sample(buf)  # warm-up
        row.figures["sample"] = _latency(_timed_calls(lambda: adapter.sample(buf), samples))
        if adapter.stack is not None:
            if cold and folder is not None:
                row.figures["stack_eviction"] = evict(folder)
            else:
                for _ in range(10):
                    adapter.stack(buf)
            row.figures["stack"] = _latency(_timed_calls(lambda: adapter.stack(buf), samples))
        log(f"   {adapter.name}: sample(32) {row.figures['sample']['mean_us']:,.0f} µs mean")
    except Exception as exc:
        row.error = f"{type(exc).__name__}: {exc}"[:200]
        log(f"   {adapter.name}: error {row.error}")
    finally:
        if buf is not None:
            with contextlib.suppress(Exception):
                adapter.close(buf)
        buf = None
        gc.collect()
        if folder is not None:
            shutil.rmtree(folder, ignore_errors=True)
    return row


def note_of(adapter: Adapter) -> dict[str, Any]:
    return {"note": adapter.note}


# -- the report -------------------------------------------------------------------------------


def _us(x: float | None) -> str:
    return "-" if x is None else (f"{x:,.0f}" if x >= 100 else f"{x:.1f}")


def _rate(x: float | None) -> str:
    if x is None:
        return "-"
    return f"{x / 1e3:,.1f} k" if x >= 1e3 else f"{x:.0f}"


def markdown(rows: list[Row], info: dict[str, Any]) -> str:
    """The results table, then replaybuf against each anchor."""
    out = [
        f"Measured {info['date']} on {info['machine']}, load average {info['load']}; "
        f"`{info['command']}`.",
        "",
        "| buffer | frames | where | fill frames/s | fill + flush frames/s | single add µs | "
        "sample(32) µs mean | median | p90 | resident before sampling | "
        "frame-stack-4 read of 32 µs |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        f = r.figures
        if r.error:
            out.append(f"| {r.library} | {r.frames:,} | {r.where} | error: {r.error} |" + " |" * 7)
            continue
        s, st, ev = f.get("sample", {}), f.get("stack"), f.get("eviction")
        out.append(
            f"| {r.library} | {r.frames:,} | {r.where} | {_rate(f.get('fill_frames_per_s'))} | "
            f"{_rate(f.get('fill_and_flush_frames_per_s'))} | {_us(f.get('single_add_us'))} | "
            f"{_us(s.get('mean_us'))} | {_us(s.get('median_us'))} | {_us(s.get('p90_us'))} | "
            f"{'-' if ev is None else format(ev['resident_fraction'], '.1%')} | "
            f"{'-' if st is None else _us(st['mean_us'])} |"
        )
    big = [r for r in rows if r.where == "disk" and not r.error]
    ours = next((r for r in big if r.library == "replaybuf"), None)
    if ours is not None:
        out += [
            "",
            "replaybuf against each anchor on disk (above 1×: replaybuf faster):",
            "",
            "| anchor | fill | fill + flush | single add | sample(32) mean |",
            "|---|---|---|---|---|",
        ]
        for r in big:
            if r is ours:
                continue
            a, b = ours.figures, r.figures

            def ratio(key: str, higher_better: bool, a: Any = a, b: Any = b) -> str:
                x, y = a.get(key), b.get(key)
                if isinstance(x, dict):
                    x, y = x["mean_us"], y["mean_us"]
                if not x or not y:
                    return "-"
                return f"{(x / y) if higher_better else (y / x):.2f}×"

            out.append(
                f"| {r.library} | {ratio('fill_frames_per_s', True)} | "
                f"{ratio('fill_and_flush_frames_per_s', True)} | "
                f"{ratio('single_add_us', False)} | {ratio('sample', False)} |"
            )
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--frames", type=int, default=4_000_000, help="frames of the on-disk buffers")
    ap.add_argument(
        "--ram-frames", type=int, default=1_000_000, help="frames of the RAM / page-cache buffers"
    )
    ap.add_argument("--dir", default="/work/bench/memmap", help="where the buffers' files go")
    ap.add_argument("--adds", type=int, default=50_000, help="timed single adds per buffer")
    ap.add_argument(
        "--samples",
        type=int,
        default=100,
        help="timed sample(32) calls per buffer (and stack reads)",
    )
    ap.add_argument("--pool", type=int, default=20_000, help="distinct random frames cycled")
    ap.add_argument("--libs", default=",".join(LIBRARIES), help="libraries on disk")
    ap.add_argument("--no-ram", action="store_true", help="skip the RAM / page-cache rows")
    ap.add_argument("--out", default=str(BENCH_DIR / "results-memmap"), help="output prefix")
    args = ap.parse_args(argv)
    libs = [x for x in args.libs.split(",") if x]
    bad = set(libs) - set(LIBRARIES)
    if bad:
        ap.error(f"unknown libraries {sorted(bad)}; choose from {', '.join(LIBRARIES)}")
    for name, value in (("--frames", args.frames), ("--ram-frames", args.ram_frames)):
        if value < BATCH * 4:
            ap.error(f"{name} must be at least {BATCH * 4}")
    if os.path.exists(args.dir) and os.listdir(args.dir):
        ap.error(f"{args.dir} is not empty (a run left files? delete them first)")

    origin = ensure_replaybuf_importable()
    threads = single_threaded_torch()

    def log(msg: str) -> None:
        print(msg, flush=True)

    os.makedirs(args.dir, exist_ok=True)
    log(f"replaybuf from {origin}; torch threads {threads}; files in {args.dir}")
    episodes = episodes_of_pool(args.pool)
    load_start = _loadavg()
    started = time.perf_counter()
    rows: list[Row] = []
    factories = {"replaybuf": lambda: replaybuf_adapter("memmap"), "cpprb": cpprb_adapter}
    factories["torchrl"] = torchrl_adapter
    try:
        if not args.no_ram:
            for storage, cold_folder in (("ram", None), ("memmap", "ram-size")):
                ad = replaybuf_adapter(storage)
                folder = None if cold_folder is None else os.path.join(args.dir, cold_folder)
                log(f"== replaybuf, storage={storage!r}, {args.ram_frames:,} frames")
                prepared = {id(ep): ad.prepare(ep) for ep in episodes}
                row = measure(
                    ad,
                    args.ram_frames,
                    folder,
                    episodes,
                    prepared,
                    args.adds,
                    args.samples,
                    False,
                    log,
                )
                if storage == "memmap":
                    row.library = "replaybuf (memmap)"
                rows.append(row)
        for name in libs:
            try:
                ad = factories[name]()
            except Exception as exc:
                rows.append(Row(name, args.frames, "disk", error=f"{type(exc).__name__}: {exc}"))
                continue
            log(f"== {name}, {args.frames:,} frames on disk")
            prepared = {id(ep): ad.prepare(ep) for ep in episodes}
            folder = os.path.join(args.dir, name)
            rows.append(
                measure(
                    ad, args.frames, folder, episodes, prepared, args.adds, args.samples, True, log
                )
            )
            del prepared
    finally:
        for name in os.listdir(args.dir) if os.path.isdir(args.dir) else ():
            shutil.rmtree(os.path.join(args.dir, name), ignore_errors=True)
        with contextlib.suppress(OSError):
            os.rmdir(args.dir)
    elapsed = time.perf_counter() - started
    import platform

    import cpprb  # noqa: F401

    from rbbench.libs import dist_version

    info = {
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "machine": f"{os.cpu_count()} cores, "
        f"{os.sysconf('SC_PAGE_SIZE') * os.sysconf('SC_PHYS_PAGES') / 2**30:.1f} GiB RAM, "
        f"Python {platform.python_version()}",
        "versions": {d: dist_version(d) for d in ("replaybuf", "cpprb", "torchrl", "torch")},
        "load": f"{load_start} at start, {_loadavg()} at end",
        "command": "benchmarks/.venv/bin/python benchmarks/memmap_bench.py"
        + "".join(f" {a}" for a in (argv if argv is not None else sys.argv[1:])),
        "repo": git_describe(),
        "elapsed_s": round(elapsed, 1),
    }
    md = markdown(rows, info)
    print("\n" + md)
    Path(args.out + ".md").write_text(md, encoding="utf-8")
    doc = {"info": info, "rows": [r.__dict__ for r in rows], "args": vars(args)}
    Path(args.out + ".json").write_text(json.dumps(doc, indent=2, default=str), encoding="utf-8")
    log(f"wrote {args.out}.md and .json ({elapsed:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
