"""An Atari replay buffer in a fraction of the memory: ``compress="lz4"``.

Plays an Atari game with ale-py (a random policy, frame skip 4, the grayscale
maximum of the last two skipped screens resized to 84×84, as DQN's
preprocessing does) and stores the frames twice: in a plain
``ReplayBuffer(stack_num=4, ignore_obs_next=True)``, which keeps each frame
once (about 7 KB a transition), and in the same buffer with
``compress="lz4"``. It prints what each holds per transition (``nbytes``), the
process's memory (RSS) after each fill, what a 10⁶-transition buffer would
take, and the time of ``sample(32)`` (4-frame stacks and their next stacks),
then checks that both buffers sample the same indices and return the same
bytes.

Run it with::

    pip install "replaybuf[compress]" "ale-py>=0.9"   # ale-py ships the ROMs
    python examples/atari_memory.py                   # Pong, 20,000 transitions
    python examples/atari_memory.py --game ms_pacman --steps 50000
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from replaybuf import ReplayBuffer

SIDE = 84


def play(game: str, steps: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``steps`` preprocessed frames of ``game`` and where its games end."""
    from ale_py import ALEInterface, LoggerMode, roms

    ALEInterface.setLoggerMode(LoggerMode.Error)
    ale = ALEInterface()
    ale.setInt("random_seed", seed)
    ale.setFloat("repeat_action_probability", 0.0)
    ale.loadROM(roms.get_rom_path(game))
    actions = ale.getMinimalActionSet()
    rng = np.random.default_rng(seed)
    h, w = ale.getScreenDims()

    def weights(n_in: int) -> np.ndarray:  # bilinear resampling to SIDE pixels
        pos = np.clip((np.arange(SIDE) + 0.5) * n_in / SIDE - 0.5, 0, n_in - 1)
        lo = np.floor(pos).astype(int)
        hi = np.minimum(lo + 1, n_in - 1)
        out = np.zeros((SIDE, n_in))
        out[np.arange(SIDE), lo] += 1 - (pos - lo)
        out[np.arange(SIDE), hi] += pos - lo
        return out

    wy, wx = weights(h), weights(w)
    screens = np.empty((2, h, w), dtype=np.uint8)
    frames = np.empty((steps, SIDE, SIDE), dtype=np.uint8)
    ends = np.zeros(steps, dtype=bool)
    for t in range(steps):
        action = actions[rng.integers(len(actions))]
        for k in range(4):
            ale.act(action)
            if k >= 2:
                ale.getScreenGrayscale(screens[k - 2])
        frames[t] = np.clip(np.rint(wy @ screens.max(axis=0) @ wx.T), 0, 255).astype(np.uint8)
        if ale.game_over():
            ends[t] = True
            ale.reset_game()
    return frames, ends


def rss() -> int:
    """This process's resident memory in bytes (Linux; 0 elsewhere)."""
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        return 0


def fill(compress: str | None, frames: np.ndarray, ends: np.ndarray) -> ReplayBuffer:
    buf = ReplayBuffer(len(frames), stack_num=4, ignore_obs_next=True, compress=compress)
    for t in range(len(frames)):
        buf.add(
            {
                "obs": frames[t],
                "act": t % 6,
                "rew": 0.0,
                "terminated": bool(ends[t]),
                "truncated": t == len(frames) - 1,
            }
        )
    return buf


def sample_us(buf: ReplayBuffer, calls: int = 300) -> float:
    for _ in range(20):
        buf.sample(32)
    start = time.perf_counter()
    for _ in range(calls):
        buf.sample(32)
    return (time.perf_counter() - start) / calls * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--game", default="pong")
    parser.add_argument("--steps", type=int, default=20_000)
    args = parser.parse_args()
    start = time.perf_counter()
    frames, ends = play(args.game, args.steps)
    print(f"{args.game}: {args.steps:,} frames in {time.perf_counter() - start:.0f} s")
    fill(None, frames[:300], ends[:300])  # the kernels compile outside the measurements
    fill("lz4", frames[:300], ends[:300])
    buffers = {}
    for name, compress in (("plain", None), ("lz4", "lz4")):
        before = rss()
        start = time.perf_counter()
        buf = fill(compress, frames, ends)
        spent = time.perf_counter() - start
        grown = rss() - before
        buffers[name] = buf
        per = buf.nbytes / args.steps
        print(
            f"{name:>5}: {per:8,.0f} B/transition (RSS grew {grown / args.steps:8,.0f} B), "
            f"10^6 transitions: {per * 1e6 / 2**30:5.2f} GiB; add {spent / args.steps * 1e6:5.1f} "
            f"us, sample(32) {sample_us(buf):5.0f} us"
        )
    plain, packed = buffers["plain"], buffers["lz4"]
    for _ in range(20):
        (a, i), (b, j) = plain.sample(32), packed.sample(32)
        assert np.array_equal(i, j)
        assert np.array_equal(a.obs, b.obs) and np.array_equal(a.obs_next, b.obs_next)
    print(f"same indices and bytes; saved {plain.nbytes / packed.nbytes:.1f}x")


if __name__ == "__main__":
    main()
