"""The sampler seam: how a buffer draws slots, and what it tells the sampler.

A sampling strategy is two things in one module:

- a *spec*, a frozen dataclass of its settings (``Uniform()``,
  ``Prioritized(alpha=0.6, beta=0.4)``), which is what a buffer's
  configuration holds and what a file records (:meth:`SamplerSpec.settings`);
- a *sampler*, built from the spec for one buffer (:meth:`SamplerSpec.build`),
  which owns the strategy's state (priorities, ...), allocated through the
  buffer's backing, and serialises it.

The buffer asks a sampler for slots (:meth:`Sampler.draw`), for every
sampleable slot (:meth:`Sampler.candidates`) and for per-row extras of a
batch (:meth:`Sampler.extras`, e.g. importance weights), and tells it about
writes, removals, resets and data replaced under it. A *filter* (complete
frame stacks) is a sampler that wraps another; a *transform* (hindsight
relabelling) acts on the sampled batch. Neither needs a buffer class of its
own: every face is a buffer configured with a spec.

Names a sampler lists in ``api`` become attributes of its buffer
(``update_weight``, ``set_beta`` and ``weight`` of the prioritized sampler),
so a buffer has ``update_weight`` exactly when its sampler takes updates.
"""

from __future__ import annotations

import dataclasses
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar

import numpy as np

from replaybuf.core.backing import Backing
from replaybuf.core.commit import TreeHook
from replaybuf.core.generators import Streams
from replaybuf.core.lanes import LaneState

if TYPE_CHECKING:
    from replaybuf.batch import Batch
    from replaybuf.core.storage import ColumnStorage

__all__ = [
    "Sampler",
    "SamplerContext",
    "SamplerSpec",
    "Transform",
    "TransformSpec",
    "sampler_spec",
    "transform_spec",
]

_NO_EXTRAS: dict[str, np.ndarray] = {}


