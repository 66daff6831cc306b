"""The rate limiter of a sharded buffer: one replaybuf limiter, counted over all shards.

A :class:`~replaybuf.SampleToInsertRatio` or :class:`~replaybuf.MinSize`
counts rows added and sampled. Over shards, the counts must be global (the
learner samples all shards; writers add to any of them), so one small
coordinator actor, :class:`LimiterServer`, holds the limiter and every handle
asks it before moving rows:

- a writer asks before it sends a chunk of buffered rows to a shard
  (``insert`` with the rows per lane), and waits while the learner is behind:
  the chunk stays buffered until it is admitted, so a refused or timed-out
  admission sends nothing;
- the learner asks before every ``sample*`` (``sample`` with the batch size),
  at the same time as it asks the shards for their sizes.

The limiter's rules, its first-row admission of a call of many rows and its
waiting are replaybuf's own (:mod:`replaybuf.limiter`); the coordinator binds
the limiter to a :class:`_Ledger`, which stands for the buffer the limiter
would normally be bound to: a lock, a backing for the limiter's state array,
and the global size, counted from the rows admitted per lane (each lane holds
at most its capacity). The actor is threaded, so a waiting writer does not
hold up the learner; the limiter wakes its waiters as counts move.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from replaybuf.core.backing import RamBacking
from replaybuf.limiter import RateLimiter

__all__ = ["LimiterServer", "RemoteRateLimiter"]

# Threads of the coordinator actor: one per caller that may be waiting at once.
MAX_WAITERS = 64


class _LaneCounts:
    """The global size as a limiter reads it: rows per lane, each lane capped at its capacity."""

    def __init__(self, lane_size: int, lengths: np.ndarray) -> None:
        self.lane_size = lane_size
        self.added = np.asarray(lengths, dtype=np.int64).copy()
        self.total = lane_size * self.added.size

    def __len__(self) -> int:
        return int(np.minimum(self.added, self.lane_size).sum())


class _Ledger:
    """What the limiter binds to in place of a buffer: lock, backing and size."""

    def __init__(self, lane_size: int, lengths: np.ndarray) -> None:
        self.lock = threading.RLock()
        self.backing = RamBacking()
        self.lanes = _LaneCounts(lane_size, lengths)
        self.live = False


class LimiterServer:
    """The coordinator actor's class: a replaybuf limiter counting over every shard.

    Parameters
    ----------
    limiter:
        An unbound limiter (its settings; a pickled limiter arrives unbound).
    lane_size:
        Capacity of each lane.
    lengths:
        Transitions each lane holds already (a restored buffer's count towards
        ``min_size_to_sample``, as for a loaded one-machine buffer).

    Examples
    --------
    >>> from replaybuf import SampleToInsertRatio
    >>> server = LimiterServer(SampleToInsertRatio(1.0, 2, 2.0), 10, np.zeros(2))
    >>> server.insert(np.array([1, 1]), None)
    >>> server.can_sample(), server.stats()["inserts"]
    (True, 2)
    """

    def __init__(self, limiter: RateLimiter, lane_size: int, lengths: np.ndarray) -> None:
        self.ledger = _Ledger(lane_size, lengths)
        self.limiter = limiter
        limiter.bind(self.ledger)

    def insert(self, lane_rows: np.ndarray, timeout: float | None) -> None:
        """Admit rows (``lane_rows[j]`` for lane ``j``) once an add may go on; count them."""
        rows = np.asarray(lane_rows, dtype=np.int64)
        n = int(rows.sum())

        def add() -> tuple[np.ndarray]:
            self.ledger.lanes.added += rows
            return (np.empty(n),)

        self.limiter.admit_insert(add, (), timeout)

    def sample(self, batch_size: int, timeout: float | None) -> None:
        """Admit a sample of ``batch_size`` rows once one may go on; count it."""
        self.limiter.admit_sample(lambda: np.empty(batch_size), (), timeout)

    def try_sample(self, batch_size: int) -> bool:
        """Admit and count a sample of ``batch_size`` rows if one may go on now; else False
        (nothing counted, no wait: a prefetcher's draw ahead of the learner)."""
        with self.ledger.lock:
            if not self.limiter.can_sample():
                return False
            self.sample(batch_size, None)
            return True

    def can_sample(self) -> bool:
        """Whether a sample would go ahead now."""
        return self.limiter.can_sample()

    def can_insert(self) -> bool:
        """Whether an add would go ahead now."""
        return self.limiter.can_insert()

    def stats(self) -> dict[str, Any]:
        """The limiter's settings and counts (``RateLimiter.stats``) and the global size."""
        return dict(self.limiter.stats(), size=len(self.ledger.lanes))

    def set(self, settings: dict[str, Any]) -> None:
        """Change settings while running (``RateLimiter.set``)."""
        self.limiter.set(**settings)


class RemoteRateLimiter:
    """The learner's view of a :class:`~replaybuf.ray.DistributedReplayBuffer`'s limiter.

    The limiter itself lives in the buffer's coordinator actor; this asks it.
    Counters are in :meth:`stats`; settings change with :meth:`set`, for
    every writer and the learner at once.

    Examples
    --------
    >>> limiter = RemoteRateLimiter.__new__(RemoteRateLimiter)  # made by the buffer
    >>> hasattr(limiter, "stats") and hasattr(limiter, "set")
    True
    """

    def __init__(self, actor: Any, ask: Any) -> None:
        self._actor = actor
        self._ask = ask

    def stats(self) -> dict[str, Any]:
        """Settings, ``inserts``, ``samples``, waits and waiting times, and ``size``."""
        return self._ask(self._actor.stats.remote())

    def set(self, **settings: Any) -> None:
        """Change settings (``samples_per_insert=``, ``error_buffer=``, ...) while running."""
        self._ask(self._actor.set.remote(settings))

    def can_sample(self) -> bool:
        """Whether a sample would go ahead now."""
        return bool(self._ask(self._actor.can_sample.remote()))

    def can_insert(self) -> bool:
        """Whether an add would go ahead now."""
        return bool(self._ask(self._actor.can_insert.remote()))
