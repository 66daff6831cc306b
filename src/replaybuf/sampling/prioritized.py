"""Prioritized experience replay (Schaul et al., 2015), proportional variant, over any lanes.

Priorities live in a :class:`SegmentTree` indexed by global slot. A slot that
holds no transition has priority 0, so proportional sampling over the whole
tree is sampling over every stored transition of every lane: "prioritized"
and "vector" combine as configuration.

Invariants: ``tree[s] > 0`` iff slot ``s`` holds a transition;
``tree[s] == (|td_s| + eps) ** alpha`` after an applied update, and
``max_prio ** alpha`` for a transition added since. An update sets no
priority that underflows to 0 or exceeds :attr:`PrioritizedSampler.priority_limit`
(``float64 max / (2 * tree bound)``), so ``max_prio ** alpha`` and the tree
total, even with every slot at the limit, stay finite.

Stale updates: ``sample`` stamps its indices with the generations of their
slots (:mod:`replaybuf.sampling.stamps`); an update through those indices
(or with explicit generations) for a slot whose generation moved on since
is skipped and counted in ``stale_updates``, never applied to the newer
transition. Indices without generations (built by hand) are applied.
"""

from __future__ import annotations

import math
import numbers
import sys
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np

from replaybuf.batch._convert import tensor_to_numpy
from replaybuf.core import commit
from replaybuf.core.commit import TreeHook
from replaybuf.core.lazy import imported
from replaybuf.core.segtree import SegmentTree, rebuild_inner
from replaybuf.sampling.base import Sampler, SamplerContext, SamplerSpec, empty_slots
from replaybuf.sampling.sequences import sequence_priorities
from replaybuf.sampling.stamps import stamp_of, stamped

__all__ = ["Prioritized", "PrioritizedSampler"]

_EPS = float(np.finfo(np.float32).eps)
_FLOAT_MAX = float(np.finfo(np.float64).max)
_F64 = np.dtype(np.float64)
_NO_MINS = np.zeros(0)  # "this tree keeps no min-tree"
_NO_GENERATIONS = np.zeros(0, dtype=np.int64)


def _prio() -> ModuleType:
    return imported("replaybuf.sampling.prio_kernels")


