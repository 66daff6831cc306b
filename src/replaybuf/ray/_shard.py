"""One shard: a replaybuf vector buffer behind a Ray actor.

:class:`ShardServer` is a plain class; :mod:`replaybuf.ray._buffer` makes it
a Ray actor with the user's options. A shard owns a contiguous range of the
distributed buffer's lanes (``spec["lanes"]`` of them, each of
``spec["lane_size"]`` slots), stored as one :class:`~replaybuf.VectorReplayBuffer`
or :class:`~replaybuf.PrioritizedVectorReplayBuffer`, so every face that
buffer has (frame stacks, n-step windows, sequences) works in a shard.

When Ray restarts a shard that died (``max_restarts > 0``), its constructor
runs again: it then loads its file from the checkpoint in ``checkpoint_dir``
(the newest manifest there), or starts empty, and says which in its
:meth:`ShardServer.report`, so that the learner can tell what was lost.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Sequence
from typing import Any

import numpy as np

from replaybuf.buffer.composed import ComposedReplayBuffer
from replaybuf.buffer.config import BufferConfig
from replaybuf.buffer.presets import PrioritizedVectorReplayBuffer, VectorReplayBuffer
from replaybuf.ray import _manifest
from replaybuf.sampling import Prioritized, Uniform

__all__ = ["METHODS", "ShardServer", "buffer_config", "make_buffer"]

# The sampling methods a shard serves (each a method of the shard's buffer).
METHODS = ("sample", "sample_nstep", "sample_sequences")


def buffer_config(spec: dict[str, Any]) -> BufferConfig:
    """The configuration of the buffer ``spec`` describes (checked; nothing allocated)."""
    sampler = (
        Prioritized(spec["alpha"], spec["beta"], spec["weight_norm"])
        if spec["prioritized"]
        else Uniform()
    )
    return BufferConfig(
        capacities=(spec["lane_size"],) * spec["lanes"],
        sampler=sampler,
        rows_per_lane=True,
        random_seed=spec["random_seed"],
        **spec["settings"],
    )


def make_buffer(spec: dict[str, Any]) -> ComposedReplayBuffer:
    """An empty buffer as ``spec`` describes it: the face a one-machine user would build."""
    size = spec["lane_size"] * spec["lanes"]
    settings = dict(spec["settings"], random_seed=spec["random_seed"])
    if spec["prioritized"]:
        return PrioritizedVectorReplayBuffer(
            size,
            spec["lanes"],
            alpha=spec["alpha"],
            beta=spec["beta"],
            weight_norm=spec["weight_norm"],
            **settings,
        )
    return VectorReplayBuffer(size, spec["lanes"], **settings)


def _reconstructed() -> bool:
    """Whether Ray is running this actor's constructor again after the actor died."""
    import warnings

    import ray

    if not ray.is_initialized():  # not inside an actor (and asking would start Ray)
        return False
    try:
        with warnings.catch_warnings():  # Ray's property calls a deprecated one of its own
            warnings.simplefilter("ignore", DeprecationWarning)
            return bool(ray.get_runtime_context().was_current_actor_reconstructed)
    except Exception:  # not inside an actor (the class used directly, in tests)
        return False


