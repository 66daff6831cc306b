"""``CachedReplayBuffer``: episodes are assembled in cache lanes and committed whole.

Layout: ``| main lane | cache lane 0 | ... | cache lane n-1 |`` over one
storage. Environment ``i`` writes to cache lane ``i``; when its episode
ends, the episode is copied into the main lane (in order, wrapping as a
circular queue) and the cache lane is emptied. Sampling draws from every
stored transition, main and caches alike, as for any many-lane buffer.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from replaybuf.batch import Batch
from replaybuf.buffer._inputs import positive_int
from replaybuf.buffer.base import AddResult, ReplayBuffer
from replaybuf.buffer.manager import ReplayBufferManager


class CachedReplayBuffer(ReplayBufferManager):
    """A main buffer plus ``cached_buffer_num`` cache lanes of ``max_episode_length`` each.

    Parameters
    ----------
    main_buffer:
        An empty plain :class:`ReplayBuffer`; its size and settings are used
        for the main lane (and its settings for the cache lanes).
    cached_buffer_num:
        Number of cache lanes (one per environment).
    max_episode_length:
        Capacity of each cache lane. A longer episode keeps only its last
        ``max_episode_length`` steps when it is committed.

    ``add(batch, buffer_ids)`` takes cache ids ``0 .. cached_buffer_num - 1``.
    It returns, per row, the slot written and the episode's return, length
    and start; for a row that ends an episode the slot and start are those
    of the committed copy in the main lane (``-1`` if nothing was committed).

    Examples
    --------
    >>> buf = CachedReplayBuffer(ReplayBuffer(10), cached_buffer_num=2, max_episode_length=5)
    >>> buf.subbuffer_edges
    array([ 0, 10, 15, 20])
    """

    def __init__(
        self, main_buffer: ReplayBuffer, cached_buffer_num: int, max_episode_length: int
    ) -> None:
        cached_buffer_num = positive_int(cached_buffer_num, "cached_buffer_num")
        max_episode_length = positive_int(max_episode_length, "max_episode_length")
        if type(main_buffer) is not ReplayBuffer:
            raise TypeError(
                f"main_buffer must be a plain ReplayBuffer, got {type(main_buffer).__name__}"
            )
        if len(main_buffer) or main_buffer._storage.tree:
            raise ValueError("main_buffer must be empty")
        capacities = np.array(
            [main_buffer.maxsize] + [max_episode_length] * cached_buffer_num, dtype=np.int64
        )
        self._configure(capacities, *main_buffer._settings())
        self.cached_buffer_num = cached_buffer_num

    @property
    def main_buffer(self) -> ReplayBuffer:
        """A view of the main lane."""
        return self._lane_view(0)

    @property
    def cached_buffers(self) -> tuple[ReplayBuffer, ...]:
        """Views of the cache lanes."""
        return self.buffers[1:]

    def add(self, batch: Batch | Any, buffer_ids: Any = None) -> AddResult:
        """Add one row per cache lane in ``buffer_ids`` (default: all); commit ended episodes."""
        num = self.cached_buffer_num
        if buffer_ids is None:
            caches = np.arange(num, dtype=np.int64)
        else:
            caches = np.asarray(buffer_ids)
            if caches.ndim != 1 or caches.size == 0 or caches.dtype.kind not in "iu":
                raise ValueError(
                    f"buffer_ids must be a non-empty 1-d sequence of ints: {buffer_ids!r}"
                )
            if caches.min() < 0 or caches.max() >= num:
                raise ValueError(f"buffer_ids {caches.tolist()} out of range [0, {num})")
        idx, ep_rew, ep_len, ep_start = super().add(batch, caches.astype(np.int64) + 1)
        done = self._storage.tree["done"]
        assert isinstance(done, np.ndarray)
        for row in np.flatnonzero(done[idx]):
            moved = self._commit(int(caches[row]) + 1)
            idx[row] = moved[-1] if moved.size else -1
            ep_start[row] = moved[0] if moved.size else -1
        return idx, ep_rew, ep_len, ep_start

    def _commit(self, lane: int) -> np.ndarray:
        """Copy cache ``lane``'s transitions to the end of the main lane; empty the cache."""
        order = self._lanes.lane_order(lane)[-int(self._lanes.capacity[0]) :]
        dest = self._lanes.append_run(0, order.size)
        for _, column in self._storage.leaves():
            column[dest] = column[order]
        self._lanes.clear_lane(lane)
        if self._hooks_after_write:
            self._after_write(dest)
        return dest

    def _restore_extra(self, config: dict[str, Any], extra: dict[str, np.ndarray]) -> None:
        self.cached_buffer_num = self._lanes.num - 1
