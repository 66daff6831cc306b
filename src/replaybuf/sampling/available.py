"""A filter over any sampler: only transitions with a complete frame stack.

A slot is *available* (``sample_avail=True``) when its ``stack_num - 1``
predecessors are distinct stored slots: the stack neither starts before
the episode nor runs past the lane's oldest transition.

Invariant: ``flags[s]`` (a sum tree of 0/1 per slot) says whether slot ``s``
was available when it was last written. That stays true afterwards except
for the first ``stack_num - 1`` transitions of a full lane in insertion
order, whose stacks now reach the overwritten past; those are excluded at
query time. So the available set, in the reference's order (lane by lane,
oldest first), is "flagged slots minus each full lane's first few", and the
r-th available slot is a prefix-sum search in the tree: a uniform inner
sampler is served exactly (the reference's stream, in O(log n) a draw), any
other by rejection.

On a lane view (``ctx.live``) the flags are not kept: the available set is
computed from the lanes on every call, so it is never stale.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from replaybuf.core.commit import TreeHook
from replaybuf.core.lazy import kernels
from replaybuf.core.segtree import SegmentTree
from replaybuf.sampling.base import Sampler, SamplerContext, empty_slots

__all__ = ["StackAvailable"]

_REDRAWS = 64


class StackAvailable(Sampler):
    """Restricts ``inner`` to slots whose frame stack is complete.

    Examples
    --------
    >>> buf = ReplayBuffer(8, stack_num=3, sample_avail=True)
    >>> type(buf.sampler).__name__
    'StackAvailable'
    >>> for i in range(4):
    ...     _ = buf.add(Batch(obs=i, act=0, rew=0.0, terminated=False, truncated=False))
    >>> sorted(set(buf.sample_indices(20).tolist()))  # slots 0 and 1 lack two frames before
    [2, 3]
    """

    def __init__(self, inner: Sampler, ctx: SamplerContext) -> None:
        super().__init__(ctx)
        self.inner = inner
        self.api = inner.api  # type: ignore[misc]
        self.batch_keys = inner.batch_keys  # type: ignore[misc]
        self.flags = (
            None
            if ctx.live
            else SegmentTree(ctx.maxsize, backing=ctx.backing, name="sampler/available")
        )

    def __getattr__(self, name: str) -> Any:
        # The inner sampler's buffer API (update_weight, ...) is served through the filter.
        if name != "inner" and name in self.__dict__.get("api", ()):
            return getattr(self.inner, name)
        raise AttributeError(name)

    # -- what is available --------------------------------------------------------------------

    def _available(self, slots: np.ndarray) -> np.ndarray:
        """The entries of ``slots`` with a complete stack now (computed by the kernel)."""
        return kernels().stack_available(slots, self.ctx.stack_num, *self.ctx.nav())

    def _mark(self, slots: np.ndarray) -> None:
        assert self.flags is not None
        value = np.zeros(slots.shape[0], dtype=np.float64)
        value[np.isin(slots, self._available(slots))] = 1.0
        self.flags[slots] = value

    def _lane_parts(self) -> list[tuple[int, list[tuple[int, int]], int]]:
        """Per non-empty lane: (lane, insertion-order segments, excluded count)."""
        lanes, tree = self.ctx.lanes, self.flags
        assert tree is not None
        parts = []
        head = self.ctx.stack_num - 1
        for j in np.flatnonzero(lanes.lengths):
            lo, n, cap = int(lanes.offset[j]), int(lanes.lengths[j]), int(lanes.capacity[j])
            if n < cap:
                parts.append((int(j), [(lo, lo + n)], 0))
                continue
            cur = lo + int(lanes.cursor[j])
            first = lanes.lane_order(int(j))[:head]
            excluded = int(tree[first].sum()) if first.size else 0
            parts.append((int(j), [(cur, lo + cap), (lo, cur)], excluded))
        return parts

    def contains(self, slots: np.ndarray) -> np.ndarray:
        """Whether each of ``slots`` is available now."""
        if self.flags is None:
            return np.isin(slots, self.candidates())
        ok = self.flags[slots] > 0
        lanes = self.ctx.lanes
        head = self.ctx.stack_num - 1
        full = np.flatnonzero(lanes.lengths == lanes.capacity)
        if head and full.size:
            first = np.concatenate([lanes.lane_order(int(j))[:head] for j in full])
            ok &= ~np.isin(slots, first)
        return ok

    def candidates(self) -> np.ndarray:
        lanes = self.ctx.lanes
        if self.flags is None:
            return self._available(lanes.stored_in_order())
        out = []
        for j, _, excluded in self._lane_parts():
            order = lanes.lane_order(j)
            out.append(order[self.flags[order] > 0][excluded:])
        return np.concatenate(out) if out else empty_slots()

    # -- drawing ------------------------------------------------------------------------------

    def draw_slots(self, batch_size: int) -> np.ndarray:
        if self.inner.uniform:
            return self._draw_uniform(batch_size)
        slots = self.inner.draw_slots(batch_size)
        if slots.size == 0:
            return slots
        for attempt in range(_REDRAWS):
            bad = np.flatnonzero(~self.contains(slots))
            if bad.size == 0:
                # Redrawn rows changed slots: stamp them again with their generations.
                return slots if attempt == 0 else self.inner.stamp(slots)
            slots[bad] = self.inner.draw_slots(bad.size)
        # Rarely reached (almost all the weight sits on incomplete stacks): draw the
        # rest exactly, by the inner sampler's weights over the available slots.
        pool = self.candidates()
        weights = self.inner.weights_of(pool)
        if pool.size == 0 or (weights is not None and not weights.sum() > 0):
            return empty_slots()
        bad = np.flatnonzero(~self.contains(slots))
        u = self.ctx.streams.uniform(bad.size, stream=0)
        if weights is None:
            slots[bad] = pool[np.minimum((u * pool.size).astype(np.int64), pool.size - 1)]
        else:
            cdf = np.cumsum(weights)
            pick = np.searchsorted(cdf, u * cdf[-1], side="right")
            slots[bad] = pool[np.minimum(pick, pool.size - 1)]
        return self.inner.stamp(slots)

    def stamp(self, slots: np.ndarray) -> np.ndarray:
        return self.inner.stamp(slots)

    def draw(self, batch_size: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        slots = self.draw_slots(batch_size)
        return slots, self.inner.extras(slots)

    def _draw_uniform(self, batch_size: int) -> np.ndarray:
        """``choice(self.candidates(), batch_size)`` with the buffer's generator, in
        O(lanes + batch_size * log n): the reference's stream."""
        streams = self.ctx.streams
        if self.flags is None:
            pool = self.candidates()
            if pool.size == 0:
                return empty_slots()
            return pool[streams.integers(pool.size, batch_size, stream=0)]
        tree = self.flags
        counts, bases, splits, seconds = [], [], [], []
        for _, segments, excluded in self._lane_parts():
            (a, b), *rest = segments
            first = tree.reduce(a, b)
            total = first + (tree.reduce(*rest[0]) if rest else 0.0)
            counts.append(total - excluded)
            # Rank r' of the lane (excluded ones skipped) lives in segment one if
            # r' + excluded < first, else in segment two.
            bases.append(tree.reduce(0, a) + excluded)
            splits.append(first - excluded)
            seconds.append(tree.reduce(0, rest[0][0]) - (first - excluded) if rest else 0.0)
        count = np.asarray(counts, dtype=np.float64)
        total = int(count.sum()) if count.size else 0
        if total == 0:
            return empty_slots()
        ranks = streams.integers(total, batch_size, stream=0)
        ends = np.cumsum(count)
        lane = np.searchsorted(ends, ranks, side="right")
        local = ranks - (ends[lane] - count[lane])
        split = np.asarray(splits)[lane]
        base = np.where(local < split, np.asarray(bases)[lane], np.asarray(seconds)[lane])
        return np.asarray(tree.get_prefix_sum_idx(base + local + 0.5), dtype=np.int64)

    def extras(self, slots: np.ndarray) -> dict[str, np.ndarray]:
        return self.inner.extras(slots)

    # -- notifications and state ----------------------------------------------------------------

    def on_write(self, slots: np.ndarray) -> None:
        if self.flags is not None:
            self._mark(slots)
        self.inner.on_write(slots)

    def on_remove(self, slots: np.ndarray) -> None:
        if self.flags is not None:
            self.flags[slots] = 0.0
        self.inner.on_remove(slots)

    def on_reset(self) -> None:
        if self.flags is not None:
            self.flags.clear()
        self.inner.on_reset()

    def refresh(self) -> None:
        self.restack()
        self.inner.refresh()

    def restack(self) -> None:
        """Mark every stored slot again (after ``set_batch``, loading, or a new
        ``ctx.stack_num``); the inner sampler's state is left as it is."""
        if self.flags is not None:
            self.flags.clear()
            stored = self.ctx.lanes.stored_in_order()
            if stored.size:
                self._mark(stored)

    def write_hook(self) -> tuple[TreeHook | None, Callable[[np.ndarray], None] | None]:
        tree, rest = self.inner.write_hook()
        if self.flags is None:
            return tree, rest
        mark = self._mark
        if rest is None:
            return tree, mark

        def both(slots: np.ndarray) -> None:
            mark(slots)
            rest(slots)

        return tree, both

    def slot_array(self) -> np.ndarray | None:
        return self.inner.slot_array()

    def restore_slot_state(self, slots: np.ndarray, values: np.ndarray) -> None:
        self.inner.restore_slot_state(slots, values)
        self.refresh()

    def rebuild(self) -> None:
        self.inner.rebuild()
        self.refresh()

    def check_loaded(self) -> None:
        self.inner.check_loaded()

    def options(self) -> dict[str, Any]:
        return self.inner.options()

    def state_dict(self) -> dict[str, Any]:
        # The flags are derived from the data: rebuilt by refresh(), never saved.
        return self.inner.state_dict()

    def check_state(self, state: Mapping[str, Any]) -> None:
        self.inner.check_state(state)

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.inner.load_state_dict(state)
        self.refresh()