class ShardServer:
    """The buffer of shard ``index``, served to a :class:`~replaybuf.ray.DistributedReplayBuffer`.

    Parameters
    ----------
    index:
        The shard's position (0-based).
    spec:
        What the shard's buffer is (as ``DistributedReplayBuffer`` builds it).
    checkpoint_dir:
        Where the distributed buffer's checkpoints are; a restarted shard
        loads its file from the manifest there.
    restore:
        Load from ``checkpoint_dir`` now (``DistributedReplayBuffer.restore``).

    A Ray actor runs one method at a time (the default ``max_concurrency=1``),
    so a sample's slots, generations and priorities are of one moment.

    Examples
    --------
    >>> from replaybuf import Batch
    >>> spec = {"lanes": 2, "lane_size": 4, "prioritized": False, "alpha": None,
    ...         "beta": None, "weight_norm": True, "settings": {}, "random_seed": 0}
    >>> shard = ShardServer(0, spec)
    >>> rows = Batch(obs=[1, 2], act=[0, 0], rew=[1.0, 1.0], terminated=[False, False],
    ...              truncated=[False, False])
    >>> shard.add_many([(rows, np.array([0, 1]))])
    2
    >>> shard.status()["transitions"]
    2
    """

    def __init__(
        self,
        index: int,
        spec: dict[str, Any],
        checkpoint_dir: str | None = None,
        restore: bool = False,
    ) -> None:
        self.index = index
        self.spec = spec
        self.config = buffer_config(spec)
        self.token = secrets.token_hex(8)  # tells the learner this is a new incarnation
        restarted = _reconstructed()
        self.inserted = 0
        self._report: dict[str, Any] = {
            "shard": index,
            "restarted": restarted,
            "checkpoint": None,
            "inserted_at_checkpoint": 0,
            "problem": None,
        }
        self.buffer = make_buffer(spec)
        if checkpoint_dir is not None and (restore or restarted):
            self._load(checkpoint_dir, strict=restore)

    def _load(self, folder: str, strict: bool) -> None:
        """Load this shard's file of the checkpoint in ``folder``.

        ``strict`` (an explicit restore) raises on any problem; a restart
        starts empty instead and reports the problem.
        """
        try:
            manifest = _manifest.read(folder)
            if len(manifest["shards"]) <= self.index:
                raise ValueError(f"the checkpoint in {folder!r} has no shard {self.index}")
            entry = manifest["shards"][self.index]
            path = os.path.join(folder, entry["file"])
            cls = type(self.buffer)
            loaded = cls.load_hdf5(path)
            if loaded.config.replace(random_seed=self.config.random_seed) != self.config:
                raise ValueError(
                    f"{path} holds a buffer configured differently from shard {self.index}"
                )
        except Exception as exc:
            if strict:
                raise
            self._report["problem"] = f"{type(exc).__name__}: {exc}"
            return
        self.buffer = loaded
        self.inserted = entry["inserted"]
        self._report.update(checkpoint=manifest["checkpoint"], inserted_at_checkpoint=self.inserted)

    # -- what the learner asks -----------------------------------------------------------------

    def report(self) -> dict[str, Any]:
        """How this incarnation started: fresh, restarted from a checkpoint, or restarted empty."""
        return dict(self._report, token=self.token, transitions=len(self.buffer))

    def status(self, updates: Sequence[tuple[Any, ...]] = ()) -> dict[str, Any]:
        """What global sampling needs: the shard's mass (size or total priority) and minimum.

        ``updates`` (as for :meth:`update_many`) are applied first, so the
        mass includes them: the learner sends its priority updates with the
        status call of its next sample instead of in calls of their own.
        """
        self.update_many(updates)
        buf = self.buffer
        if self.spec["prioritized"]:
            mass = float(buf.weight.reduce())
            lowest = 0.0 if self.spec["weight_norm"] or not mass else float(buf.weight.min())
        else:
            stacks = self.config.sample_avail and self.config.stack_num > 1
            mass = float(len(buf.sampler.candidates()) if stacks else len(buf))
            lowest = 0.0
        return {
            "token": self.token,
            "transitions": len(buf),
            "mass": mass,
            "min": lowest,
            "inserted": self.inserted,
        }

    def lane_lengths(self) -> np.ndarray:
        """Transitions each of the shard's lanes holds."""
        return np.array([len(lane) for lane in self.buffer.buffers], dtype=np.int64)

    def stats(self) -> dict[str, Any]:
        """Counters: transitions stored and inserted, stale priority updates skipped."""
        buf = self.buffer
        return {
            "transitions": len(buf),
            "inserted": self.inserted,
            "stale_updates": int(getattr(buf, "stale_updates", 0)),
        }

    # -- writes --------------------------------------------------------------------------------

    def add_many(self, chunks: Sequence[tuple[Any, np.ndarray]]) -> int:
        """Apply adds ``(batch, lane ids)`` in order; return the rows stored.

        Each add is checked whole before it writes (a refused add stores
        nothing); the adds after a refused one are not applied, and the error
        says how many before it were.
        """
        rows = 0
        for n, (batch, ids) in enumerate(chunks):
            try:
                self.buffer.add(batch, ids)
            except Exception as exc:
                message = (
                    f"shard {self.index} refused add {n + 1} of {len(chunks)} in one call "
                    f"({n} before it were stored): {exc}"
                )
                try:
                    error = type(exc)(message)
                except Exception:  # an exception class that takes other arguments
                    error = RuntimeError(message)
                raise error from None
            self.inserted += len(ids)
            rows += len(ids)
        return rows

    def update_many(self, updates: Sequence[tuple[Any, ...]]) -> None:
        """Priority updates ``(index, td, generation, eta)`` in order; stale slots are skipped.

        ``generation`` is what the slots had when sampled (None: apply as given).
        """
        for index, td, generation, eta in updates:
            self.buffer.update_weight(index, td, generation=generation, eta=eta)

    # -- reads ---------------------------------------------------------------------------------

    def sample(
        self, method: str, count: int | None, kwargs: dict[str, Any]
    ) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray | None]:
        """``(batch, slots, generations, priorities)`` of ``count`` rows drawn by ``method``.

        ``count`` 0 or None gives every sampleable transition (as ``sample``).
        Priorities are the tree's (``priority ** alpha``), from which the
        learner computes importance weights over all shards.
        """
        if method not in METHODS:
            raise ValueError(f"unknown sampling method {method!r}")
        buf = self.buffer
        batch, idx = getattr(buf, method)(count, **kwargs)
        slots = np.asarray(idx, dtype=np.int64)
        generations = buf.generations(slots)
        priorities = buf.weight[slots] if self.spec["prioritized"] else None
        return batch, slots, generations, priorities

    def sample_status(
        self,
        method: str,
        counts: Sequence[int],
        kwargs: dict[str, Any],
        updates: Sequence[tuple[Any, ...]] = (),
    ) -> tuple[list[tuple[Any, np.ndarray, np.ndarray, np.ndarray | None] | None], dict[str, Any]]:
        """Prefetched batches' call: ``updates`` applied, then each batch's count of rows
        drawn (in order; a count of 0 draws nothing, where ``sample``'s 0 would mean
        every row), then the status.

        One round trip per shard for one or several batches: the learner's priority
        updates go with it (applied before the draws, as a status call applies them)
        and the shard's status after the draws comes back with the rows, for the
        learner's next draws.
        """
        self.update_many(updates)
        parts = [self.sample(method, int(c), kwargs) if c else None for c in counts]
        return parts, self.status()

    def get(self, slots: np.ndarray) -> Any:
        """The transitions at ``slots`` (``buffer[slots]``)."""
        return self.buffer[np.asarray(slots, dtype=np.int64)]

    # -- checkpoints ---------------------------------------------------------------------------

    def save(self, path: str) -> dict[str, int]:
        """Write the buffer to ``path`` (atomically); what the manifest records of it."""
        self.buffer.save_hdf5(path)
        return {
            "bytes": os.path.getsize(path),
            "transitions": len(self.buffer),
            "inserted": self.inserted,
        }
