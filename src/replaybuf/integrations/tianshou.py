"""replaybuf's buffers for Tianshou 2.0.1's own Collector, algorithms and trainers.

Tianshou decides what a buffer can do with ``isinstance`` against its own
classes: its ``Collector`` refuses any buffer that is not a
``tianshou.data.ReplayBufferManager`` when there are several environments
("Cannot use VectorReplayBuffer to collect from multiple envs"), and
``CachedReplayBuffer`` is recognised the same way. Its algorithms then only
read the public buffer API: ``sample``, ``buffer[indices]``, ``next``,
``unfinished_index``, the ``rew``/``done``/``terminated`` columns (as whole
arrays of ``maxsize`` rows, for the n-step return) and ``update_weight``.

So each class here is the replaybuf class *and* the Tianshou class of the
same name: the replaybuf class comes first in the method resolution order, so
every method is replaybuf's; the Tianshou base is there for ``isinstance``
only and none of its code runs (:func:`_shield` checks that every public
name resolves to replaybuf, and makes the sampler's methods, such as
``update_weight``, class attributes so Tianshou's never shadow them).

At the boundary Tianshou's ``Batch`` is translated: ``add`` takes one (its
values are stored, not copied twice), and ``sample``, ``buffer[index]`` and
``isnull`` return one, so algorithm code that builds and checks Tianshou
Batches works unchanged. A training script switches with one import::

    from replaybuf.tianshou import VectorReplayBuffer, PrioritizedVectorReplayBuffer

Needs ``pip install "replaybuf[tianshou]"``.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any

from replaybuf.batch import Batch
from replaybuf.buffer import presets

# Typed as Any: the classes below take Tianshou's as bases for isinstance only, and
# its signatures (which none of their calls reach) need not agree with replaybuf's.
ts: Any = importlib.import_module("tianshou.data")

__all__ = [
    "CachedReplayBuffer",
    "HERReplayBuffer",
    "HERReplayBufferManager",
    "HERVectorReplayBuffer",
    "PrioritizedReplayBuffer",
    "PrioritizedReplayBufferManager",
    "PrioritizedVectorReplayBuffer",
    "ReplayBuffer",
    "ReplayBufferManager",
    "VectorReplayBuffer",
    "from_tianshou_batch",
    "to_tianshou_batch",
]

_TsBatch = ts.Batch
_new_ts = object.__new__


def from_tianshou_batch(batch: Any) -> Any:
    """A Tianshou ``Batch`` as nested dicts of its values (no copies); other values as given.

    Keys holding ``None`` are left out, as the reference's buffers store nothing for them
    (the Collector passes ``dist=None`` for policies without a distribution).

    Examples
    --------
    >>> import tianshou.data
    >>> from replaybuf.tianshou import from_tianshou_batch
    >>> from_tianshou_batch(tianshou.data.Batch(obs=[1, 2], dist=None, info={"x": [0, 0]}))
    {'obs': array([1, 2]), 'info': {'x': array([0, 0])}}
    """
    if isinstance(batch, _TsBatch):
        return {
            k: from_tianshou_batch(v) if isinstance(v, _TsBatch) else v
            for k, v in batch.__dict__.items()
            if v is not None
        }
    return batch


def to_tianshou_batch(batch: Batch) -> Any:
    """A replaybuf ``Batch`` as a Tianshou ``Batch`` sharing its arrays (no copies, no checks).

    Examples
    --------
    >>> from replaybuf import Batch
    >>> from replaybuf.tianshou import to_tianshou_batch
    >>> ours = Batch(obs=[1, 2], info={"x": [0, 0]})
    >>> theirs = to_tianshou_batch(ours)
    >>> type(theirs).__module__, theirs.obs is ours.obs, type(theirs.info).__name__
    ('tianshou.data.batch', True, 'Batch')
    """
    out = _new_ts(_TsBatch)
    out.__dict__.update(
        {k: to_tianshou_batch(v) if isinstance(v, Batch) else v for k, v in batch.__dict__.items()}
    )
    return out


class _TianshouFace:
    """Tianshou ``Batch`` in and out; everything else is the replaybuf buffer's."""

    def add(self, batch: Any, buffer_ids: Any = None, *, timeout: float | None = None) -> Any:
        data = from_tianshou_batch(batch) if isinstance(batch, _TsBatch) else batch
        return super().add(data, buffer_ids, timeout=timeout)  # type: ignore[misc]

    def sample(self, batch_size: int | None, *, timeout: float | None = None) -> tuple[Any, Any]:
        batch, indices = super().sample(batch_size, timeout=timeout)  # type: ignore[misc]
        return to_tianshou_batch(batch), indices

    def __getitem__(self, index: Any) -> Any:
        out = super().__getitem__(index)  # type: ignore[misc]
        return to_tianshou_batch(out) if isinstance(out, Batch) else out

    def get(self, index: Any, key: str, default_value: Any = None, stack_num: Any = None) -> Any:
        out = super().get(index, key, default_value, stack_num)  # type: ignore[misc]
        return to_tianshou_batch(out) if isinstance(out, Batch) else out

    def isnull(self) -> Any:
        return to_tianshou_batch(super().isnull())  # type: ignore[misc]

    def set_batch(self, batch: Any) -> None:
        data = from_tianshou_batch(batch) if isinstance(batch, _TsBatch) else batch
        super().set_batch(Batch(data) if isinstance(data, Mapping) else data)  # type: ignore[misc]


