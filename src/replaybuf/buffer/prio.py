"""Prioritized experience replay (Schaul et al., 2015) over one lane or many.

Priorities live in a :class:`SegmentTree` indexed by global slot. A slot that
holds no transition has priority 0, so proportional sampling over the whole
tree is sampling over every stored transition of every lane: "prioritized"
and "vector" combine as configuration, not through a second base class.

Invariants: ``tree[s] > 0`` iff slot ``s`` holds a transition;
``tree[s] == (|td_s| + eps) ** alpha`` after ``update_weight``, and
``max_prio ** alpha`` for a transition added since.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from replaybuf._lazy import kernels
from replaybuf.batch import Batch
from replaybuf.buffer.base import ReplayBuffer
from replaybuf.segtree import SegmentTree

_EPS = float(np.finfo(np.float32).eps)
_NO_MINS = np.zeros(0)  # update_priorities' "this tree keeps no min-tree"


def _check_alpha_beta(alpha: Any, beta: Any) -> tuple[float, float]:
    for name, value in (("alpha", alpha), ("beta", beta)):
        if isinstance(value, bool) or not isinstance(value, int | float | np.number):
            raise TypeError(f"{name} must be a number, got {type(value).__name__}")
        if not np.isfinite(value):
            raise ValueError(f"{name} must be finite, got {value}")
    if alpha <= 0:
        raise ValueError(f"alpha must be > 0, got {alpha}")
    if beta < 0:
        raise ValueError(f"beta must be >= 0, got {beta}")
    return float(alpha), float(beta)


class PrioritizedReplayBuffer(ReplayBuffer):
    """A replay buffer that samples transitions in proportion to ``priority ** alpha``.

    Parameters
    ----------
    size:
        Capacity in transitions.
    alpha:
        Prioritization exponent (> 0; small values approach uniform sampling).
    beta:
        Importance-sampling exponent (>= 0), usually annealed towards 1 with
        :meth:`set_beta`.
    weight_norm:
        Divide the importance weights of a batch by their maximum.
    **kwargs:
        As for :class:`ReplayBuffer`.

    Sampled batches carry the importance weights in ``batch.weight``; feed
    the new TD errors back with :meth:`update_weight`.

    Examples
    --------
    >>> buf = PrioritizedReplayBuffer(size=8, alpha=0.6, beta=0.4)
    >>> for i in range(4):
    ...     _ = buf.add(Batch(obs=i, act=0, rew=0.0, terminated=False, truncated=False))
    >>> batch, idx = buf.sample(2)
    >>> batch.weight
    array([1., 1.])
    >>> buf.update_weight(idx, np.array([0.5, 2.0]))
    """

    def __init__(
        self,
        size: int,
        alpha: float,
        beta: float,
        weight_norm: bool = True,
        **kwargs: Any,
    ) -> None:
        alpha, beta = _check_alpha_beta(alpha, beta)
        super().__init__(size, **kwargs)
        self._init_priorities(alpha, beta, weight_norm)

    def _init_priorities(self, alpha: float, beta: float, weight_norm: bool) -> None:
        if not isinstance(weight_norm, bool | np.bool_):
            raise TypeError(f"weight_norm must be a bool, got {type(weight_norm).__name__}")
        self._alpha, self._beta = alpha, beta
        self._weight_norm = bool(weight_norm)
        self._max_prio = self._min_prio = 1.0
        # Only weight_norm=False needs the minimum priority on every sample.
        self.weight = SegmentTree(self.maxsize, track_min=not self._weight_norm)
        self.options.update(alpha=alpha, beta=beta, weight_norm=self._weight_norm)

    # -- priorities ---------------------------------------------------------------------------

    def _after_write(self, slots: np.ndarray) -> None:
        super()._after_write(slots)
        self.weight[np.asarray(slots, dtype=np.int64)] = self._max_prio**self._alpha

    def init_weight(self, index: int | np.ndarray) -> None:
        """Give ``index`` the current maximum priority (what new transitions get)."""
        self.weight[np.atleast_1d(np.asarray(index, dtype=np.int64))] = self._max_prio**self._alpha

    def set_beta(self, beta: float) -> None:
        """Set the importance-sampling exponent (also shown in ``options['beta']``)."""
        _, beta = _check_alpha_beta(self._alpha, beta)
        self._beta = beta
        self.options["beta"] = beta

    def update_weight(self, index: np.ndarray, new_weight: Any) -> None:
        """Set the priorities of ``index`` from new TD errors: ``(|new_weight| + eps) ** alpha``.

        ``new_weight`` may be a numpy array, a list or a torch tensor with one
        value per index. Indices must hold transitions and the values must be
        finite; nothing changes if either check fails.
        """
        idx = index if type(index) is np.ndarray else np.asarray(index)
        if idx.dtype.kind not in "iu":
            raise TypeError(f"index must hold integers, got dtype {idx.dtype}")
        idx = np.ascontiguousarray(idx, dtype=np.int64).reshape(-1)
        torch = sys.modules.get("torch")
        if torch is not None and isinstance(new_weight, torch.Tensor):
            new_weight = new_weight.detach().cpu().numpy()
        error = np.ascontiguousarray(new_weight, dtype=np.float64).reshape(-1)
        if error.shape != idx.shape:
            raise ValueError(f"got {error.size} weights for {idx.size} indices")
        if idx.size == 0:
            return
        tree = self.weight
        status, bad, largest, smallest = kernels().update_priorities(
            tree._sum,
            _NO_MINS if tree._min is None else tree._min,
            tree._bound,
            idx,
            error,
            self._alpha,
            _EPS,
            self._lanes.edges,
            self._lanes.table,
        )
        if status == 1:
            raise IndexError(f"index {int(idx[bad])} holds no transition")
        if status == 2:
            raise ValueError(f"new_weight holds a NaN or infinite value at position {bad}")
        self._max_prio = max(self._max_prio, largest)
        self._min_prio = min(self._min_prio, smallest)

    def get_weight(self, index: int | np.ndarray) -> Any:
        """Importance-sampling weights ``(p / p_min) ** -beta``, ``p = priority ** alpha``.

        ``p_min`` is the smallest priority of a stored transition, so the
        weights lie in (0, 1].
        """
        p = self.weight[np.asarray(index, dtype=np.int64)]
        p_min = self.weight.min()
        if not np.isfinite(p_min) or p_min <= 0:
            return np.ones_like(p)
        return (p / p_min) ** (-self._beta)

    # -- sampling -----------------------------------------------------------------------------

    def sample_indices(self, batch_size: int | None) -> np.ndarray:
        """Proportional to priority for ``batch_size > 0``; otherwise as :class:`ReplayBuffer`."""
        if (
            isinstance(batch_size, int | np.integer)
            and not isinstance(batch_size, bool)
            and batch_size > 0
        ):
            if len(self) == 0:
                return np.zeros(0, dtype=np.int64)
            slots = self.weight.sample_proportional(self._streams.uniform(0, int(batch_size)))
            if self._avail is not None:
                slots = self._redraw_incomplete_stacks(slots)
            return slots
        return super().sample_indices(batch_size)

    def sample(self, batch_size: int | None) -> tuple[Batch, np.ndarray]:
        """``(batch, indices)`` drawn by priority; ``batch.weight`` holds the IS weights."""
        if (
            self._avail is None
            and isinstance(batch_size, int | np.integer)
            and not isinstance(batch_size, bool)
            and batch_size > 0
            and len(self) > 0
        ):
            # Draw, read the priorities and weigh them in one kernel pass.
            u = self._streams.uniform(0, int(batch_size))
            p_min = 0.0 if self._weight_norm else self.weight.min()
            indices, weight = self.weight._sample_weighted(u, self._beta, p_min)
            batch = ReplayBuffer._batch_at(self, indices)
            batch.__dict__["weight"] = weight
            return batch, indices
        return super().sample(batch_size)

    def _redraw_incomplete_stacks(self, slots: np.ndarray) -> np.ndarray:
        """With ``sample_avail``, draw again (by priority) for slots without a full stack.

        Rejection keeps the distribution proportional to priority over the
        available slots; a buffer with none gives an empty sample.
        """
        assert self._avail is not None
        for _ in range(64):
            bad = np.flatnonzero(~self._avail.contains(slots, self._lanes))
            if bad.size == 0:
                return slots
            slots[bad] = self.weight.sample_proportional(self._streams.uniform(0, bad.size))
        # Rarely reached (almost all priority sits on incomplete stacks): draw the
        # rest exactly, by priority over the available slots, in O(n).
        pool = self._avail.in_order(self._lanes)
        cdf = np.cumsum(self.weight[pool]) if pool.size else np.zeros(0)
        if cdf.size == 0 or cdf[-1] <= 0:
            return np.zeros(0, dtype=np.int64)
        bad = np.flatnonzero(~self._avail.contains(slots, self._lanes))
        u = self._streams.uniform(0, bad.size) * cdf[-1]
        slots[bad] = pool[np.minimum(np.searchsorted(cdf, u, side="right"), pool.size - 1)]
        return slots

    def _batch_at(self, slots: Any) -> Batch:
        batch = super()._batch_at(slots)
        p = self.weight[np.asarray(slots, dtype=np.int64)]
        if self._weight_norm:
            if np.size(p) == 0:
                weight = np.asarray(p, dtype=np.float64)
            else:
                # (p / p_min) ** -beta normalised by its batch maximum: p_min cancels.
                weight = (p / np.min(p)) ** (-self._beta)
        else:
            weight = self.get_weight(slots)
        batch.__dict__["weight"] = weight
        return batch

    def _persist_config(self) -> dict[str, Any]:
        config = super()._persist_config()
        config.update(alpha=self._alpha, beta=self._beta, weight_norm=self._weight_norm)
        config.update(max_prio=self._max_prio, min_prio=self._min_prio)
        return config

    def _persist_extra(self) -> dict[str, np.ndarray]:
        return {"priorities": self.weight[np.arange(self.maxsize)]}

    def _restore_extra(self, config: dict[str, Any], extra: dict[str, np.ndarray]) -> None:
        alpha, beta = _check_alpha_beta(config["alpha"], config["beta"])
        weight_norm = config["weight_norm"]
        if not isinstance(weight_norm, bool):
            raise TypeError(f"setting 'weight_norm' must be a bool, got {weight_norm!r}")
        self._init_priorities(alpha, beta, weight_norm)
        for key in ("max_prio", "min_prio"):
            value = config[key]
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise TypeError(f"setting '{key}' must be a number, got {value!r}")
            if not (0 < value < np.inf):
                raise ValueError(f"setting '{key}' must be finite and positive, got {value!r}")
        self._max_prio = float(config["max_prio"])
        self._min_prio = float(config["min_prio"])
        prio = np.asarray(extra["priorities"], dtype=np.float64)
        if prio.shape != (self.maxsize,) or not np.isfinite(prio).all() or (prio < 0).any():
            raise ValueError("priorities must be maxsize finite non-negative numbers")
        stored = self._lanes.stored_mask()
        if (prio[~stored] != 0).any() or (prio[stored] <= 0).any():
            raise ValueError("priorities must be positive exactly on the stored slots")
        self.weight[np.arange(self.maxsize)] = prio

    def reset(self, keep_statistics: bool = False) -> None:
        """Forget every transition and its priority."""
        super().reset(keep_statistics)
        self.weight = SegmentTree(self.maxsize, track_min=not self._weight_norm)
