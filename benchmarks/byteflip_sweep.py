"""Byte-flip sweep: corrupt saved buffer files one byte at a time and check nothing slips by.

Usage (from the repository root)::

    python benchmarks/byteflip_sweep.py                 # 2000 flips per kind, seed 0
    python benchmarks/byteflip_sweep.py --flips 500 --seed 3 --out byteflip.md

For each kind of buffer (plain, vector with strings and nested info,
prioritized vector, hindsight) a file is saved; then, for seeded random byte
positions, a copy with that byte inverted is loaded. Every outcome is one of:

- *detected*: the load raised ``BufferFileError``;
- *unchanged*: the load gave exactly the original state (the byte was free
  space, padding, or a row of an empty slot);
- *silent*: the load gave a different state without an error. The promise is
  that this never happens;
- *crash*: the process died (libhdf5 itself can crash on some corrupted
  internal structures; loads run in child processes so the sweep goes on).

The suite runs a small seeded sample of this (``tests/test_file_safety.py``).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "src"))

_CHILD = r"""
import json, sys
sys.path.insert(0, sys.argv[4])
from replaybuf import ReplayBuffer, BufferFileError
from _state import assert_states_equal

def fn(ag, g):
    return -(abs(ag - g).sum(-1) > 0).astype(float)

path, positions = sys.argv[1], json.loads(sys.argv[2])
original = ReplayBuffer.load_hdf5(path, compute_reward_fn=fn).state_dict()
raw = open(path, "rb").read()
flipped = sys.argv[3]
for pos in positions:
    data = bytearray(raw)
    data[pos] ^= 0xFF
    with open(flipped, "wb") as fh:
        fh.write(data)
    try:
        state = ReplayBuffer.load_hdf5(flipped, compute_reward_fn=fn).state_dict()
    except BufferFileError:
        print(json.dumps([pos, "detected"]), flush=True)
        continue
    try:
        assert_states_equal(state, original)
        print(json.dumps([pos, "unchanged"]), flush=True)
    except AssertionError:
        print(json.dumps([pos, "silent"]), flush=True)
"""


def _buffers() -> dict[str, object]:
    from replaybuf import (
        Batch,
        HERReplayBuffer,
        PrioritizedVectorReplayBuffer,
        ReplayBuffer,
        VectorReplayBuffer,
    )

    rng = np.random.default_rng(0)
    plain = ReplayBuffer(64, stack_num=2)
    for t in range(80):
        plain.add(
            dict(obs=rng.random(6), act=t % 3, rew=float(t), terminated=t % 9 == 8, truncated=False)
        )
    vector = VectorReplayBuffer(60, 3, ignore_obs_next=True)
    prio = PrioritizedVectorReplayBuffer(60, 3, alpha=0.6, beta=0.4)
    for t in range(25):
        ts = np.arange(3) * 100 + t
        rows = Batch(
            obs=rng.random((3, 4)).astype(np.float32),
            act=ts,
            rew=rng.random(3),
            terminated=ts % 7 == 6,
            truncated=np.zeros(3, bool),
            info={"tag": np.array([f"s{x}" for x in ts], dtype=object), "n": {"k": ts * 2}},
        )
        vector.add(rows)
        prio.add(rows)
    prio.update_weight(np.arange(30), rng.random(30) + 0.1)

    def fn(ag: np.ndarray, g: np.ndarray) -> np.ndarray:
        return -(np.abs(ag - g).sum(-1) > 0).astype(float)

    her = HERReplayBuffer(40, fn, horizon=8)
    for t in range(50):
        ob = {"observation": [t, -t], "achieved_goal": [t % 5], "desired_goal": [3]}
        her.add(Batch(obs=ob, act=0, rew=-1.0, terminated=t % 8 == 7, truncated=False, obs_next=ob))
    return {"plain": plain, "vector": vector, "prioritized": prio, "hindsight": her}


def sweep(flips: int, seed: int, batch: int = 200) -> dict[str, dict[str, int]]:
    """Counts of outcomes per buffer kind."""
    results: dict[str, dict[str, int]] = {}
    rng = np.random.default_rng(seed)
    with tempfile.TemporaryDirectory() as tmp:
        for kind, buf in _buffers().items():
            path = os.path.join(tmp, f"{kind}.h5")
            buf.save_hdf5(path)  # type: ignore[attr-defined]
            size = os.path.getsize(path)
            positions = rng.choice(size, min(flips, size), replace=False).tolist()
            counts = {"detected": 0, "unchanged": 0, "silent": 0, "crash": 0}
            todo = list(positions)
            while todo:
                chunk, todo = todo[:batch], todo[batch:]
                done = subprocess.run(
                    [
                        sys.executable,
                        "-c",
                        _CHILD,
                        path,
                        json.dumps(chunk),
                        path + ".flip",
                        str(REPO / "tests"),
                    ],
                    capture_output=True,
                    text=True,
                    env={**os.environ, "PYTHONPATH": str(REPO / "src")},
                    check=False,
                )
                seen = [
                    json.loads(line) for line in done.stdout.splitlines() if line.startswith("[")
                ]
                for pos, outcome in seen:
                    counts[outcome] += 1
                    if outcome == "silent":
                        print(f"  SILENT: {kind} byte {pos}", flush=True)
                if len(seen) < len(chunk):  # the child died at chunk[len(seen)]
                    counts["crash"] += 1
                    todo = chunk[len(seen) + 1 :] + todo
            results[kind] = {"bytes": size, "flips": len(positions), **counts}
            print(f"{kind:12s} {results[kind]}", flush=True)
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--flips", type=int, default=2000, help="flips per buffer kind")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None, help="also write a markdown table here")
    args = ap.parse_args(argv)
    started = time.time()
    results = sweep(args.flips, args.seed)
    lines = [
        f"Byte-flip sweep: {args.flips} flips per kind, seed {args.seed} "
        f"({time.time() - started:.0f} s).",
        "",
        "| buffer | file bytes | flips | detected | unchanged | silent | crash |",
        "|---|---|---|---|---|---|---|",
    ]
    for kind, r in results.items():
        lines.append(
            f"| {kind} | {r['bytes']:,} | {r['flips']} | {r['detected']} | {r['unchanged']} "
            f"| {r['silent']} | {r['crash']} |"
        )
    print("\n".join(lines))
    if args.out:
        Path(args.out).write_text("\n".join(lines) + "\n", encoding="utf-8")
    return 1 if any(r["silent"] for r in results.values()) else 0


if __name__ == "__main__":
    raise SystemExit(main())
