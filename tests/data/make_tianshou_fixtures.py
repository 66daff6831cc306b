"""Write the Tianshou 2.0.1 buffer files under ``tests/data/tianshou_2.0.1`` and their expectations.

Run it with a venv that holds the reference (``tianshou==2.0.1``; replaybuf is not needed)::

    /tmp/ts/venv/bin/python tests/data/make_tianshou_fixtures.py [NAME ...]

Each file is saved by the reference's own ``save_hdf5``; ``expected.json`` records, from
the reference objects, what replaybuf must read back: the lanes' pointers and running
episode statistics, every column, the generators' states and the priorities.
``tests/test_tianshou_files.py`` imports :func:`build` and :func:`describe` from here to
make and check the same buffers in the test run as well.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

OUT = Path(__file__).parent / "tianshou_2.0.1"
# The buffers committed as fixtures (the test run makes every kind of build()).
COMMITTED = ("plain", "vector", "prioritized_vector", "her", "prioritized_f32")


def her_reward(achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """A sparse goal reward (module level, so that the reference can pickle it)."""
    return -(np.abs(achieved - desired).sum(-1) > 0.5).astype(np.float64)


def _step(
    t: int, lanes: int, rng: np.random.RandomState, rew_dtype: Any = np.float64
) -> dict[str, Any]:
    return {
        "obs": rng.rand(lanes, 3).astype(np.float32) + t,
        "act": np.arange(lanes) + t,
        "rew": rng.rand(lanes).astype(rew_dtype),
        "terminated": np.array([(t + j) % 5 == 4 for j in range(lanes)]),
        "truncated": np.array([(t + j) % 7 == 6 for j in range(lanes)]),
        "obs_next": rng.rand(lanes, 3).astype(np.float32) + t + 1,
        "info": {
            "step": np.full(lanes, t),
            "tag": np.array([f"t{t}e{j}" if t % 3 else None for j in range(lanes)], dtype=object),
        },
    }


def _goal_step(t: int, lanes: int) -> dict[str, Any]:
    def ob(k: int) -> dict[str, np.ndarray]:
        pos = np.full((lanes, 2), float(k % 6), dtype=np.float32)
        return {"observation": pos, "achieved_goal": pos, "desired_goal": np.full((lanes, 2), 3.0)}

    return {
        "obs": ob(t),
        "act": np.arange(lanes) + t,
        "rew": np.full(lanes, -1.0),
        "terminated": np.array([t % 6 == 5] * lanes),
        "truncated": np.zeros(lanes, dtype=bool),
        "obs_next": ob(t + 1),
        "info": {},
    }


def _fill(buf: Any, steps: int, lanes: int, goal: bool = False, rew_dtype: Any = np.float64) -> Any:
    from tianshou.data import Batch

    rng = np.random.RandomState(7)
    for t in range(steps):
        data = _goal_step(t, lanes) if goal else _step(t, lanes, rng, rew_dtype)
        if lanes == 1 and not hasattr(buf, "buffers"):
            data = _row(data)
            buf.add(Batch(data))
        else:
            buf.add(Batch(data), buffer_ids=np.arange(lanes))
    buf.sample_indices(5)  # moves the generators on
    return buf


def _row(data: dict[str, Any]) -> dict[str, Any]:
    return {k: _row(v) if isinstance(v, dict) else v[0] for k, v in data.items()}


def build() -> dict[str, Any]:
    """Every kind of reference buffer the tests read, filled with the same data each run."""
    import tianshou.data as ts

    prio = _fill(ts.PrioritizedReplayBuffer(12, alpha=0.6, beta=0.4), 17, 1)
    prio.update_weight(np.array([0, 3, 5]), np.array([2.5, 0.1, 7.0]))
    pvec = _fill(ts.PrioritizedVectorReplayBuffer(24, 3, alpha=0.7, beta=0.5), 11, 3)
    pvec.update_weight(np.array([1, 9, 17]), np.array([0.3, 4.0, 1.5]))
    # What a DQN run leaves: float32 TD errors make _max_prio/_min_prio np.float32, float32
    # rewards make _ep_return one; save_hdf5 pickles those (it keeps Python numbers only).
    p32 = _fill(ts.PrioritizedReplayBuffer(12, alpha=0.6, beta=0.4), 17, 1, rew_dtype=np.float32)
    p32.update_weight(np.array([0, 4, 7]), np.array([2.5, 0.01, 0.7], dtype=np.float32))
    return {
        "plain": _fill(ts.ReplayBuffer(10), 13, 1),
        "vector": _fill(ts.VectorReplayBuffer(20, 2), 13, 2),
        "prioritized": prio,
        "prioritized_vector": pvec,
        "prioritized_f32": p32,
        "cached": _fill(ts.CachedReplayBuffer(ts.ReplayBuffer(20), 2, 8), 14, 2),
        "her": _fill(ts.HERReplayBuffer(16, her_reward, horizon=6, future_k=4.0), 15, 1, True),
        "her_vector": _fill(
            ts.HERVectorReplayBuffer(16, 2, compute_reward_fn=her_reward, horizon=6), 9, 2, True
        ),
    }


def flat(tree: Any, rows: np.ndarray, prefix: str = "") -> dict[str, list[Any]]:
    """Every column of ``tree`` by its path, its rows ``rows`` only."""
    out: dict[str, list[Any]] = {}
    for key, value in tree.items():
        if isinstance(value, np.ndarray):
            out[prefix + key] = value[rows].tolist()
        else:
            out.update(flat(value, rows, f"{prefix}{key}/"))
    return out


def stored_rows(capacities: Any, lengths: Any) -> np.ndarray:
    """The slots that hold transitions (a lane fills from its start); the others may hold
    leftovers in the reference (its reset keeps them), which are no transitions."""
    starts = np.concatenate([[0], np.cumsum(capacities)[:-1]]).astype(int)
    return np.concatenate(
        [s + np.arange(n, dtype=int) for s, n in zip(starts, lengths, strict=True)]
    )


def _rng(state: tuple[Any, ...]) -> list[Any]:
    _, key, pos, has_gauss, gauss = state
    digest = hashlib.sha256(np.asarray(key, dtype="<u4").tobytes()).hexdigest()
    return [digest, int(pos), int(has_gauss), float(gauss)]


def describe(buf: Any) -> dict[str, Any]:
    """What a reference buffer holds, as plain JSON data."""
    subs = list(buf.buffers) if hasattr(buf, "buffers") else [buf]
    gens = [buf, *subs] if hasattr(buf, "buffers") else [buf]  # a manager's own, then its lanes'
    rows = stored_rows([b.maxsize for b in subs], [b._size for b in subs])
    out: dict[str, Any] = {
        "len": len(buf),
        "lanes": [
            {
                "capacity": int(b.maxsize),
                "cursor": int(b._insertion_idx),
                "lengths": int(b._size),
                "last": int(b.last_index[0]),
                "ep_len": int(b._ep_len),
                "ep_start": int(b._ep_start_idx),
                "ep_return": float(b._ep_return),
            }
            for b in subs
        ],
        "data": flat(buf._meta.__getstate__(), rows),
        "rng": [_rng(b._random_state.get_state()) for b in gens],
    }
    if hasattr(buf, "weight"):
        prio = buf.weight[np.arange(buf.maxsize)]
        out["sampler"] = {
            "priorities": prio.tolist(),
            "beta": float(buf._beta),
            "max_prio": float(buf._max_prio),
            "min_prio": float(buf._min_prio),
        }
    return out


def main() -> None:
    """Write the fixtures named on the command line (default: every committed one)."""
    OUT.mkdir(exist_ok=True)
    buffers = build()
    path = OUT / "expected.json"
    expected = json.loads(path.read_text()) if path.exists() else {}
    for name in sys.argv[1:] or COMMITTED:
        buffers[name].save_hdf5(str(OUT / f"{name}.h5"))
        expected[name] = describe(buffers[name])
    path.write_text(json.dumps(expected, indent=1) + "\n")
    print(f"wrote {len(sys.argv[1:] or COMMITTED)} files to {OUT}", file=sys.stderr)


if __name__ == "__main__":
    main()
