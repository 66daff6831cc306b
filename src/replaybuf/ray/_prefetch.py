"""``DistributedReplayBuffer.prefetch``: several sample requests in flight per shard.

A plain ``sample`` of the sharded buffer makes two round trips to every shard:
the status (masses, which the per-shard counts are drawn from), then the
draws. A prefetcher makes one per batch, and keeps ``depth`` of them in
flight, so the learner trains while the shards draw and the rows travel:

- the **draw** (consumer's thread, in order, as for any
  :class:`~replaybuf.Prefetcher`): the rate limiter's admission, the per-shard
  counts from the multinomial of the shards' masses *as last reported*, the
  permutation that mixes the shards' rows, and one asynchronous call to every
  shard (``ShardServer.sample_status``): the priority updates held for it, its
  count of rows to draw (0: none), and its status back with the rows;
- the **gather** (the prefetcher's worker thread): waits for the answers,
  records each shard's status for the draws that follow (a restarted shard is
  reported as ever), and assembles the batch as ``sample`` does.

How stale the masses are: the counts of batch ``j`` come from the statuses
the shards sent with batch ``j - depth - 1`` at the oldest (or a later batch
already gathered; the first batches use a status call made when the
prefetcher starts). Each status is the shard's state right after it served
that batch, its priority updates included. So the counts miss at most the
adds and updates that reached the shards in the ``depth + 1`` batches before;
the rows within a shard follow its current priorities, and importance weights
come from the current priorities and minimum. A priority update made after
receiving batch ``k`` travels with the calls of batch ``k + depth + 1`` (the
next draw): the rows within each shard follow it from that batch on, and the
shards' shares from batch ``k + 2 * depth + 2`` on at the latest. Without adds
or updates the masses do not move and the batches are exactly the plain
calls' (a fixed seed gives the same draws).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from replaybuf.batch import Batch

if TYPE_CHECKING:
    from replaybuf.ray._buffer import DistributedReplayBuffer

__all__ = ["RayPlan"]


class _Drawn:
    """A batch on its way: its shards and counts, its permutation, the calls' refs."""

    __slots__ = ("calls", "order", "refs", "shards")

    def __init__(
        self,
        shards: list[int],
        order: np.ndarray | None,
        calls: list[tuple[int, str, tuple[Any, ...]]],
        refs: list[Any],
    ) -> None:
        self.shards, self.order, self.calls, self.refs = shards, order, calls, refs


class RayPlan:
    """Draw and gather of a sharded buffer's prefetcher (see the module docstring)."""

    def __init__(
        self,
        buf: DistributedReplayBuffer,
        size: int,
        method: str,
        args: dict[str, Any],
        timeout: float | None,
    ) -> None:
        self.buf = buf
        self.size = size
        self.method = method
        self.args = args
        self.timeout = timeout
        with buf._mutex:
            buf._raise_deferred()
            buf._reap()
            # Masses for the first draws; the held priority updates go with this call.
            self._masses = self._of(buf._statuses())

    @staticmethod
    def _of(statuses: list[dict[str, Any]]) -> np.ndarray:
        return np.array([s["mass"] for s in statuses], dtype=np.float64)

    def draw(self, wait: bool) -> _Drawn | None:
        buf = self.buf
        with buf._mutex:
            buf._raise_deferred()
            coordinator = buf._coordinator
            if coordinator is not None:
                buf._send_all()  # this handle's own rows count before it waits for them
                if wait:
                    buf._limited(coordinator.sample.remote(self.size, self.timeout))
                elif not buf._limited(coordinator.try_sample.remote(self.size)):
                    return None
            buf._reap()
            buf._send_all()  # Ray runs one caller's calls to an actor in order: seen first
            counts = buf._counts(self.size, self._masses)
            assert counts is not None  # size >= 1
            per = {k: int(c) for k, c in enumerate(counts) if c}
            # Drawn now, in the place a plain sample draws it (after the counts).
            order = buf._rng.permutation(self.size) if len(per) > 1 else None
            updates, buf._updates = buf._updates, [[] for _ in buf._updates]
            calls = [
                (k, "sample_status", (self.method, per.get(k, 0), self.args, updates[k]))
                for k in range(buf.num_shards)
            ]
            refs = [getattr(buf._shards[k], name).remote(*a) for k, name, a in calls]
            return _Drawn(sorted(per), order, calls, refs)

    def hint(self, token: Any) -> None:
        """Nothing to ask ahead: the calls are in flight since the draw."""

    def gather(self, token: _Drawn) -> tuple[Batch, np.ndarray]:
        buf = self.buf
        answers = self._answers(token)  # without the lock: the learner goes on meanwhile
        with buf._mutex:
            statuses = [status for _, status in answers]
            for k, status in enumerate(statuses):
                if status["token"] != buf._tokens[k]:
                    buf._restarted(k)
                buf._seen_inserted[k] = status["inserted"]
            self._masses = self._of(statuses)
            parts = [answers[k][0] for k in token.shards]
            return buf._assemble(token.shards, parts, statuses, True, token.order)

    def _answers(self, token: _Drawn) -> list[Any]:
        """Every shard's ``(part, status)``; a call that met a shard Ray is restarting is
        made again once the shard is back, as for any call (``_ask``)."""
        import ray

        from replaybuf.ray._buffer import _Restarting

        buf = self.buf
        try:
            return list(ray.get(token.refs))
        except Exception:
            pass
        out = []
        for (k, name, args), ref in zip(token.calls, token.refs, strict=True):
            try:
                out.append(buf._result(k, ref))
            except _Restarting:
                out.append(buf._ask([(k, name, args)])[0])
        return out
