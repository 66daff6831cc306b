"""Worker processes of the memory-mapped and shared buffer tests (importable by spawn).

Every row a worker adds is derived from one counter ``k`` and its lane, so a
test can tell a whole transition from a torn one: ``obs == k``,
``obs_next == k + 1``, ``act == k``, ``rew == k``, ``info.lane == lane`` and
episodes of ``EPISODE`` steps (``terminated`` at ``k % EPISODE == EPISODE - 1``).
"""

from __future__ import annotations

import os
import sys
from typing import Any

import numpy as np

EPISODE = 7
OBS = 12


def check_whole(buf: Any) -> None:
    """Every stored transition is whole; pointers and episode statistics agree with the data."""
    lanes = buf._lanes
    lanes.check_state(lanes.state_dict())
    buf.sampler.check_loaded()
    for lane in range(lanes.num):
        order = lanes.lane_order(lane)
        if not order.size:
            continue
        k = buf.act[order]
        np.testing.assert_array_equal(np.diff(k), 1)  # no hole, nothing torn out of order
        np.testing.assert_array_equal(buf.obs[order], np.repeat(k[:, None], buf.obs.shape[1], 1))
        np.testing.assert_array_equal(buf.obs_next[order][:, 0], k + 1)
        np.testing.assert_array_equal(buf.rew[order], k)
        np.testing.assert_array_equal(buf.terminated[order], k % EPISODE == EPISODE - 1)
        np.testing.assert_array_equal(buf.done[order], buf.terminated[order])
        np.testing.assert_array_equal(buf.info.lane[order], lane)
        newest = int(k[-1])
        assert int(lanes.newest()[lane]) == order[-1]
        begun = newest + 1 - (newest + 1) % EPISODE  # first step of the running episode
        assert int(lanes.ep_len[lane]) == newest + 1 - begun
        assert float(lanes.returns[lane, 0]) == float(sum(range(begun, newest + 1)))


def row(k: int, lane: int, rows: int | None = None) -> dict[str, Any]:
    """The transition ``k`` of ``lane`` (``rows``: stacked for a many-lane add)."""
    one = {
        "obs": np.full(OBS, k, dtype=np.float32),
        "obs_next": np.full(OBS, k + 1, dtype=np.float32),
        "act": np.int64(k),
        "rew": float(k),
        "terminated": k % EPISODE == EPISODE - 1,
        "truncated": False,
        "info": {"lane": np.int64(lane)},
    }
    if rows is None:
        return one
    return {
        "obs": one["obs"][None],
        "obs_next": one["obs_next"][None],
        "act": np.array([k]),
        "rew": np.array([float(k)]),
        "terminated": np.array([one["terminated"]]),
        "truncated": np.array([False]),
        "info": {"lane": np.array([lane])},
    }


def add_forever(buf: Any, lane: int | None, start: int, update: bool = False) -> None:
    """Add rows ``start, start + 1, ...`` to ``lane`` (None: a one-lane buffer) until killed."""
    k = start
    while True:
        if lane is None:
            buf.add(row(k, 0))
        else:
            buf.add(row(k, lane, 1), buffer_ids=[lane])
        if update and k % 5 == 0 and len(buf):
            _, idx = buf.sample(8)
            buf.update_weight(idx, np.random.default_rng(k).random(8) + 0.1)
        k += 1
        if k == start + 50:
            print("ready", flush=True)


def add_count(buf: Any, lane: int, count: int) -> None:
    """Add ``count`` rows to ``lane`` of a shared buffer, then close the handle."""
    for k in range(count):
        buf.add(row(k, lane, 1), buffer_ids=[lane])
    buf.close()


def child_main() -> None:
    """``python _file_workers.py KIND DIR``: build (or reopen) a buffer and add until killed."""
    kind, folder = sys.argv[1], sys.argv[2]
    from replaybuf import ComposedReplayBuffer, PrioritizedVectorReplayBuffer, ReplayBuffer

    if os.path.exists(os.path.join(folder, "replaybuf.json")):
        buf: Any = ComposedReplayBuffer.open(folder)
        start = int(np.max(buf.act)) + 1 if len(buf) else 0
    elif kind == "plain":
        buf, start = ReplayBuffer(40, storage="memmap", path=folder), 0
    else:
        buf = PrioritizedVectorReplayBuffer(
            60, 2, alpha=0.6, beta=0.4, storage="memmap", path=folder
        )
        start = 0
    if kind == "plain":
        add_forever(buf, None, start)
    else:
        add_forever(buf, 1, start, update=True)


if __name__ == "__main__":
    child_main()