def check_number(name: str, value: Any) -> float:
    """``value`` as a finite float, or TypeError/ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.number):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}")
    return float(value)


def _real_numbers(value: Any, name: str) -> np.ndarray:
    """``value`` (array, list, torch tensor) as flat float64, or TypeError naming ``name``."""
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(value, torch.Tensor):
        value = tensor_to_numpy(value, name)
    arr = value if type(value) is np.ndarray else np.asarray(value)
    dtype = arr.dtype
    if dtype == _F64:
        return arr.reshape(-1) if arr.flags.c_contiguous else np.ascontiguousarray(arr).reshape(-1)
    if dtype.kind not in "biuf":
        if arr.size and dtype.kind != "O":
            raise TypeError(f"{name} must hold real numbers, got dtype {dtype}")
        for item in arr.flat:  # an object array of numbers (or an empty one) is fine
            if not isinstance(item, numbers.Real):
                raise TypeError(f"{name} must hold real numbers, got {type(item).__name__}")
        arr = np.asarray(arr, dtype=np.float64) if arr.size else np.zeros(0)
    elif dtype.itemsize > 8 and dtype.kind == "f":
        with np.errstate(all="ignore"):  # a longdouble beyond float64 becomes inf: refused
            arr = arr.astype(np.float64)
    return np.ascontiguousarray(arr, dtype=np.float64).reshape(-1)


def check_beta(beta: Any) -> float:
    """A valid importance-sampling exponent (a finite number >= 0)."""
    beta = check_number("beta", beta)
    if beta < 0:
        raise ValueError(f"beta must be >= 0, got {beta}")
    return beta


@dataclass(frozen=True)
class Prioritized(SamplerSpec):
    """Sampling in proportion to ``priority ** alpha``, with importance weights.

    Parameters
    ----------
    alpha:
        Prioritization exponent (> 0; small values approach uniform sampling).
    beta:
        Initial importance-sampling exponent (>= 0); ``set_beta`` changes it.
    weight_norm:
        Divide the importance weights of a batch by their maximum.

    Examples
    --------
    >>> from replaybuf import ComposedReplayBuffer
    >>> buf = ComposedReplayBuffer([4, 4], sampler=Prioritized(alpha=0.6, beta=0.4))
    >>> hasattr(buf, "update_weight"), buf.options["alpha"]
    (True, 0.6)
    """

    kind = "prioritized"
    alpha: float
    beta: float
    weight_norm: bool = True

    def __post_init__(self) -> None:
        alpha = check_number("alpha", self.alpha)
        if alpha <= 0:
            raise ValueError(f"alpha must be > 0, got {alpha}")
        object.__setattr__(self, "alpha", alpha)
        object.__setattr__(self, "beta", check_beta(self.beta))
        if not isinstance(self.weight_norm, bool | np.bool_):
            raise TypeError(f"weight_norm must be a bool, got {type(self.weight_norm).__name__}")
        object.__setattr__(self, "weight_norm", bool(self.weight_norm))

    def build(self, ctx: SamplerContext) -> PrioritizedSampler:
        """The sampler for the buffer of ``ctx``."""
        return PrioritizedSampler(self, ctx)


class PrioritizedSampler(Sampler):
    """Proportional sampler over a sum tree; serves the buffer's priority methods.

    Examples
    --------
    >>> buf = PrioritizedReplayBuffer(8, alpha=1.0, beta=0.0)
    >>> type(buf.sampler).__name__
    'PrioritizedSampler'
    >>> _ = buf.add(Batch(obs=0, act=0, rew=0.0, terminated=False, truncated=False))
    >>> buf.update_weight(np.array([0]), np.array([3.0]))
    >>> round(float(buf.weight[0]), 4)  # the tree holds float32 priorities
    3.0
    """

    api = ("update_weight", "set_beta", "init_weight", "get_weight", "weight", "stale_updates")
    batch_keys = ("weight",)

    def __init__(self, spec: Prioritized, ctx: SamplerContext) -> None:
        super().__init__(ctx)
        self.alpha = spec.alpha
        # What the compiled commit reads (new slots enter at max_prio ** alpha).
        self._alpha = np.array([spec.alpha], dtype=np.float64)
        self.weight_norm = spec.weight_norm
        # beta, max_prio, min_prio, stale_updates: in the backing, so that every
        # process of a shared buffer sees one value.
        self._scalars = ctx.backing.allocate("sampler/priority/scalars", (4,), np.float64)
        self.beta = spec.beta
        self.max_prio = self.min_prio = 1.0
        self.stale_updates = 0
        # Only weight_norm=False needs the minimum priority on every sample.
        self.weight = SegmentTree(
            ctx.maxsize,
            track_min=not spec.weight_norm,
            backing=ctx.backing,
            name="sampler/priority",
        )

    @property
    def beta(self) -> float:
        """Exponent of the importance weights (``set_beta`` changes it)."""
        return float(self._scalars[0])

    @beta.setter
    def beta(self, value: float) -> None:
        self._scalars[0] = value

    @property
    def max_prio(self) -> float:
        """Largest ``|td| + eps`` applied so far (new transitions get ``max_prio ** alpha``)."""
        return float(self._scalars[1])

    @max_prio.setter
    def max_prio(self, value: float) -> None:
        self._scalars[1] = value

    @property
    def min_prio(self) -> float:
        """Smallest ``|td| + eps`` applied so far."""
        return float(self._scalars[2])

    @min_prio.setter
    def min_prio(self, value: float) -> None:
        self._scalars[2] = value

    @property
    def stale_updates(self) -> int:
        """Updates skipped because their slot was rewritten since it was sampled."""
        return int(self._scalars[3])

    @stale_updates.setter
    def stale_updates(self, value: int) -> None:
        self._scalars[3] = value

    # -- drawing ------------------------------------------------------------------------------

    def draw(self, batch_size: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        tree = self.weight
        if not tree._sum[1] > 0:  # nothing stored (stored slots have positive priority)
            return empty_slots(), {"weight": np.zeros(0)}
        u = self.ctx.streams.uniform(batch_size, stream=0)
        p_min = 0.0 if self.weight_norm else tree.min()
        indices, generations = stamped(batch_size, int(self.ctx.lanes.clock[0]))
        weight = np.empty(batch_size, dtype=np.float64)
        status = _prio().draw_stamped(
            tree._sum,
            tree._bound,
            u,
            self.beta,
            p_min,
            self.ctx.lanes.generation,
            indices,
            generations,
            weight,
        )
        if status != -1:
            tree.sample_proportional(u)  # raises the precise error
        return indices, {"weight": weight}

    def draw_slots(self, batch_size: int) -> np.ndarray:
        if not self.weight._sum[1] > 0:
            return empty_slots()
        slots = self.weight.sample_proportional(self.ctx.streams.uniform(batch_size, stream=0))
        return self._stamp(slots)

    def stamp(self, slots: np.ndarray) -> np.ndarray:
        return self._stamp(np.ascontiguousarray(slots, dtype=np.int64).reshape(-1))

    def _stamp(self, slots: np.ndarray) -> np.ndarray:
        indices, generations = stamped(slots.shape[0], int(self.ctx.lanes.clock[0]))
        _prio().stamp(slots, self.ctx.lanes.generation, indices, generations)
        return indices

    def extras(self, slots: np.ndarray) -> dict[str, np.ndarray]:
        idx = np.asarray(slots, dtype=np.int64)
        flat = np.ascontiguousarray(idx).reshape(-1)
        tree = self.weight
        # weight_norm: (p / p_min) ** -beta normalised by its batch maximum, so p_min
        # cancels and the batch minimum stands in (p_min = 0 asks the kernel for it).
        p_min = 0.0
        if not self.weight_norm:
            p_min = tree.min()
            if not np.isfinite(p_min) or p_min <= 0:
                tree[flat]  # out-of-range slots raise here, as below
                return {"weight": np.ones(idx.shape)}
        out = np.empty(flat.shape[0], dtype=np.float64)
        if _prio().weights_at(tree._sum, tree._bound, flat, self.beta, p_min, out) >= 0:
            tree[flat]  # raises the precise IndexError
        return {"weight": out.reshape(idx.shape)}

    def weights_of(self, slots: np.ndarray) -> np.ndarray:
        return self.weight[slots]

    def _weights(self, p: Any) -> Any:
        p_min = self.weight.min()
        if not np.isfinite(p_min) or p_min <= 0:
            return np.ones_like(p)
        return (p / p_min) ** (-self.beta)

    # -- the buffer's priority methods ----------------------------------------------------------

    def update_weight(
        self, index: Any, new_weight: Any, generation: Any = None, eta: float = 0.9
    ) -> None:
        """Set the priorities of ``index`` from new TD errors: ``(|new_weight| + eps) ** alpha``.

        ``new_weight`` may be a numpy array, a list or a torch tensor with one
        value per index. For sequences (``sample_sequences``), it may hold one
        row of TD errors per start, shape ``(len(index), length)``: each start
        then gets R2D2's ``eta * max|td| + (1 - eta) * mean|td|`` over the
        sequence's real steps. An entry whose slot was rewritten since it was sampled
        is skipped (and counted in ``stale_updates``); the generations come
        from ``generation`` when given (as the buffer's ``generations`` gave
        them), else from the very indices array ``sample`` returned. Other
        indices are applied as they are. Indices must hold transitions, the
        values must be finite and so must the resulting priorities: each must
        be > 0 (a large ``alpha`` can underflow a tiny one to 0, and a slot of
        priority 0 is never sampled) and at most :attr:`priority_limit`, so that
        the priority new transitions get (``max_prio ** alpha``) and the tree
        total stay finite. Nothing changes if any check fails (IndexError,
        TypeError or ValueError naming the position). No indices: nothing to do.
        """
        idx = index if type(index) is np.ndarray else np.asarray(index)
        if idx.dtype.kind not in "iu":
            if idx.size:
                raise TypeError(f"index must hold integers, got dtype {idx.dtype}")
            idx = idx.astype(np.int64)  # e.g. ``[]``, which numpy makes float64
        stamp = stamp_of(index) if generation is None else None
        idx = np.ascontiguousarray(idx, dtype=np.int64).reshape(-1)
        error = self._errors(idx, new_weight, eta)
        if error.shape != idx.shape:
            raise ValueError(f"got {error.size} weights for {idx.size} indices")
        known = _NO_GENERATIONS
        if generation is not None:
            known = np.ascontiguousarray(generation, dtype=np.int64).reshape(-1)
            if known.shape != idx.shape:
                raise ValueError(f"got {known.size} generations for {idx.size} indices")
        if idx.size == 0:
            return
        with self.ctx.lock:
            lanes, tree = self.ctx.lanes, self.weight
            if stamp is not None and stamp.clock != lanes.clock[0]:
                known = stamp.generation  # something was written since the sample: check
            kernels = _prio()
            journal = self.ctx.journal
            if journal is not None:
                journal.mark_tree()
                journal.mark_dirty(idx)
            try:
                status, bad, largest, smallest, stale = kernels.update_priorities(
                    tree._sum,
                    _NO_MINS if tree._min is None else tree._min,
                    tree._bound,
                    idx,
                    error,
                    known,
                    self.alpha,
                    _EPS,
                    self.priority_limit,
                    lanes.edges,
                    lanes.table,
                    lanes.generation,
                )
            finally:
                if journal is not None:
                    journal.done_tree()
            if status != 0:
                self._refuse_update(kernels, status, bad, idx, error, largest)
            self.stale_updates += stale
            if largest > 0:
                self.max_prio = max(self.max_prio, largest)
                self.min_prio = min(self.min_prio, smallest)

    def _errors(self, idx: np.ndarray, new_weight: Any, eta: float) -> np.ndarray:
        """One TD error per index: ``new_weight`` itself, or its sequences' R2D2 mix."""
        torch = sys.modules.get("torch")
        if torch is not None and isinstance(new_weight, torch.Tensor):
            new_weight = tensor_to_numpy(new_weight, "new_weight")
        if np.ndim(new_weight) != 2:
            return _real_numbers(new_weight, "new_weight")
        td = _real_numbers(new_weight, "new_weight").reshape(np.shape(new_weight))
        if td.shape[0] != idx.size or td.shape[1] == 0:
            raise ValueError(
                f"got TD errors of shape {td.shape} for {idx.size} sequence starts "
                "(one row of at least one step per start)"
            )
        with self.ctx.lock:
            return sequence_priorities(self.ctx, idx, td, eta)

    @property
    def priority_limit(self) -> float:
        """The largest priority (``(|td| + eps) ** alpha``) an update may set.

        Every slot at this priority still sums to a finite total (with room
        for rounding), so neither the total nor the priority of new
        transitions can overflow.
        """
        return _FLOAT_MAX / (2 * self.weight._bound)

    def _refuse_update(
        self,
        kernels: ModuleType,
        status: int,
        bad: int,
        idx: np.ndarray,
        error: np.ndarray,
        value: float,
    ) -> None:
        """Raise the error for a refused update (the kernel changed nothing)."""
        if status == kernels.NO_TRANSITION:
            raise IndexError(f"index {int(idx[bad])} holds no transition")
        if status == kernels.NOT_FINITE:
            raise ValueError(f"new_weight holds a NaN or infinite value at position {bad}")
        what = (
            f"new_weight at position {bad} (index {int(idx[bad])}, value {float(error[bad])!r}) "
            f"gives the priority (|new_weight| + eps) ** alpha = {value!r} with alpha={self.alpha}"
        )
        if status == kernels.UNDERFLOW:
            raise ValueError(
                f"{what}, which underflows to 0: a transition of priority 0 is never sampled"
            )
        if status == kernels.TOO_LARGE:
            raise ValueError(
                f"{what}, above {self.priority_limit!r}, the largest priority whose total over "
                f"this buffer's {self.ctx.maxsize} slots stays finite"
            )
        raise ValueError(f"{what}: with it the total priority would overflow to inf")

    def set_beta(self, beta: float) -> None:
        """Set the importance-sampling exponent (also shown in ``options['beta']``)."""
        beta = check_beta(beta)
        with self.ctx.lock:
            self.beta = beta

    def init_weight(self, index: int | np.ndarray) -> None:
        """Give ``index`` the current maximum priority (what new transitions get).

        The indices must be integers naming stored transitions (IndexError,
        TypeError otherwise; nothing changes then): a slot that holds nothing
        keeps priority 0, so it is never sampled.
        """
        slots = np.atleast_1d(np.asarray(index))
        if slots.dtype.kind not in "iu":
            if slots.size:
                raise TypeError(f"index must hold integers, got dtype {slots.dtype}")
            return
        slots = np.ascontiguousarray(slots, dtype=np.int64).reshape(-1)
        with self.ctx.lock:
            lanes = self.ctx.lanes
            outside = (slots < 0) | (slots >= self.ctx.maxsize)
            if outside.any():
                raise IndexError(f"index {int(slots[np.argmax(outside)])} holds no transition")
            empty = ~lanes.is_stored(slots)
            if empty.any():
                raise IndexError(f"index {int(slots[np.argmax(empty)])} holds no transition")
            if self.ctx.journal is not None:
                self.ctx.journal.mark_dirty(slots)
            self.weight[slots] = self._new_leaf()

    def get_weight(self, index: int | np.ndarray) -> Any:
        """Importance-sampling weights ``(p / p_min) ** -beta``, ``p = priority ** alpha``.

        ``p_min`` is the smallest priority of a stored transition, so the
        weights lie in (0, 1].
        """
        with self.ctx.lock:
            return self._weights(self.weight[np.asarray(index, dtype=np.int64)])

    # -- notifications and state ----------------------------------------------------------------

    def on_write(self, slots: np.ndarray) -> None:
        self.weight[slots] = self._new_leaf()

    def _new_leaf(self) -> float:
        """The priority new transitions get, computed as the compiled commit does."""
        return float(commit.kernels().new_leaf(self.max_prio, self.alpha))

    def on_remove(self, slots: np.ndarray) -> None:
        self.weight[slots] = 0.0

    def write_hook(self) -> tuple[TreeHook | None, Callable[[np.ndarray], None] | None]:
        tree = self.weight
        hook = TreeHook(tree._sum, tree._min, tree._bound, self._scalars, self._alpha)
        return hook, None

    def slot_array(self) -> np.ndarray | None:
        tree = self.weight
        return tree._sum[tree._bound : tree._bound + self.ctx.maxsize]

    def restore_slot_state(self, slots: np.ndarray, values: np.ndarray) -> None:
        self.weight[slots] = values

    def rebuild(self) -> None:
        # In place from the leaves: a process killed while rebuilding loses no priority.
        rebuild_inner(self.weight._sum, self.weight._min)

    def on_reset(self) -> None:
        self.weight.clear()

    def options(self) -> dict[str, Any]:
        return {"alpha": self.alpha, "beta": self.beta, "weight_norm": self.weight_norm}

    def state_dict(self) -> dict[str, Any]:
        return {
            "priorities": self.weight[np.arange(self.ctx.maxsize)],
            "beta": self.beta,
            "max_prio": self.max_prio,
            "min_prio": self.min_prio,
            "stale_updates": self.stale_updates,
        }

    def check_state(self, state: Mapping[str, Any]) -> None:
        for key in ("priorities", "beta", "max_prio", "min_prio"):
            if key not in state:
                raise ValueError(f"prioritized sampler state lacks '{key}'")
        check_beta(state["beta"])
        for key in ("max_prio", "min_prio"):
            value = state[key]
            if isinstance(value, bool) or not isinstance(value, int | float | np.number):
                raise TypeError(f"sampler '{key}' must be a number, got {value!r}")
            if not 0 < value < math.inf:
                raise ValueError(f"sampler '{key}' must be finite and positive, got {value!r}")
        prio = np.asarray(state["priorities"])
        if prio.shape != (self.ctx.maxsize,) or prio.dtype.kind not in "fiu":
            raise ValueError(f"sampler 'priorities' must be {self.ctx.maxsize} numbers")
        if not np.isfinite(prio).all() or (prio < 0).any():
            raise ValueError("sampler 'priorities' must be finite and non-negative")
        limit = self.priority_limit
        if prio.size and prio.max() > limit:
            raise ValueError(f"sampler 'priorities' must be at most {limit:.3g} each")
        try:  # Python floats raise on overflow where numpy's would give inf
            new = float(state["max_prio"]) ** self.alpha
        except OverflowError:
            new = math.inf
        if not 0 < new <= limit:
            raise ValueError(
                f"sampler 'max_prio' gives new transitions the priority {new!r} "
                f"(max_prio ** alpha must be positive and at most {limit:.3g})"
            )
        stale = state.get("stale_updates", 0)
        if isinstance(stale, bool) or not isinstance(stale, int | np.integer) or stale < 0:
            raise ValueError(f"sampler 'stale_updates' must be a count, got {stale!r}")

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.check_state(state)
        self.beta = float(state["beta"])
        self.max_prio = float(state["max_prio"])
        self.min_prio = float(state["min_prio"])
        self.weight.clear()
        self.weight[np.arange(self.ctx.maxsize)] = np.asarray(state["priorities"], np.float64)
        self.stale_updates = int(state.get("stale_updates", 0))

    def check_loaded(self) -> None:
        """Raise ValueError unless priorities are positive exactly on the stored slots."""
        stored = self.ctx.lanes.stored_mask()
        prio = self.weight[np.arange(self.ctx.maxsize)]
        if (prio[~stored] != 0).any() or (prio[stored] <= 0).any():
            raise ValueError("sampler 'priorities' must be positive exactly on the stored slots")
