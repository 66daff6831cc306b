"""Many lanes over one storage: ``ReplayBufferManager`` and ``VectorReplayBuffer``."""

from __future__ import annotations

from abc import ABCMeta
from collections.abc import Sequence
from typing import Any

import numpy as np

from replaybuf._avail import StackAvailability
from replaybuf._rng import Streams
from replaybuf.buffer._inputs import positive_int
from replaybuf.buffer.base import ReplayBuffer
from replaybuf.buffer.prio import PrioritizedReplayBuffer, _check_alpha_beta


class _LaneView(ReplayBuffer):
    """One lane of a many-lane buffer, read as a plain buffer (see ``buffers``).

    Writes must go through the owning buffer, which keeps what a view cannot:
    priorities, availability flags, cache commits. So a view refuses them.
    """

    def _refuse(self, *args: Any, **kwargs: Any) -> Any:
        raise TypeError("a lane view is read-only: add through the buffer that owns the lane")

    add = _refuse
    update = _refuse
    set_batch = _refuse
    reset = _refuse


class _LaneViews:
    """Per-lane views and the operations that a many-lane buffer refuses."""

    _rows_per_lane = True
    _lanes: Any
    _storage: Any
    _streams: Streams
    _avail: StackAvailability | None
    options: dict[str, Any]

    @property
    def buffers(self) -> tuple[ReplayBuffer, ...]:
        """One ``ReplayBuffer`` per lane, viewing this buffer's memory and lane state.

        Reading, navigating and sampling through a view work as on a plain
        buffer (with the lane's own generator); writing through it raises.
        """
        return tuple(self._lane_view(j) for j in range(self._lanes.num))

    def _lane_view(self, lane: int) -> ReplayBuffer:
        view = _LaneView.__new__(_LaneView)
        state = dict(self.__dict__)
        lo, hi = int(self._lanes.edges[lane]), int(self._lanes.edges[lane + 1])
        state["_lanes"] = self._lanes.view(lane)
        state["_storage"] = self._storage.rows(lo, hi)
        state["maxsize"] = hi - lo
        state["_streams"] = self._streams.view(lane + 1)
        state["options"] = dict(self.options)
        view.__dict__.update(state)
        if self._avail is not None:
            # Flags are per slot of the whole tree: a view rebuilds its own.
            view._avail = StackAvailability(view.maxsize, view.stack_num)
            view._mark_available(view._lanes.stored_in_order())
        return view

    def update(self, buffer: ReplayBuffer) -> np.ndarray:
        """Not supported: which lane would the data go to? Add it lane by lane instead."""
        raise NotImplementedError(f"{type(self).__name__} cannot be updated from another buffer")


def _vector_capacities(total_size: int, buffer_num: int) -> np.ndarray:
    total_size = positive_int(total_size, "total_size")
    buffer_num = positive_int(buffer_num, "buffer_num")
    return np.full(buffer_num, -(-total_size // buffer_num), dtype=np.int64)


# ABCMeta only for register(): prioritized and HER vector buffers count as managers
# for isinstance without inheriting from this class.
class ReplayBufferManager(_LaneViews, ReplayBuffer, metaclass=ABCMeta):
    """One buffer made of several lanes (sub-buffers) laid out in one contiguous storage.

    Each lane is a circular queue of its own with its own episode tracking;
    ``prev``/``next`` and frame stacks never cross a lane edge; sampling is
    uniform over every stored transition.

    Parameters
    ----------
    buffer_list:
        Empty ``ReplayBuffer`` objects with the same configuration; lane ``j``
        gets the capacity of ``buffer_list[j]``. The buffers themselves are not
        used afterwards.

    Examples
    --------
    >>> buf = ReplayBufferManager([ReplayBuffer(3), ReplayBuffer(3)])
    >>> buf.subbuffer_edges
    array([0, 3, 6])
    """

    def __init__(self, buffer_list: Sequence[ReplayBuffer]) -> None:
        buffers = list(buffer_list)
        if not buffers:
            raise ValueError("buffer_list is empty: a manager needs at least one buffer")
        first = buffers[0]
        for j, buf in enumerate(buffers):
            if type(buf) is not ReplayBuffer:
                raise TypeError(
                    f"buffer_list[{j}] is a {type(buf).__name__}; a ReplayBufferManager manages "
                    "plain ReplayBuffer lanes (for prioritized lanes use "
                    "PrioritizedVectorReplayBuffer)"
                )
            if buf.options != first.options or buf._random_seed != first._random_seed:
                raise ValueError(f"buffer_list[{j}] is configured differently from buffer_list[0]")
            if len(buf) or buf._storage.tree:
                raise ValueError(
                    f"buffer_list[{j}] is not empty; a manager starts from empty buffers"
                )
        self._configure(np.array([b.maxsize for b in buffers], dtype=np.int64), *first._settings())


class VectorReplayBuffer(ReplayBufferManager):
    """``buffer_num`` lanes of ``ceil(total_size / buffer_num)`` transitions each.

    The usual buffer for vectorized environments: environment ``i`` writes
    to lane ``i`` through ``add(batch, buffer_ids=...)``.

    Parameters
    ----------
    total_size:
        Total capacity (rounded up to a multiple of ``buffer_num``).
    buffer_num:
        Number of lanes.
    **kwargs:
        ``stack_num``, ``ignore_obs_next``, ``save_only_last_obs``,
        ``sample_avail``, ``random_seed``, as for :class:`ReplayBuffer`.

    Examples
    --------
    >>> buf = VectorReplayBuffer(total_size=100, buffer_num=4)
    >>> buf.subbuffer_edges
    array([  0,  25,  50,  75, 100])
    """

    def __init__(self, total_size: int, buffer_num: int, **kwargs: Any) -> None:
        capacities = _vector_capacities(total_size, buffer_num)
        probe = ReplayBuffer(int(capacities[0]), **kwargs)  # validates kwargs, names bad ones
        self._configure(capacities, *probe._settings())


class PrioritizedVectorReplayBuffer(_LaneViews, PrioritizedReplayBuffer):
    """Prioritized replay over ``buffer_num`` lanes of ``ceil(total_size / buffer_num)`` each.

    One sum tree spans every lane, so sampling is proportional to priority
    over all stored transitions; lanes keep their own episodes as in
    :class:`VectorReplayBuffer`. It counts as a :class:`ReplayBufferManager`
    for ``isinstance``.

    Examples
    --------
    >>> buf = PrioritizedVectorReplayBuffer(100, 4, alpha=0.6, beta=0.4)
    >>> buf.buffer_num, buf.maxsize
    (4, 100)
    """

    def __init__(
        self,
        total_size: int,
        buffer_num: int,
        alpha: float,
        beta: float,
        weight_norm: bool = True,
        **kwargs: Any,
    ) -> None:
        alpha, beta = _check_alpha_beta(alpha, beta)
        capacities = _vector_capacities(total_size, buffer_num)
        probe = ReplayBuffer(int(capacities[0]), **kwargs)
        self._configure(capacities, *probe._settings())
        self._init_priorities(alpha, beta, weight_norm)


ReplayBufferManager.register(PrioritizedVectorReplayBuffer)
