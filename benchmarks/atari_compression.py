"""Atari frames in replay buffers: memory, sample(32) and add, compressed and not (issue 23).

Real frames: ale-py (ROMs ship with ale-py >= 0.9) plays each game with a
uniformly random policy, frame skip 4, the screen's grayscale maximum of the
last two skipped frames resized to 84×84 (bilinear weights, in NumPy), as
DQN's preprocessing does; a game over ends an episode. Frames are cached in
``--cache`` (one ``.npz`` per game), so a second run does not play again.

Each library stores ``--steps`` transitions of a game (the frames repeated in
order when ``--frames`` is smaller; each repetition ends with a truncation),
with 4-frame stacks and the next observation, in the way it offers:

- ``replaybuf``: ``ReplayBuffer(n, stack_num=4, ignore_obs_next=True)``: each
  frame once, stacks and ``obs_next`` gathered at sampling;
- ``replaybuf-lz4``: the same with ``compress="lz4"``;
- ``sb3``: Stable-Baselines3's ``ReplayBuffer(optimize_memory_usage=True)``
  of 4×84×84 stacked observations (the next one is the next slot's);
- ``cpprb``: ``ReplayBuffer(next_of="obs", stack_compress="obs")`` of
  84×84×4 stacks (each frame once, shared by the stacks);
- ``torchrl``: ``ReplayBuffer(storage=CompressedListStorage(n))`` of items
  holding the 4×84×84 stack and the next one (zstd per item, TorchRL's default).

Every (library, game) runs in a fresh process, so its resident memory (RSS)
is its own: *bytes/transition (RSS)* is the growth of the process's RSS from
before the buffer is made to after it is full, over ``--steps``; *reported* is
what the buffer says it holds (replaybuf's ``nbytes``, the arrays of SB3,
the compressed bytes of TorchRL's items). *add* is the mean time of the
library's add call alone (its input, the stacked observation or the row, is
built before the call), while the buffer fills (each add touches fresh memory) and
for ``FULL_ADDS`` more adds into the full buffer (each overwrites a slot);
*sample(32)* the median of ``--samples`` calls, each returning 32 stacks of 4
frames and their next stacks.

Run it with the benchmark venv plus ale-py (and zstandard for TorchRL's
default codec, lz4 for replaybuf's)::

    benchmarks/.venv/bin/python benchmarks/atari_compression.py      # 5 games, 10^5 each
    benchmarks/.venv/bin/python benchmarks/atari_compression.py --steps 20000 --frames 20000
    benchmarks/.venv/bin/python benchmarks/atari_compression.py --frames 20000 --side-by-side 20000
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parent
GAMES = ("pong", "breakout", "space_invaders", "ms_pacman", "seaquest")
LIBS = ("replaybuf", "replaybuf-lz4", "sb3", "cpprb", "torchrl")
STACK = 4
SIDE = 84
FULL_ADDS = 20_000


# -- frames -------------------------------------------------------------------------------------


def _weights(n_in: int, n_out: int) -> np.ndarray:
    """Bilinear resampling weights (n_out, n_in), pixel centres aligned."""
    pos = (np.arange(n_out) + 0.5) * n_in / n_out - 0.5
    lo = np.clip(np.floor(pos).astype(int), 0, n_in - 1)
    hi = np.clip(lo + 1, 0, n_in - 1)
    frac = np.clip(pos - lo, 0.0, 1.0)
    w = np.zeros((n_out, n_in))
    w[np.arange(n_out), lo] += 1 - frac
    w[np.arange(n_out), hi] += frac
    return w


def collect(game: str, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` preprocessed frames of ``game`` under a random policy, and where games end."""
    from ale_py import ALEInterface, LoggerMode, roms

    ALEInterface.setLoggerMode(LoggerMode.Error)
    ale = ALEInterface()
    ale.setInt("random_seed", seed)
    ale.setFloat("repeat_action_probability", 0.0)
    ale.loadROM(roms.get_rom_path(game))
    actions = ale.getMinimalActionSet()
    rng = np.random.default_rng(seed)
    h, w = ale.getScreenDims()
    wy, wx = _weights(h, SIDE), _weights(w, SIDE)
    screens = np.empty((2, h, w), dtype=np.uint8)
    frames = np.empty((n, SIDE, SIDE), dtype=np.uint8)
    ends = np.zeros(n, dtype=bool)
    for t in range(n):
        action = actions[rng.integers(len(actions))]
        for k in range(4):
            ale.act(action)
            if k >= 2:
                ale.getScreenGrayscale(screens[k - 2])
        top = screens.max(axis=0).astype(np.float64)
        frames[t] = np.clip(np.rint(wy @ top @ wx.T), 0, 255).astype(np.uint8)
        if ale.game_over():
            ends[t] = True
            ale.reset_game()
    return frames, ends


