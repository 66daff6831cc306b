"""Large sampled batches reuse memory only when nothing refers to it any more."""

from __future__ import annotations

import numpy as np

from replaybuf import ReplayBuffer, _outpool


def test_live_arrays_are_never_reused() -> None:
    shape, dtype = (64, 4, 84, 84), np.dtype(np.uint8)
    first = _outpool.empty(shape, dtype)
    first[...] = 1
    second = _outpool.empty(shape, dtype)
    second[...] = 2
    assert (first == 1).all()
    view = first[3]
    del first
    third = _outpool.empty(shape, dtype)  # first's block is still held by the view
    third[...] = 3
    assert (view == 1).all() and (second == 2).all()


def test_released_blocks_are_reused() -> None:
    shape, dtype = (64, 4, 84, 84), np.dtype(np.uint8)
    _outpool.empty(shape, dtype)
    block_ids = {id(block) for block in _outpool._blocks}  # ids: holding blocks would pin them
    for _ in range(20):
        a = _outpool.empty(shape, dtype)
        assert id(a.base) in block_ids
        del a
    assert {id(block) for block in _outpool._blocks} == block_ids


def test_small_requests_bypass_the_pool() -> None:
    assert not _outpool.pooled((256, 4), np.dtype(np.float32))
    assert _outpool.empty((256, 4), np.dtype(np.float32)).base is None


def test_stacked_samples_stay_independent() -> None:
    buf = ReplayBuffer(200, stack_num=4, ignore_obs_next=True)
    for t in range(200):
        buf.add(
            dict(
                obs=np.full((84, 84), t % 251, np.uint8),
                act=0,
                rew=0.0,
                terminated=t % 17 == 16,
                truncated=False,
            )
        )
    kept = [buf.sample(64) for _ in range(5)]
    for batch, idx in kept:
        assert np.array_equal(batch.obs, buf.get(idx, "obs"))
        assert np.array_equal(batch.obs_next, buf.get(buf.next(idx), "obs"))