# Public names of Tianshou's buffer classes that replaybuf does not provide: reaching
# Tianshou's code for them would run it on a replaybuf buffer, so they raise instead.
_UNSUPPORTED = frozenset({"init_weight", "get_weight"})


# The methods samplers and transforms add (looked up by ComposedReplayBuffer.__getattr__).
_SAMPLER_API = frozenset({"update_weight", "set_beta"})


def _shield(cls: type) -> type:
    """Make every public name of ``cls`` resolve to replaybuf, never to a Tianshou base."""
    api: set[str] = set()
    for base in cls.__mro__:
        if base.__module__.startswith("tianshou"):
            api.update(n for n in vars(base) if not n.startswith("_"))
    for name in sorted(api):
        owner = next(c for c in cls.__mro__ if name in vars(c))
        if owner.__module__.startswith("tianshou"):
            forward = name in _SAMPLER_API and name not in _UNSUPPORTED
            setattr(cls, name, _forward(name) if forward else _refuse(name))
    return cls


def _forward(name: str) -> Any:
    def method(self: Any, *args: Any, **kwargs: Any) -> Any:
        return presets.ComposedReplayBuffer.__getattr__(self, name)(*args, **kwargs)

    method.__name__ = name
    method.__doc__ = f"replaybuf's ``{name}`` (from the buffer's sampler)."
    return method


def _refuse(name: str) -> Any:
    def method(self: Any, *args: Any, **kwargs: Any) -> Any:
        raise AttributeError(
            f"{type(self).__name__}.{name} is Tianshou-internal and not part of replaybuf's "
            "buffers; see README 'Migrating from Tianshou'"
        )

    method.__name__ = name
    return method


@_shield
class ReplayBuffer(_TianshouFace, presets.ReplayBuffer, ts.ReplayBuffer):
    """:class:`replaybuf.ReplayBuffer` that Tianshou accepts as its own.

    Examples
    --------
    >>> import tianshou.data
    >>> buf = ReplayBuffer(10)
    >>> isinstance(buf, tianshou.data.ReplayBuffer)
    True
    """


@_shield
class ReplayBufferManager(_TianshouFace, presets.ReplayBufferManager, ts.ReplayBufferManager):
    """:class:`replaybuf.ReplayBufferManager` that Tianshou accepts as its own.

    Examples
    --------
    >>> ReplayBufferManager([presets.ReplayBuffer(3), presets.ReplayBuffer(3)]).buffer_num
    2
    """


