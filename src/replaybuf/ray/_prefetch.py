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

``batches_per_call=G`` draws ``G`` batches together (their counts and
permutations in the plain calls' order) into one call per shard, which draws
them one after the other: the learner's cost per call is then paid once per
``G`` batches. Updates travel with the next group's calls, so the bounds
become ``k + depth + G`` and ``k + 2 * (depth + G)``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from replaybuf.batch import Batch

if TYPE_CHECKING:
    from replaybuf.ray._buffer import DistributedReplayBuffer

__all__ = ["RayPlan"]


class _Group:
    """The calls of ``len(batches)`` batches drawn together (one call per shard), and
    their answers once fetched (the worker fetches them for the group's first batch)."""

    __slots__ = ("answers", "calls", "refs", "statuses")

    def __init__(self, calls: list[tuple[int, str, tuple[Any, ...]]], refs: list[Any]) -> None:
        self.calls, self.refs = calls, refs
        self.answers: list[list[Any]] | None = None  # per shard: its part of each batch
        self.statuses: list[dict[str, Any]] | None = None


class _Drawn:
    """One batch of a group: its shards (those with rows) and the permutation mixing them."""

    __slots__ = ("group", "order", "place", "shards")

    def __init__(self, group: _Group, place: int, shards: list[int], order: Any) -> None:
        self.group, self.place, self.shards, self.order = group, place, shards, order


class RayPlan:
    """Draw and gather of a sharded buffer's prefetcher (see the module docstring)."""

    def __init__(
        self,
        buf: DistributedReplayBuffer,
        size: int,
        method: str,
        args: dict[str, Any],
        timeout: float | None,
        per_call: int = 1,
    ) -> None:
        self.buf = buf
        self.size = size
        self.method = method
        self.args = args
        self.timeout = timeout
        self.per_call = per_call
        self._ready: list[_Drawn] = []  # drawn with an earlier batch's call, not handed out
        with buf._mutex:
            buf._raise_deferred()
            buf._reap()
            # Masses for the first draws; the held priority updates go with this call.
            self._masses = self._of(buf._statuses())

    @staticmethod
    def _of(statuses: list[dict[str, Any]]) -> np.ndarray:
        return np.array([s["mass"] for s in statuses], dtype=np.float64)

    def draw(self, wait: bool) -> _Drawn | None:
        if self._ready:  # a batch of the group under way: its call is made
            return self._ready.pop(0)
        buf = self.buf
        group = self.per_call
        with buf._mutex:
            buf._raise_deferred()
            coordinator = buf._coordinator
            if coordinator is not None:  # the group's batches are admitted together
                buf._send_all()  # this handle's own rows count before it waits for them
                rows = group * self.size
                if wait:
                    buf._limited(coordinator.sample.remote(rows, self.timeout))
                elif not buf._limited(coordinator.try_sample.remote(rows)):
                    return None
            buf._reap()
            buf._send_all()  # Ray runs one caller's calls to an actor in order: seen first
            counts, drawn = [], []
            for _ in range(group):  # each batch's counts, then its permutation, as plain calls
                c = buf._counts(self.size, self._masses)
                assert c is not None  # size >= 1
                shards = [k for k in range(len(c)) if c[k]]
                order = buf._rng.permutation(self.size) if len(shards) > 1 else None
                counts.append(c)
                drawn.append((shards, order))
            updates, buf._updates = buf._updates, [[] for _ in buf._updates]
            calls = [
                (
                    k,
                    "sample_status",
                    (self.method, [int(c[k]) for c in counts], self.args, updates[k]),
                )
                for k in range(buf.num_shards)
            ]
            refs = [getattr(buf._shards[k], name).remote(*a) for k, name, a in calls]
        batch = _Group(calls, refs)
        tokens = [_Drawn(batch, i, shards, order) for i, (shards, order) in enumerate(drawn)]
        self._ready = tokens[1:]
        return tokens[0]

    def hint(self, token: Any) -> None:
        """Nothing to ask ahead: the calls are in flight since the draw."""

    def gather(self, token: _Drawn) -> tuple[Batch, np.ndarray]:
        buf = self.buf
        group = token.group
        if group.answers is None:  # the group's first batch (one worker: in order)
            answers = self._answers(group)  # without the lock: the learner goes on meanwhile
            with buf._mutex:
                statuses = [status for _, status in answers]
                for k, status in enumerate(statuses):
                    if status["token"] != buf._tokens[k]:
                        buf._restarted(k)
                    buf._seen_inserted[k] = status["inserted"]
                self._masses = self._of(statuses)
            group.statuses = statuses
            group.answers = [parts for parts, _ in answers]
            group.refs = []  # the answers are here: let Ray free them
        assert group.statuses is not None
        with buf._mutex:
            shards = token.shards
            parts = [group.answers[k][token.place] for k in shards]
            return buf._assemble(shards, parts, group.statuses, True, token.order)

    def _answers(self, group: _Group) -> list[Any]:
        """Every shard's ``(parts, status)``; a call that met a shard Ray is restarting is
        made again once the shard is back, as for any call (``_ask``)."""
        import ray

        from replaybuf.ray._buffer import _Restarting

        buf = self.buf
        try:
            return list(ray.get(group.refs))
        except Exception:
            pass
        out = []
        for (k, name, args), ref in zip(group.calls, group.refs, strict=True):
            try:
                out.append(buf._result(k, ref))
            except _Restarting:
                out.append(buf._ask([(k, name, args)])[0])
        return out