@dataclass
class SamplerContext:
    """What a sampler (or transform) may use of the buffer it serves.

    Attributes
    ----------
    backing:
        Where the sampler allocates its state (names under ``sampler/``).
    lanes:
        The buffer's lanes (episode bookkeeping and pointers).
    storage:
        The buffer's columns.
    streams:
        The buffer's generators (generator 0 is the buffer's own).
    stack_num:
        Frames per stack.
    save_obs_next:
        Whether ``obs_next`` is stored (else it is rebuilt from the next ``obs``).
    lock:
        The buffer's lock; a sampler's ``api`` methods hold it.
    live:
        True for a lane view: derived state is recomputed on every call
        instead of being kept up to date by write notifications.
    journal:
        The undo journal (:mod:`replaybuf.core.journal`) of a memory-mapped or
        shared buffer, None in RAM: a sampler that writes per-slot state
        outside an add marks it there.

    Examples
    --------
    A sampler spec builds its sampler from the context of the buffer it serves:

    >>> from replaybuf.sampling import SamplerContext, Uniform
    >>> class Newest(Uniform):  # draws the newest transitions only (a sketch)
    ...     def build(self, ctx: SamplerContext):
    ...         print("lanes:", ctx.lanes.num, "stack_num:", ctx.stack_num)
    ...         return super().build(ctx)
    >>> buf = ComposedReplayBuffer(8, sampler=Newest())
    lanes: 1 stack_num: 1
    """

    backing: Backing
    lanes: LaneState
    storage: ColumnStorage
    streams: Streams
    stack_num: int
    save_obs_next: bool
    lock: Any  # threading.RLock, or a ProcessLock for a shared buffer
    live: bool = False
    # The undo journal of a buffer whose arrays outlive its process (None in RAM).
    journal: Any = dataclasses.field(default=None, repr=False, compare=False)
    # The reading code's per-schema plan, rebuilt when the storage's version moves.
    read_plan: Any = dataclasses.field(default=None, repr=False, compare=False)

    @property
    def maxsize(self) -> int:
        """Number of slots."""
        return self.lanes.total

    def nav(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(edges, lane table, done)``: what the navigation kernels read."""
        done = self.storage.tree.get("done")
        if not isinstance(done, np.ndarray):
            done = np.zeros(self.lanes.total, dtype=bool)  # nothing stored yet
        return self.lanes.edges, self.lanes.table, done


class Sampler(ABC):
    """Draws slots of one buffer; built by a :class:`SamplerSpec`.

    Calls arrive with the buffer's lock held. ``draw``/``draw_slots`` return
    no slots when there is nothing to draw (a cheap test is theirs to make:
    the buffer does not count its transitions on every sample).

    Examples
    --------
    >>> from replaybuf.sampling import Sampler
    >>> buf = ReplayBuffer(8)
    >>> isinstance(buf.sampler, Sampler), type(buf.sampler).__name__
    (True, 'UniformSampler')
    """

    api: ClassVar[tuple[str, ...]] = ()
    # Keys extras() adds to batches: they cannot also be stored columns.
    batch_keys: ClassVar[tuple[str, ...]] = ()
    # True when draws are uniform over the stored slots (a filter can then draw exactly).
    uniform: ClassVar[bool] = False

    def __init__(self, ctx: SamplerContext) -> None:
        self.ctx = ctx

    @abstractmethod
    def draw_slots(self, batch_size: int) -> np.ndarray:
        """``batch_size`` slots (int64), with replacement; none if nothing can be drawn."""

    def draw(self, batch_size: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Slots and their per-row extras (see :meth:`extras`), as one sample needs them."""
        slots = self.draw_slots(batch_size)
        return slots, self.extras(slots)

    def stamp(self, slots: np.ndarray) -> np.ndarray:
        """``slots`` as indices this sampler's updates recognise (see :mod:`.stamps`).

        For slots gathered outside :meth:`draw` (a filter's redraws, a
        sequence sampler's accepted starts); a sampler without updates
        returns them as they are.
        """
        return slots

    def candidates(self) -> np.ndarray:
        """Every slot this sampler can draw, lane by lane, oldest first."""
        return self.ctx.lanes.stored_in_order()

    def extras(self, slots: np.ndarray) -> dict[str, np.ndarray]:
        """Keys this sampler adds to a batch of ``slots`` (none by default)."""
        return _NO_EXTRAS

    def weights_of(self, slots: np.ndarray) -> np.ndarray | None:
        """Relative probabilities of drawing ``slots`` (None: all equal)."""
        return None

    def on_write(self, slots: np.ndarray) -> None:
        """New transitions were written at ``slots``."""
        return None

    def write_hook(self) -> tuple[TreeHook | None, Callable[[np.ndarray], None] | None]:
        """What every write does for this sampler: the sum tree new slots enter (done in
        the compiled commit), and what else hears about the written slots afterwards.

        The default: no tree, and :meth:`on_write` when a sampler overrides it.
        """
        listens = type(self).on_write is not Sampler.on_write
        return None, (self.on_write if listens else None)

    def on_remove(self, slots: np.ndarray) -> None:
        """``slots`` hold nothing any more (a cache lane was emptied)."""
        return None

    def on_reset(self) -> None:
        """Every transition was forgotten."""
        return None

    def refresh(self) -> None:
        """The stored data changed under the sampler (``set_batch``, loading): rebuild
        whatever the sampler derives from it, keeping its own state."""
        return None

    def slot_array(self) -> np.ndarray | None:
        """The per-slot state (one float64 per slot, a view) that the undo journal keeps
        for every written slot and a rollback restores; None if there is none."""
        return None

    def restore_slot_state(self, slots: np.ndarray, values: np.ndarray) -> None:
        """Undo a write: ``slots`` held ``values`` in :meth:`slot_array` before it."""
        self.refresh()

    def rebuild(self) -> None:
        """Recompute what is derived from the per-slot state (after a process died
        half-way through an update of it)."""
        self.refresh()

    def check_loaded(self) -> None:
        """After a whole state was loaded: raise ValueError if the sampler's state
        contradicts the lanes (a priority on an empty slot, say)."""
        return None

    def options(self) -> dict[str, Any]:
        """Settings shown in the buffer's ``options``."""
        return {}

    def state_dict(self) -> dict[str, Any]:
        """The sampler's state: arrays and plain numbers (copies)."""
        return {}

    def check_state(self, state: Mapping[str, Any]) -> None:
        """Raise ValueError (naming the field) unless ``state`` fits this sampler."""
        return None

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Adopt ``state`` (checked first; nothing changes if it is refused)."""
        self.check_state(state)


class Transform(ABC):
    """Acts on sampled batches of one buffer; built by a :class:`TransformSpec`.

    Examples
    --------
    >>> from replaybuf.sampling import Hindsight, Transform
    >>> spec = Hindsight(compute_reward_fn=lambda achieved, desired: 0.0, horizon=4)
    >>> buf = ComposedReplayBuffer(8, transforms=[spec])
    >>> [isinstance(t, Transform) for t in buf._transforms]
    [True]
    """

    api: ClassVar[tuple[str, ...]] = ()
    # Of ``api``, the names that may be assigned through the buffer.
    settable: ClassVar[tuple[str, ...]] = ()

    def __init__(self, ctx: SamplerContext) -> None:
        self.ctx = ctx

    def check_add(self, data: Mapping[str, Any]) -> None:
        """Raise ValueError if ``data`` (an ``add`` input) cannot serve this transform."""
        return None

    @abstractmethod
    def apply(self, batch: Batch, indices: np.ndarray) -> None:
        """Change ``batch`` (sampled at ``indices``) in place; never the storage."""

    def options(self) -> dict[str, Any]:
        """Settings shown in the buffer's ``options``."""
        return {}


@dataclass(frozen=True)
class _Spec:
    """Common part of sampler and transform specs: a kind and persisted settings.

    A subclass with a ``kind`` registers itself in its family's ``_kinds``, which
    is how a file's ``sampler = "prioritized"`` finds its spec class.
    """

    kind: ClassVar[str] = ""
    _kinds: ClassVar[dict[str, type[_Spec]]]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        # Only a class that names its own kind registers: a subclass that inherits
        # ``kind`` must not take over its parent's entry (files would load as it).
        kind = cls.__dict__.get("kind", "")
        if not kind:
            return
        known = cls._kinds.get(kind)
        if known is not None and (known.__module__, known.__qualname__) != (
            cls.__module__,
            cls.__qualname__,
        ):
            raise TypeError(
                f"{cls.__qualname__} claims the kind {kind!r} of {known.__module__}."
                f"{known.__qualname__}: a kind names one spec class in files"
            )
        cls._kinds[kind] = cls

    def settings(self) -> dict[str, Any]:
        """The settings a file records: every field not marked ``persist=False``."""
        return {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if f.metadata.get("persist", True)
        }


@dataclass(frozen=True)
class SamplerSpec(_Spec):
    """Settings of a sampling strategy; :meth:`build` makes its sampler for one buffer.

    Examples
    --------
    >>> from replaybuf.sampling import Prioritized, SamplerSpec
    >>> spec = Prioritized(alpha=0.6, beta=0.4)
    >>> isinstance(spec, SamplerSpec), spec.kind, spec.settings()
    (True, 'prioritized', {'alpha': 0.6, 'beta': 0.4, 'weight_norm': True})
    """

    _kinds: ClassVar[dict[str, type[_Spec]]] = {}

    def build(self, ctx: SamplerContext) -> Sampler:
        """The sampler of these settings for the buffer of ``ctx``."""
        raise NotImplementedError


@dataclass(frozen=True)
class TransformSpec(_Spec):
    """Settings of a batch transform; :meth:`build` makes it for one buffer.

    Examples
    --------
    >>> from replaybuf.sampling import Hindsight, TransformSpec
    >>> spec = Hindsight(compute_reward_fn=lambda achieved, desired: 0.0, horizon=4)
    >>> isinstance(spec, TransformSpec), spec.kind, spec.settings()
    (True, 'hindsight', {'horizon': 4, 'future_k': 8.0})
    """

    _kinds: ClassVar[dict[str, type[_Spec]]] = {}

    def build(self, ctx: SamplerContext) -> Transform:
        """The transform of these settings for the buffer of ``ctx``."""
        raise NotImplementedError

    def check_stack_num(self, stack_num: int) -> None:
        """Raise ValueError if the transform cannot work with ``stack_num`` frames."""


def sampler_spec(kind: str, settings: Mapping[str, Any]) -> SamplerSpec:
    """The spec of sampler ``kind`` with ``settings`` (from a file); ValueError if unknown.

    Examples
    --------
    >>> from replaybuf.sampling import sampler_spec
    >>> sampler_spec("prioritized", {"alpha": 0.6, "beta": 0.4})
    Prioritized(alpha=0.6, beta=0.4, weight_norm=True)
    """
    return _from_settings(SamplerSpec._kinds, "sampler", kind, settings)  # type: ignore[return-value]


def transform_spec(
    kind: str, settings: Mapping[str, Any], code: Mapping[str, Any] | None = None
) -> TransformSpec:
    """The spec of transform ``kind`` with ``settings`` (from a file); ValueError if unknown.

    ``code`` gives the fields a file does not hold (a reward function).

    Examples
    --------
    >>> from replaybuf.sampling import transform_spec
    >>> def reward(achieved, desired):
    ...     return 0.0
    >>> spec = transform_spec("hindsight", {"horizon": 4}, code={"compute_reward_fn": reward})
    >>> spec.horizon, spec.compute_reward_fn is reward
    (4, True)
    """
    spec = _from_settings(TransformSpec._kinds, "transform", kind, settings, code or {})
    return spec  # type: ignore[return-value]


def _from_settings(
    registry: Mapping[str, type[_Spec]],
    what: str,
    kind: str,
    settings: Mapping[str, Any],
    code: Mapping[str, Any] | None = None,
) -> _Spec:
    cls = registry.get(kind)
    if cls is None:
        raise ValueError(f"unknown {what} {kind!r} (known: {sorted(registry)})")
    fields = {f.name for f in dataclasses.fields(cls) if f.metadata.get("persist", True)}
    unknown = sorted(set(settings) - fields)
    if unknown:
        raise ValueError(f"{what} {kind!r} has no settings {unknown}")
    try:
        return cls(**settings, **(code or {}))
    except TypeError as exc:
        raise ValueError(f"{what} {kind!r}: {exc}") from None


def empty_slots() -> np.ndarray:
    """An empty int64 array of slots (nothing to sample)."""
    return np.zeros(0, dtype=np.int64)