@_shield
class VectorReplayBuffer(_TianshouFace, presets.VectorReplayBuffer, ts.VectorReplayBuffer):
    """:class:`replaybuf.VectorReplayBuffer` for Tianshou's Collector (one lane per environment).

    Examples
    --------
    >>> import tianshou.data
    >>> buf = VectorReplayBuffer(100, 4)
    >>> isinstance(buf, tianshou.data.ReplayBufferManager), buf.buffer_num
    (True, 4)
    """


@_shield
class PrioritizedReplayBuffer(
    _TianshouFace, presets.PrioritizedReplayBuffer, ts.PrioritizedReplayBuffer
):
    """:class:`replaybuf.PrioritizedReplayBuffer` that Tianshou accepts as its own.

    Examples
    --------
    >>> PrioritizedReplayBuffer(10, alpha=0.6, beta=0.4).options["alpha"]
    0.6
    """


@_shield
class PrioritizedReplayBufferManager(
    _TianshouFace, presets.PrioritizedReplayBufferManager, ts.PrioritizedReplayBufferManager
):
    """:class:`replaybuf.PrioritizedReplayBufferManager` that Tianshou accepts as its own.

    Examples
    --------
    >>> lanes = [presets.PrioritizedReplayBuffer(4, 0.6, 0.4) for _ in range(2)]
    >>> PrioritizedReplayBufferManager(lanes).maxsize
    8
    """


@_shield
class PrioritizedVectorReplayBuffer(
    _TianshouFace, presets.PrioritizedVectorReplayBuffer, ts.PrioritizedVectorReplayBuffer
):
    """:class:`replaybuf.PrioritizedVectorReplayBuffer` for Tianshou's Collector and algorithms.

    Sampled batches carry ``weight`` (importance weights); Tianshou's algorithms
    feed TD errors back through ``update_weight``.

    Examples
    --------
    >>> buf = PrioritizedVectorReplayBuffer(100, 4, alpha=0.6, beta=0.4)
    >>> buf.maxsize
    100
    """


@_shield
class CachedReplayBuffer(_TianshouFace, presets.CachedReplayBuffer, ts.CachedReplayBuffer):
    """:class:`replaybuf.CachedReplayBuffer` that Tianshou's Collector recognises.

    Examples
    --------
    >>> CachedReplayBuffer(presets.ReplayBuffer(10), 2, 5).cached_buffer_num
    2
    """


@_shield
class HERReplayBuffer(_TianshouFace, presets.HERReplayBuffer, ts.HERReplayBuffer):
    """:class:`replaybuf.HERReplayBuffer` that Tianshou accepts as its own.

    Examples
    --------
    >>> import numpy as np
    >>> HERReplayBuffer(10, lambda ag, g: np.zeros(len(ag)), horizon=5).maxsize
    10
    """


@_shield
class HERReplayBufferManager(
    _TianshouFace, presets.HERReplayBufferManager, ts.HERReplayBufferManager
):
    """:class:`replaybuf.HERReplayBufferManager` that Tianshou accepts as its own.

    Examples
    --------
    >>> import numpy as np
    >>> fn = lambda ag, g: np.zeros(len(ag))
    >>> HERReplayBufferManager([presets.HERReplayBuffer(4, fn, horizon=3)] * 2).buffer_num
    2
    """


@_shield
class HERVectorReplayBuffer(_TianshouFace, presets.HERVectorReplayBuffer, ts.HERVectorReplayBuffer):
    """:class:`replaybuf.HERVectorReplayBuffer` that Tianshou accepts as its own.

    Examples
    --------
    >>> import numpy as np
    >>> HERVectorReplayBuffer(20, 4, lambda ag, g: np.zeros(len(ag)), horizon=5).buffer_num
    4
    """