def cached_frames(cache: Path, game: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    path = cache / f"{game}-{n}.npz"
    if not path.exists():
        cache.mkdir(parents=True, exist_ok=True)
        frames, ends = collect(game, n)
        tmp = path.with_suffix(".tmp.npz")
        np.savez(tmp, frames=frames, ends=ends)
        os.replace(tmp, path)
    with np.load(path) as data:  # read whole into memory (not mapped: RSS is measured)
        return data["frames"], data["ends"]


# -- one library in its own process ----------------------------------------------------------------


def rss() -> int:
    """This process's resident bytes (Linux)."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class Steps:
    """The transitions fed to every library: frame, action, reward, ends, stacks."""

    def __init__(self, frames: np.ndarray, ends: np.ndarray, steps: int) -> None:
        self.frames, self.ends, self.steps = frames, ends, steps
        rng = np.random.default_rng(1)
        self.acts = rng.integers(0, 6, steps)
        self.rews = rng.choice([0.0, 0.0, 0.0, 1.0], steps)
        self.stack = np.zeros((STACK, SIDE, SIDE), dtype=np.uint8)
        self.next_stack = np.zeros_like(self.stack)

    def frame(self, t: int) -> np.ndarray:
        return self.frames[t % self.frames.shape[0]]

    def flags(self, t: int) -> tuple[bool, bool]:
        i = t % self.frames.shape[0]
        term = bool(self.ends[i])
        return term, not term and i == self.frames.shape[0] - 1

    def stacks(self, t: int, first: bool) -> tuple[np.ndarray, np.ndarray]:
        """The 4-frame stack at ``t`` and the next one (the first frame repeated at an
        episode's start, as frame-stack wrappers pad)."""
        if first:
            self.stack[:] = self.frame(t)
        else:
            self.stack[:-1] = self.stack[1:]
            self.stack[-1] = self.frame(t)
        self.next_stack[:-1] = self.stack[1:]
        self.next_stack[-1] = self.frame(t + 1)
        return self.stack, self.next_stack


def _replaybuf(n: int, compress: str | None) -> Any:
    from replaybuf import ReplayBuffer

    buf = ReplayBuffer(n, stack_num=STACK, ignore_obs_next=True, compress=compress)

    def make(s: Steps, t: int, first: bool) -> Any:
        term, trunc = s.flags(t)
        row = {"obs": s.frame(t), "act": int(s.acts[t]), "rew": float(s.rews[t])}
        return {**row, "terminated": term, "truncated": trunc}

    def sample() -> tuple[np.ndarray, np.ndarray]:
        batch, _ = buf.sample(32)
        return batch.obs, batch.obs_next

    return make, buf.add, sample, lambda: buf.nbytes


def _sb3(n: int) -> Any:
    from gymnasium import spaces
    from stable_baselines3.common.buffers import ReplayBuffer

    space = spaces.Box(0, 255, (STACK, SIDE, SIDE), np.uint8)
    rb = ReplayBuffer(
        n + 1, space, spaces.Discrete(6), device="cpu",
        optimize_memory_usage=True, handle_timeout_termination=False,
    )  # fmt: skip
    empty = [{}]

    def make(s: Steps, t: int, first: bool) -> Any:
        obs, nxt = s.stacks(t, first)
        term, trunc = s.flags(t)
        return (obs[None], nxt[None], np.array([[s.acts[t]]]), np.array([s.rews[t]]),
                np.array([term or trunc]), empty)  # fmt: skip

    def sample() -> tuple[Any, Any]:
        got = rb.sample(32)
        return got.observations, got.next_observations

    def nbytes() -> int:
        return sum(a.nbytes for a in (rb.observations, rb.actions, rb.rewards, rb.dones))

    return make, lambda args: rb.add(*args), sample, nbytes


def _cpprb(n: int) -> Any:
    import cpprb

    rb = cpprb.ReplayBuffer(
        n,
        {"obs": {"shape": (SIDE, SIDE, STACK), "dtype": np.ubyte}, "act": {"dtype": np.ubyte},
         "rew": {}, "done": {}},
        next_of="obs", stack_compress="obs",
    )  # fmt: skip

    def make(s: Steps, t: int, first: bool) -> Any:
        obs, nxt = s.stacks(t, first)
        term, trunc = s.flags(t)
        row = {"obs": np.moveaxis(obs, 0, -1), "next_obs": np.moveaxis(nxt, 0, -1)}
        return {**row, "act": s.acts[t], "rew": s.rews[t], "done": term or trunc}, term or trunc

    def add(args: Any) -> None:
        rb.add(**args[0])
        if args[1]:
            rb.on_episode_end()

    def sample() -> tuple[Any, Any]:
        got = rb.sample(32)
        return got["obs"], got["next_obs"]

    return make, add, sample, lambda: 0


def _torchrl(n: int) -> Any:
    import torch
    from tensordict import TensorDict
    from torchrl.data import CompressedListStorage, ReplayBuffer

    rb = ReplayBuffer(storage=CompressedListStorage(n), batch_size=32)

    def make(s: Steps, t: int, first: bool) -> Any:
        obs, nxt = s.stacks(t, first)
        term, trunc = s.flags(t)
        return TensorDict(
            {
                "obs": torch.from_numpy(obs.copy()),
                "action": torch.tensor(int(s.acts[t])),
                "next": {
                    "obs": torch.from_numpy(nxt.copy()),
                    "reward": torch.tensor(float(s.rews[t])),
                    "done": torch.tensor(term or trunc),
                },
            },
            batch_size=[],
        )

    def sample() -> tuple[Any, Any]:
        got = rb.sample()
        return got["obs"], got["next", "obs"]

    def size(node: Any) -> int:
        if isinstance(node, torch.Tensor):
            return node.numel() * node.element_size()
        if isinstance(node, dict):
            return sum(size(v) for v in node.values())
        if hasattr(node, "values"):  # a TensorDict of compressed leaves
            return sum(size(v) for v in node.values(True, True))
        return len(node) if isinstance(node, bytes | bytearray) else 0

    def nbytes() -> int:  # the compressed items' bytes (no Python object overhead)
        return sum(size(item) for item in rb.storage._storage if item is not None)

    return make, rb.add, sample, nbytes


def _timed_adds(make: Any, add: Any, s: Steps, count: int, first: bool) -> tuple[float, bool]:
    """Add steps ``0..count-1`` of ``s``; the seconds spent in the add calls alone, and
    whether the next step starts an episode."""
    spent = 0.0
    for t in range(count):
        args = make(s, t, first)
        start = time.perf_counter()
        add(args)
        spent += time.perf_counter() - start
        term, trunc = s.flags(t)
        first = term or trunc
    return spent, first


def worker(lib: str, game: str, cache: Path, frames_n: int, steps: int, samples: int) -> dict:
    frames, ends = cached_frames(cache, game, frames_n)
    build = {
        "replaybuf": lambda n: _replaybuf(n, None),
        "replaybuf-lz4": lambda n: _replaybuf(n, "lz4"),
        "sb3": _sb3,
        "cpprb": _cpprb,
        "torchrl": _torchrl,
    }[lib]
    # Warm up on a scratch buffer first (imports, replaybuf's compiled kernels and its
    # layout's commit, which its first 64 adds plan), outside the memory and the timings.
    warm = Steps(frames, ends, 400)
    make, add, sample, _ = build(300)
    first = True
    for t in range(400):
        add(make(warm, t, first))
        first = any(warm.flags(t))
    sample()
    del make, add, sample
    s = Steps(frames, ends, steps)
    base = rss()
    make, add, sample, nbytes = build(steps)
    spent, first = _timed_adds(make, add, s, steps, True)
    grown = rss() - base
    # Adds into the full buffer (every one overwrites a slot whose pages are touched
    # already): what a training run does after its first fill.
    refill = min(steps, FULL_ADDS)
    spent_full, _ = _timed_adds(make, add, s, refill, first)
    obs, nxt = sample()
    shape = tuple(np.shape(obs))
    assert shape[:1] == (32,) and tuple(np.shape(nxt)) == shape
    for _ in range(20):
        sample()
    times = []
    for _ in range(samples):
        start = time.perf_counter()
        sample()
        times.append(time.perf_counter() - start)
    return {
        "lib": lib,
        "game": game,
        "steps": steps,
        "rss_per_transition": grown / steps,
        "reported_per_transition": nbytes() / steps,
        "add_us": spent / steps * 1e6,
        "add_full_us": spent_full / refill * 1e6,
        "sample32_us": statistics.median(times) * 1e6,
        "obs_shape": list(np.shape(obs)),
    }


def side_by_side(
    game: str, cache: Path, frames_n: int, slots: int, rounds: int, storage: str = "ram"
) -> str:
    """replaybuf plain and ``compress="lz4"`` in one process: both filled with ``slots``
    transitions, then rounds of ``slots // 2`` adds into the full buffer and 200
    ``sample(32)`` calls, alternating; CPU time, best round. A table row. ``storage``:
    ``ram``, ``shared`` or ``memmap`` (in a scratch folder, removed after)."""
    import shutil
    import tempfile

    from replaybuf import ReplayBuffer

    frames, ends = cached_frames(cache, game, frames_n)
    n = frames.shape[0]
    rows = [
        {
            "obs": frames[t % n],
            "act": t % 6,
            "rew": 0.0,
            "terminated": bool(ends[t % n]),
            "truncated": t % n == n - 1,
        }
        for t in range(2 * slots)
    ]
    scratch = tempfile.mkdtemp(prefix="replaybuf-atari-") if storage == "memmap" else None
    bufs = {}
    for c in (None, "lz4"):
        where = {"path": os.path.join(scratch, str(c))} if scratch else {}
        bufs[c] = ReplayBuffer(
            slots, stack_num=STACK, ignore_obs_next=True, compress=c, storage=storage, **where
        )
    for buf in bufs.values():
        for r in rows[:slots]:
            buf.add(r)
    best: dict[tuple[str, Any], float] = {}
    half = slots // 2
    for k in range(rounds):
        part = rows[slots + (k % 2) * half : slots + (k % 2) * half + half]
        for c, buf in bufs.items():
            start = time.process_time()
            for r in part:
                buf.add(r)
            add = (time.process_time() - start) / len(part) * 1e6
            start = time.process_time()
            for _ in range(200):
                buf.sample(32)
            smp = (time.process_time() - start) / 200 * 1e6
            best[("add", c)] = min(best.get(("add", c), add), add)
            best[("sample", c)] = min(best.get(("sample", c), smp), smp)
    for buf in bufs.values():
        buf.close()
    if scratch:
        shutil.rmtree(scratch, ignore_errors=True)
    a0, a1 = best[("add", None)], best[("add", "lz4")]
    s0, s1 = best[("sample", None)], best[("sample", "lz4")]
    adds = f"{a0:.1f} / {a1:.1f} | {a1 / a0:.2f}x"
    samples = f"{s0:.0f} / {s1:.0f} | {s1 / s0:.2f}x"
    return f"| {game} ({storage}) | {adds} | {samples} |"


# -- the run ---------------------------------------------------------------------------------------


def table(results: list[dict], games: list[str], libs: list[str]) -> str:
    by = {(r["game"], r["lib"]): r for r in results}
    lines = []
    for title, key, fmt in (
        ("bytes/transition (RSS growth)", "rss_per_transition", "{:,.0f}"),
        ("bytes/transition (reported by the buffer)", "reported_per_transition", "{:,.0f}"),
        ("sample(32), 4-stacks and next stacks, µs (median)", "sample32_us", "{:,.0f}"),
        ("add, µs per transition (the call alone), filling", "add_us", "{:,.1f}"),
        ("add, µs per transition, into the full buffer", "add_full_us", "{:,.1f}"),
    ):
        lines += [f"**{title}**", "", "| game | " + " | ".join(libs) + " |"]
        lines.append("|---" * (len(libs) + 1) + "|")
        for game in [*games, "mean"]:
            cells = []
            for lib in libs:
                if game == "mean":
                    vals = [by[(g, lib)].get(key) for g in games if (g, lib) in by]
                    ok = [v for v in vals if v is not None]
                    value = statistics.fmean(ok) if ok and len(ok) == len(games) else None
                else:
                    r = by.get((game, lib))
                    value = None if r is None else r.get(key)
                if value is None:
                    cells.append(by.get((game, lib), {}).get("error", "error"))
                elif key == "reported_per_transition" and value == 0:
                    cells.append("–")
                else:
                    cells.append(fmt.format(value))
            lines.append(f"| {game} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def targets(results: list[dict], games: list[str]) -> str:
    by = {(r["game"], r["lib"]): r for r in results}

    def mean(lib: str, key: str) -> float:
        return statistics.fmean(by[(g, lib)][key] for g in games)

    try:
        packed = mean("replaybuf-lz4", "reported_per_transition")
        ratio_s = mean("replaybuf-lz4", "sample32_us") / mean("replaybuf", "sample32_us")
        ratio_a = mean("replaybuf-lz4", "add_us") / mean("replaybuf", "add_us")
        ratio_f = mean("replaybuf-lz4", "add_full_us") / mean("replaybuf", "add_full_us")
    except KeyError as exc:
        return f"targets: not measured ({exc})"
    lines = [
        f"- bytes/transition, compressed (five-game mean): {packed:,.0f} (target <= 600)",
        f"- sample(32) compressed / uncompressed: {ratio_s:.2f}x (target <= 2x)",
        f"- add compressed / uncompressed, filling: {ratio_a:.2f}x (target <= 1.5x)",
        f"- add compressed / uncompressed, full buffer: {ratio_f:.2f}x (target <= 1.5x)",
    ]
    if all((g, "torchrl") in by for g in games):
        vs = mean("replaybuf-lz4", "sample32_us") / mean("torchrl", "sample32_us")
        lines.append(f"- sample(32) compressed / TorchRL CompressedListStorage: {vs:.2f}x (< 1)")
    for g in games:
        if (g, "replaybuf-lz4") in by and (g, "replaybuf") in by:
            a, b = by[(g, "replaybuf-lz4")], by[(g, "replaybuf")]
            lines.append(
                f"- {g}: {a['reported_per_transition']:,.0f} B, sample "
                f"{a['sample32_us'] / b['sample32_us']:.2f}x, add {a['add_us'] / b['add_us']:.2f}x"
                f" (full buffer {a['add_full_us'] / b['add_full_us']:.2f}x)"
            )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--games", default=",".join(GAMES))
    parser.add_argument("--libs", default=",".join(LIBS))
    parser.add_argument("--steps", type=int, default=100_000, help="transitions per game")
    parser.add_argument("--frames", type=int, default=0, help="frames played (default: steps)")
    parser.add_argument("--samples", type=int, default=300, help="sample(32) calls timed")
    parser.add_argument("--cache", type=Path, default=Path("/tmp/replaybuf-atari-frames"))
    parser.add_argument("--out", type=Path, default=HERE / "results-atari")
    parser.add_argument("--worker", nargs=2, metavar=("LIB", "GAME"), help=argparse.SUPPRESS)
    parser.add_argument(
        "--side-by-side",
        type=int,
        default=0,
        metavar="SLOTS",
        help="only replaybuf plain and lz4 in one process (SLOTS-slot buffers, full): "
        "add and sample(32) in alternating rounds, CPU time, best of 6",
    )
    parser.add_argument("--storage", default="ram", choices=("ram", "shared", "memmap"),
                        help="the buffers' storage in --side-by-side")  # fmt: skip
    args = parser.parse_args()
    frames_n = args.frames or args.steps
    if args.side_by_side:
        print("| game | add plain / lz4, µs (full buffer) | add ratio | sample(32) plain / lz4, "
              "µs | sample ratio |\n|---|---|---|---|---|")  # fmt: skip
        for game in args.games.split(","):
            row = side_by_side(game, args.cache, frames_n, args.side_by_side, 6, args.storage)
            print(row, flush=True)
        return
    if args.worker:
        result = worker(*args.worker, args.cache, frames_n, args.steps, args.samples)
        print("RESULT " + json.dumps(result), flush=True)
        return
    games, libs = args.games.split(","), args.libs.split(",")
    results = []
    for game in games:
        start = time.perf_counter()
        cached_frames(args.cache, game, frames_n)  # play once, before any worker
        print(f"{game}: {frames_n} frames ready ({time.perf_counter() - start:.0f} s)", flush=True)
        for lib in libs:
            cmd = [sys.executable, __file__, "--worker", lib, game, "--steps", str(args.steps),
                   "--frames", str(frames_n), "--samples", str(args.samples),
                   "--cache", str(args.cache)]  # fmt: skip
            proc = subprocess.run(cmd, capture_output=True, text=True)
            lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
            if proc.returncode or not lines:
                tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
                results.append({"lib": lib, "game": game, "error": f"error: {tail[0][:80]}"})
                print(f"  {lib}: {results[-1]['error']}", flush=True)
                continue
            results.append(json.loads(lines[-1][len("RESULT ") :]))
            r = results[-1]
            print(f"  {lib}: {r['rss_per_transition']:,.0f} B RSS, {r['sample32_us']:,.0f} µs "
                  f"sample(32), {r['add_us']:.1f} µs add", flush=True)  # fmt: skip
    ok = [r for r in results if "error" not in r]
    load = os.getloadavg()
    head = (f"# Atari frames in replay buffers\n\n{args.steps:,} transitions per game "
            f"({frames_n:,} frames played), load average {load[0]:.1f} at the end.\n")  # fmt: skip
    text = head + "\n" + table(results, games, libs) + "\n" + targets(ok, games) + "\n"
    args.out.with_suffix(".md").write_text(text, encoding="utf-8")
    args.out.with_suffix(".json").write_text(json.dumps(results, indent=1), encoding="utf-8")
    print(text)


if __name__ == "__main__":
    main()
