"""Behaviour the reference's own buffer and Batch tests check, in replaybuf's terms (issue 20).

Each test states what replaybuf does where Tianshou 2.0.1's test suite found it
differing: either it now does what the reference does, or it does what the
README's "Where replaybuf differs" section says. The two ``xfail`` tests are
add-path behaviour that ``buffer/writing.py`` does not have yet.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from replaybuf import (
    Batch,
    ReplayBuffer,
)


def _step(i: int, done: bool = False, **extra: Any) -> Batch:
    return Batch(obs=i, act=0, rew=1.0, terminated=done, truncated=False, **extra)


# -- nested columns ----------------------------------------------------------------------------


def _nested_act_buffer() -> ReplayBuffer:
    buf = ReplayBuffer(10)
    for i in range(4):
        buf.add(
            Batch(
                obs={"mask": np.array([i, 1]), "id": i},
                act={"act_id": i, "position_id": i + 3},
                rew=float(i),
                terminated=i == 3,
                truncated=False,
                info={"x": np.nan if i == 1 else 0.5},
            )
        )
    return buf


def test_dropnull_with_a_nested_action() -> None:
    buf = _nested_act_buffer()
    buf.dropnull()
    assert len(buf) == 3
    assert buf[:].act.act_id.tolist() == [0, 2, 3]
    assert buf[:].act.position_id.tolist() == [3, 5, 6]
    assert buf[:].obs.mask[:, 0].tolist() == [0, 2, 3]
    assert not buf.hasnull()


def test_nested_action_survives_pickling_files_and_set_batch(tmp_path: Path) -> None:
    buf = _nested_act_buffer()
    again = pickle.loads(pickle.dumps(buf))
    assert again[:].act.position_id.tolist() == [3, 4, 5, 6]
    path = str(tmp_path / "n.h5")
    buf.save_hdf5(path)
    assert ReplayBuffer.load_hdf5(path)[:].act.act_id.tolist() == [0, 1, 2, 3]
    whole = buf[np.arange(4)]
    whole.act.act_id = np.array([7, 7, 7, 7])
    rows = {k: whole[k] for k in ("obs", "act", "rew", "terminated", "truncated")}
    full = Batch({k: _pad(v, buf.maxsize) for k, v in rows.items()})
    buf.set_batch(full)
    assert buf[:].act.act_id.tolist() == [7, 7, 7, 7]
    # the bookkeeping columns stay plain arrays
    full.rew = {"a": np.zeros(buf.maxsize)}
    with pytest.raises(TypeError, match="'rew'"):
        buf.set_batch(full)
    assert buf[:].act.act_id.tolist() == [7, 7, 7, 7]


def _pad(value: Any, rows: int) -> Any:
    if isinstance(value, Batch):
        return {k: _pad(v, rows) for k, v in value.items()}
    out = np.zeros((rows, *value.shape[1:]), dtype=value.dtype)
    out[: len(value)] = value
    return out
