"""Files written in format 1 (replaybuf 0.1.0) keep loading, with the same contents and streams.

The fixtures under ``tests/data/format_v1`` and their ``expected.json`` were written by
``make_v1.py`` with the format-1 code; the expectations are what that code read back.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from replaybuf import Batch, HERReplayBuffer, ReplayBuffer

HERE = Path(__file__).parent / "data" / "format_v1"
EXPECTED: dict[str, dict[str, Any]] = json.loads((HERE / "expected.json").read_text())


def _reward(achieved: np.ndarray, goal: np.ndarray) -> np.ndarray:
    return -(np.abs(achieved - goal).sum(-1) > 0).astype(float)


def _load(kind: str) -> Any:
    if kind == "her":
        return HERReplayBuffer.load_hdf5(str(HERE / "her.h5"), compute_reward_fn=_reward)
    return ReplayBuffer.load_hdf5(str(HERE / f"{kind}.h5"))


def _lane_state(buf: Any) -> dict[str, list[Any]]:
    state = buf.state_dict()["lanes"]
    return {key: state[key].tolist() for key in ("cursor", "lengths", "ep_len", "ep_start")}


@pytest.mark.parametrize("kind", sorted(EXPECTED))
def test_format_1_file_loads_with_its_contents(kind: str) -> None:
    want = EXPECTED[kind]
    buf = _load(kind)
    assert len(buf) == want["len"]
    order = buf.sample_indices(0)
    assert order.tolist() == want["order"]
    obs = buf[order].obs
    got_obs = obs.observation if isinstance(obs, Batch) else obs
    assert got_obs.tolist() == want["obs"]
    assert _lane_state(buf) == {k: want[k] for k in ("cursor", "lengths", "ep_len", "ep_start")}
    assert buf.state_dict()["lanes"]["ep_return"].tolist() == want["ep_return"]
    assert {k: buf.options[k] for k in want["options"]} == want["options"]
    if "prio" in want:
        assert buf.weight[np.arange(buf.maxsize)].tolist() == pytest.approx(want["prio"])


@pytest.mark.parametrize("kind", sorted(EXPECTED))
def test_format_1_file_continues_its_sampling_stream(kind: str) -> None:
    want = EXPECTED[kind]
    buf = _load(kind)
    batch, indices = buf.sample(5)
    assert indices.tolist() == want["sample"]
    if "w" in want:
        assert batch.weight.tolist() == pytest.approx(want["w"])


@pytest.mark.parametrize("kind", sorted(EXPECTED))
def test_format_1_buffer_keeps_adding_after_load(kind: str) -> None:
    buf = _load(kind)
    before = len(buf)
    rows = 1 if buf.buffer_num == 1 else buf.buffer_num
    if kind == "cached":
        rows = buf.cached_buffer_num
    if kind == "her":
        ob = {"observation": [1, 2], "achieved_goal": [1], "desired_goal": [3]}
        data: dict[str, Any] = dict(obs=ob, act=0, rew=-1.0, terminated=True, truncated=False)
        data["obs_next"] = ob
        buf.add(Batch(**data))
    elif rows == 1:
        buf.add(
            Batch(
                obs=np.array([1.0, -1.0], np.float32),
                act=1,
                rew=1.0,
                terminated=False,
                truncated=False,
                obs_next=np.array([2.0, -2.0], np.float32),
                info={"t": 99, "tag": "new"},
            )
        )
    else:
        ts = np.arange(rows) + 500
        buf.add(
            Batch(
                obs=np.stack([ts, -ts], 1).astype(np.float32),
                act=ts % 3,
                rew=ts.astype(float),
                terminated=np.zeros(rows, bool),
                truncated=np.zeros(rows, bool),
                obs_next=np.stack([ts + 1, -ts - 1], 1).astype(np.float32),
                info={"t": ts, "tag": np.array([f"n{x}" for x in ts], dtype=object)},
            ),
            buffer_ids=np.arange(rows),
        )
    newest = buf.last_index
    if kind == "her":
        assert buf.obs.observation[newest[0]].tolist() == [1, 2] and len(buf) == before
    elif rows == 1:
        assert buf.info.tag[newest[0]] == "new" and buf.act[newest[0]] == 1
        assert len(buf) == before  # it was full
    else:
        lanes = newest[1:] if kind == "cached" else newest
        assert buf.act[lanes].tolist() == (ts % 3).tolist()
        assert buf.info.tag[lanes].tolist() == [f"n{x}" for x in ts]
        assert len(buf) >= before  # cache lanes that were not full grew
