"""Large sampled batches reuse memory only when nothing refers to it any more."""

from __future__ import annotations

import numpy as np

from replaybuf import ReplayBuffer
from replaybuf.core import outpool

SHAPE, DTYPE = (64, 4, 84, 84), np.dtype(np.uint8)


def test_live_arrays_are_never_reused() -> None:
    first = outpool.empty(SHAPE, DTYPE)
    first[...] = 1
    second = outpool.empty(SHAPE, DTYPE)
    second[...] = 2
    assert (first == 1).all()
    view = first[3]
    del first
    third = outpool.empty(SHAPE, DTYPE)  # first's block is still held by the view
    third[...] = 3
    assert (view == 1).all() and (second == 2).all()


def test_views_of_views_and_dtype_views_keep_the_block() -> None:
    first = outpool.empty(SHAPE, DTYPE)
    first[...] = 7
    narrow = first.reshape(-1).view(np.uint16)[10:20:2]
    del first
    for fill in (8, 9, 10):
        other = outpool.empty(SHAPE, DTYPE)
        other[...] = fill
    assert (narrow == 7 * 257).all()


def test_released_blocks_are_reused() -> None:
    outpool.empty(SHAPE, DTYPE)
    blocks = {id(entry.block) for entry in outpool._entries}  # ids: holding them would pin them
    for _ in range(20):
        a = outpool.empty(SHAPE, DTYPE)
        assert id(outpool.block_of(a)) in blocks
        del a
    assert {id(entry.block) for entry in outpool._entries} == blocks


def test_small_requests_bypass_the_pool() -> None:
    assert not outpool.pooled((256, 4), np.dtype(np.float32))
    small = outpool.empty((256, 4), np.dtype(np.float32))
    assert small.base is None and outpool.block_of(small) is None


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
