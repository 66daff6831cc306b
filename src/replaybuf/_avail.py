"""Which transitions have a complete frame stack, kept up to date in O(log n) per write.

A slot is *available* (``sample_avail=True``) when its ``stack_num - 1``
predecessors are distinct stored slots: the stack neither starts before
the episode nor runs past the lane's oldest transition.

Invariant: ``flags[s]`` (a sum tree of 0/1 per slot) says whether slot ``s``
was available when it was last written. That stays true afterwards except
for the first ``stack_num - 1`` transitions of a full lane in insertion
order, whose stacks now reach the overwritten past; those are excluded at
query time. So the available set, in the reference's order (lane by lane,
oldest first), is "flagged slots minus each full lane's first few", and the
r-th available slot is a prefix-sum search in the tree.
"""

from __future__ import annotations

import numpy as np

from replaybuf._lanes import LaneState
from replaybuf._rng import Streams
from replaybuf.segtree import SegmentTree


class StackAvailability:
    """Availability flags of ``maxsize`` slots for stacks of ``stack_num`` frames."""

    def __init__(self, maxsize: int, stack_num: int) -> None:
        self.stack_num = stack_num
        self.flags = SegmentTree(maxsize)

    def mark(self, slots: np.ndarray, available: np.ndarray) -> None:
        """Record, for freshly written ``slots``, whether each was available (a subset)."""
        value = np.zeros(slots.shape[0], dtype=np.float64)
        value[np.isin(slots, available)] = 1.0
        self.flags[slots] = value

    def _lane_parts(self, lanes: LaneState) -> list[tuple[int, list[tuple[int, int]], int]]:
        """Per non-empty lane: (lane, insertion-order segments, excluded count)."""
        parts = []
        head = self.stack_num - 1
        for j in np.flatnonzero(lanes.lengths):
            lo, n, cap = int(lanes.offset[j]), int(lanes.lengths[j]), int(lanes.capacity[j])
            if n < cap:
                parts.append((int(j), [(lo, lo + n)], 0))
                continue
            cur = lo + int(lanes.cursor[j])
            segments = [(cur, lo + cap), (lo, cur)]
            first = lanes.lane_order(int(j))[:head]
            excluded = int(self.flags[first].sum()) if first.size else 0
            parts.append((int(j), segments, excluded))
        return parts

    def contains(self, slots: np.ndarray, lanes: LaneState) -> np.ndarray:
        """Whether each of ``slots`` is available now."""
        ok = self.flags[slots] > 0
        head = self.stack_num - 1
        full = np.flatnonzero(lanes.lengths == lanes.capacity)
        if head and full.size:
            first = np.concatenate([lanes.lane_order(int(j))[:head] for j in full])
            ok &= ~np.isin(slots, first)
        return ok

    def in_order(self, lanes: LaneState) -> np.ndarray:
        """Every available slot, lane by lane, oldest first (O(n))."""
        out = []
        for j, _, excluded in self._lane_parts(lanes):
            order = lanes.lane_order(j)
            out.append(order[self.flags[order] > 0][excluded:])
        if not out:
            return np.zeros(0, dtype=np.int64)
        return np.concatenate(out)

    def draw(self, lanes: LaneState, streams: Streams, batch_size: int) -> np.ndarray:
        """``batch_size`` available slots: ``choice(self.in_order(lanes), batch_size)`` with
        the buffer's generator.

        The same stream as that O(n) expression, in O(lanes + batch_size * log n).
        """
        parts = self._lane_parts(lanes)
        tree = self.flags
        counts, bases, splits, seconds = [], [], [], []
        for _, segments, excluded in parts:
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
            return np.zeros(0, dtype=np.int64)
        ranks = streams.integers(0, total, batch_size)
        ends = np.cumsum(count)
        lane = np.searchsorted(ends, ranks, side="right")
        local = ranks - (ends[lane] - count[lane])
        split = np.asarray(splits)[lane]
        base = np.where(local < split, np.asarray(bases)[lane], np.asarray(seconds)[lane])
        return np.asarray(tree.get_prefix_sum_idx(base + local + 0.5), dtype=np.int64)
