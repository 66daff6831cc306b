"""A plain-Python model of a replay buffer with ``N`` lanes of capacity ``C`` each.

It is written to be obviously right rather than fast: every lane keeps its
transitions in a list of slots plus the list of positions in insertion order,
and every query walks those lists. The property tests in
``test_buffer_model.py`` compare the real buffers against it.

Semantics (the spec's, stated once):

- lane ``j`` owns the global slots ``j * C .. j * C + C - 1``; a lane writes its
  positions ``0, 1, .., C - 1, 0, 1, ..`` and overwrites the oldest when full.
- ``add`` returns ``(slot, ep_rew, ep_len, ep_start)``: ``ep_rew``/``ep_len`` are
  the return and length of the episode that the step ends (counting every step,
  also the overwritten ones), 0 while the episode goes on; ``ep_start`` is the
  global slot where the current episode began, even if it was overwritten since.
- ``prev(i)`` is the previous transition of the lane, unless ``i`` starts an
  episode (the previous transition ended one) or is the lane's oldest stored
  transition: then ``i`` itself. ``next(i)`` is the following transition, unless
  ``i`` ends an episode or is the lane's newest transition: then ``i`` itself.
- ``stack(i, S)`` is ``[prev^(S-1)(i), .., prev(i), i]``.

Only stored slots may be navigated.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass
class LaneModel:
    """One circular lane."""

    capacity: int
    positions: list[dict[str, Any] | None] = field(default_factory=list)
    order: list[int] = field(default_factory=list)  # positions, oldest first
    cursor: int = 0
    ep_return: float = 0.0
    ep_len: int = 0
    ep_start: int = 0

    def __post_init__(self) -> None:
        self.positions = [None] * self.capacity

    def reset(self, keep_statistics: bool) -> None:
        self.positions = [None] * self.capacity
        self.order = []
        self.cursor = 0
        self.ep_start = 0
        if not keep_statistics:
            self.ep_return = 0.0
            self.ep_len = 0


class BufferModel:
    """``lanes`` lanes of ``capacity`` transitions, navigated by global slot."""

    def __init__(self, capacity: int, lanes: int = 1) -> None:
        assert capacity >= 1 and lanes >= 1
        self.capacity = capacity
        self.lanes = [LaneModel(capacity) for _ in range(lanes)]
        # Priorities for the prioritized buffers: slot -> tree value (priority ** alpha).
        self.priority: dict[int, float] = {}

    # -- writing ------------------------------------------------------------------------------

    def add(self, lane: int, transition: dict[str, Any]) -> tuple[int, float, int, int]:
        """Store one transition in ``lane``; returns ``(slot, ep_rew, ep_len, ep_start)``."""
        ln = self.lanes[lane]
        tr = dict(transition)
        tr["terminated"] = bool(tr["terminated"])
        tr["truncated"] = bool(tr["truncated"])
        tr["done"] = tr["terminated"] or tr["truncated"]
        pos = ln.cursor
        if ln.positions[pos] is not None:
            ln.order.remove(pos)
        ln.positions[pos] = tr
        ln.order.append(pos)
        ln.cursor = (pos + 1) % ln.capacity
        ln.ep_return += float(tr["rew"])
        ln.ep_len += 1
        start = self._slot(lane, ln.ep_start)
        if tr["done"]:
            result = (self._slot(lane, pos), ln.ep_return, ln.ep_len, start)
            ln.ep_return, ln.ep_len, ln.ep_start = 0.0, 0, ln.cursor
        else:
            result = (self._slot(lane, pos), 0.0, 0, start)
        return result

    def reset(self, keep_statistics: bool = False) -> None:
        for ln in self.lanes:
            ln.reset(keep_statistics)
        self.priority.clear()

    # -- facts --------------------------------------------------------------------------------

    def __len__(self) -> int:
        return sum(len(ln.order) for ln in self.lanes)

    def _slot(self, lane: int, pos: int) -> int:
        return lane * self.capacity + pos

    def _locate(self, slot: int) -> tuple[LaneModel, int, int]:
        """``(lane, lane id, rank in insertion order)`` of a stored slot."""
        lane, pos = divmod(slot, self.capacity)
        ln = self.lanes[lane]
        if ln.positions[pos] is None:
            raise KeyError(f"slot {slot} holds no transition")
        return ln, lane, ln.order.index(pos)

    def is_stored(self, slot: int) -> bool:
        lane, pos = divmod(slot, self.capacity)
        return 0 <= lane < len(self.lanes) and self.lanes[lane].positions[pos] is not None

    def stored(self) -> list[int]:
        """Every stored slot: lane by lane, oldest first within a lane."""
        return [self._slot(j, p) for j, ln in enumerate(self.lanes) for p in ln.order]

    def transition(self, slot: int) -> dict[str, Any]:
        ln, _, _ = self._locate(slot)
        tr = ln.positions[slot % self.capacity]
        assert tr is not None
        return tr

    def newest(self, lane: int) -> int | None:
        ln = self.lanes[lane]
        return self._slot(lane, ln.order[-1]) if ln.order else None

    # -- navigation ---------------------------------------------------------------------------

    def prev(self, slot: int) -> int:
        ln, lane, rank = self._locate(slot)
        if rank == 0:
            return slot  # the oldest stored transition of its lane
        before = ln.positions[ln.order[rank - 1]]
        assert before is not None
        if before["done"]:
            return slot  # slot starts an episode
        return self._slot(lane, ln.order[rank - 1])

    def next(self, slot: int) -> int:
        ln, lane, rank = self._locate(slot)
        if rank == len(ln.order) - 1 or self.transition(slot)["done"]:
            return slot
        return self._slot(lane, ln.order[rank + 1])

    def stack(self, slot: int, stack_num: int) -> list[int]:
        """``[prev^(S-1)(slot), .., prev(slot), slot]``."""
        out = [slot]
        for _ in range(stack_num - 1):
            out.insert(0, self.prev(out[0]))
        return out

    def stack_complete(self, slot: int, stack_num: int) -> bool:
        """Whether the ``stack_num - 1`` predecessors of ``slot`` are distinct slots."""
        return len(set(self.stack(slot, stack_num))) == stack_num

    def available(self, stack_num: int) -> list[int]:
        """Stored slots (in :meth:`stored` order) with a complete stack."""
        return [s for s in self.stored() if self.stack_complete(s, stack_num)]

    def unfinished_index(self) -> list[int]:
        """The newest transition of every non-empty lane whose episode goes on, lane order."""
        out = []
        for j in range(len(self.lanes)):
            newest = self.newest(j)
            if newest is not None and not self.transition(newest)["done"]:
                out.append(newest)
        return out

    # -- derived columns ----------------------------------------------------------------------

    def column(self, key: str, slots: list[int]) -> list[Any]:
        return [self.transition(s)[key] for s in slots]

    def stacked(self, key: str, slot: int, stack_num: int) -> list[Any]:
        """``key`` over the frame stack of ``slot``."""
        return [self.transition(s)[key] for s in self.stack(slot, stack_num)]

    def rebuilt_obs_next(self, slot: int, stack_num: int) -> list[Any]:
        """obs_next when it is not stored: the (stacked) obs of ``next(slot)``."""
        return self.stacked("obs", self.next(slot), stack_num)
