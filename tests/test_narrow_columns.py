"""Columns narrower than what a step carries: converted when lossless enough, refused when not."""

from __future__ import annotations

import numpy as np
import pytest

from replaybuf import Batch, ReplayBuffer


def narrow_buffer() -> ReplayBuffer:
    n = 4
    return ReplayBuffer.from_data(
        obs=np.zeros((n, 2), np.float32),
        act=np.zeros(n, np.int32),
        rew=np.zeros(n, np.float32),
        terminated=np.zeros(n, bool),
        truncated=np.zeros(n, bool),
    )


@pytest.mark.parametrize("as_batch", [True, False])
def test_python_numbers_go_into_narrow_columns(as_batch: bool) -> None:
    buf = narrow_buffer()
    for t in range(6):
        row = dict(obs=[t, t], act=t, rew=t + 0.5, terminated=False, truncated=False)
        buf.add(Batch(row) if as_batch else row)
    assert buf.act.dtype == np.int32 and buf.rew.dtype == np.float32
    assert buf[:].act.tolist() == [2, 3, 4, 5] and buf[:].rew.tolist() == [2.5, 3.5, 4.5, 5.5]


@pytest.mark.parametrize("as_batch", [True, False])
def test_an_integer_that_does_not_fit_changes_nothing(as_batch: bool) -> None:
    buf = narrow_buffer()
    before = buf[:]
    row = dict(obs=[9, 9], act=2**40, rew=1.0, terminated=False, truncated=False)
    with pytest.raises(ValueError, match="act"):
        buf.add(Batch(row) if as_batch else row)
    assert buf[:] == before and len(buf) == 4
