"""The prefetch plans of a buffer and of a ``MixedReplay``: each sample split in draw and gather.

A plan runs the very code of ``sample``, ``sample_nstep`` and
``sample_sequences`` (:mod:`replaybuf.buffer.windowed`), cut where the index
draw ends: :meth:`BufferPlan.draw` (the consumer's thread, the rate limiter's
admission included) and :meth:`BufferPlan.gather` (the worker) together do
what one locked call of the method does. A gather that finds the buffer
written since its draw (its write clock, its columns or ``stack_num``
moved) draws again and gathers in the same hold of the lock, without the
rate limiter (the batch was admitted and counted when first drawn).

A buffer with batch transforms (hindsight relabelling draws from the
buffer's generator while it relabels) is sampled whole in the worker, in
order: the draws then follow the plain sequence too, but a priority update
reaches them as the worker's timing has it (within ``depth`` batches).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from replaybuf.batch import Batch
from replaybuf.buffer import windowed
from replaybuf.buffer.prefetch import Prefetcher, check_depth
from replaybuf.core import readahead
from replaybuf.core.filebacking import FileBacking
from replaybuf.limiter import timeout_seconds
from replaybuf.sampling.nstep import check_nstep
from replaybuf.sampling.sequences import check_sequence_args

if TYPE_CHECKING:
    from replaybuf.buffer.composed import ComposedReplayBuffer
    from replaybuf.buffer.mixed import MixedReplay

__all__ = ["METHODS", "BufferPlan", "MixedPlan", "check_request", "prefetcher"]

METHODS = ("sample", "sample_nstep", "sample_sequences")
# Keyword arguments of each method that prefetch passes on (timeout: of every draw).
_KWARGS = {
    "sample": (),
    "sample_nstep": ("n_step", "gamma"),
    "sample_sequences": ("length", "burn_in", "pad"),
}
_REQUIRED = {"sample_nstep": ("n_step", "gamma"), "sample_sequences": ("length",)}


def check_request(
    batch_size: Any, method: Any, kwargs: Mapping[str, Any]
) -> tuple[int, str, dict[str, Any], float | None]:
    """``(batch_size, method, method arguments, timeout)`` of a ``prefetch`` call, checked."""
    if isinstance(batch_size, bool) or not isinstance(batch_size, int | np.integer):
        raise TypeError(f"batch_size must be an int, got {type(batch_size).__name__}")
    if batch_size < 1:
        raise ValueError(
            f"prefetch draws batches of batch_size >= 1, got {batch_size} (for every "
            "transition once, use iter_batches)"
        )
    if method not in METHODS:
        raise ValueError(f"method must be one of {list(METHODS)}, got {method!r}")
    allowed = (*_KWARGS[method], "timeout")
    unknown = sorted(set(kwargs) - set(allowed))
    if unknown:
        raise TypeError(f"prefetch of {method} takes no arguments {unknown} (it takes {allowed})")
    missing = [k for k in _REQUIRED.get(method, ()) if k not in kwargs]
    if missing:
        raise TypeError(f"prefetch of {method} needs the arguments {missing}")
    timeout = timeout_seconds(kwargs.get("timeout"))
    args: dict[str, Any] = {}
    if method == "sample_nstep":
        args["n_step"], args["gamma"] = check_nstep(kwargs["n_step"], kwargs["gamma"])
    elif method == "sample_sequences":
        length, burn_in, pad = check_sequence_args(
            kwargs["length"], kwargs.get("burn_in", 0), kwargs.get("pad", True)
        )
        args.update(length=length, burn_in=burn_in, pad=pad)
    return int(batch_size), method, args, timeout


def prefetcher(
    buf: ComposedReplayBuffer, batch_size: Any, depth: Any, method: Any, kwargs: Mapping[str, Any]
) -> Prefetcher:
    """``buf.prefetch(...)``: everything checked before a thread starts."""
    size, method, args, timeout = check_request(batch_size, method, kwargs)
    depth = check_depth(depth)
    return Prefetcher(BufferPlan(buf, size, method, args, timeout), depth)


class _Drawn:
    """A batch's draw: its slots, the sampler's extras, and what the buffer looked like."""

    __slots__ = ("extras", "indices", "seen")

    def __init__(self, indices: np.ndarray, extras: dict[str, np.ndarray], seen: Any) -> None:
        self.indices, self.extras, self.seen = indices, extras, seen


_WHOLE = object()  # the token of a batch sampled whole in the worker


class BufferPlan:
    """Draw and gather of one buffer's method (see the module docstring)."""

    def __init__(
        self,
        buf: ComposedReplayBuffer,
        size: int,
        method: str,
        args: dict[str, Any],
        timeout: float | None,
    ) -> None:
        if method != "sample":
            windowed._refuse_transforms(buf, method)
        self.buf = buf
        self.size = size
        self.timeout = timeout
        self.whole = method == "sample" and bool(buf._transforms)
        self._rows = np.empty(size, dtype=np.int8)  # what the limiter counts of a whole sample
        self._draw_slots, self._gather_slots, ahead = _halves(buf, size, method, args)
        backing = buf.__dict__.get("_backing")
        # Files in /dev/shm are memory: only a memory-mapped buffer's rows are worth a hint.
        self._hinted = isinstance(backing, FileBacking) and backing.kind == "memmap"
        self._ahead = ahead

    def _seen(self) -> tuple[int, int, int]:
        """What a gather reads besides the drawn slots' rows: if it moved, they changed."""
        buf = self.buf
        return int(buf._lanes.clock[0]), buf._storage.version, buf._ctx.stack_num

    def _draw(self) -> tuple[Any, np.ndarray]:
        """Under the lock: the token, and the rows a rate limiter counts."""
        if self.whole:
            return _WHOLE, self._rows
        indices, extras = self._draw_slots()
        return _Drawn(indices, extras, self._seen()), indices

    def draw(self, wait: bool) -> Any:
        buf = self.buf
        limiter = buf._limiter
        if limiter is None:
            with buf._lock:
                return self._draw()[0]
        if wait:
            return limiter.admit_sample(self._draw, (), self.timeout)[0]
        with buf._lock:  # held: nothing can sample between the check and the draw
            if not limiter.can_sample():
                return None
            return limiter.admit_sample(self._draw, (), None)[0]

    def hint(self, token: Any) -> None:
        if not self._hinted or type(token) is not _Drawn:
            return
        buf = self.buf
        lo, hi = readahead.row_runs(token.indices, buf._ctx.stack_num - 1, self._ahead, buf.maxsize)
        readahead.will_need((col for _, col in buf._storage.leaves()), lo, hi)

    def gather(self, token: Any) -> tuple[Batch, np.ndarray]:
        buf = self.buf
        with buf._lock:
            return self._gather(token)

    def gather_stamped(self, token: Any) -> tuple[Batch, np.ndarray, np.ndarray | None]:
        """As :meth:`gather`, with the sampled slots' generations (None without priorities),
        read in the same hold of the lock (for a mixed batch's global indices)."""
        buf = self.buf
        with buf._lock:
            batch, indices = self._gather(token)
            updates = hasattr(buf, "update_weight")
            return batch, indices, buf._lanes.generation[indices] if updates else None

    def _gather(self, token: Any) -> tuple[Batch, np.ndarray]:
        if token is _WHOLE:
            return self.buf._sample(self.size)
        if token.seen != self._seen():
            # Written since the draw: its slots may name other transitions now (or
            # none that can be sampled). Draw again, in this hold of the lock.
            return self._gather_slots(*self._draw_slots())
        return self._gather_slots(token.indices, token.extras)


_Draw = Callable[[], tuple[np.ndarray, dict[str, np.ndarray]]]
_Gather = Callable[[np.ndarray, dict[str, np.ndarray]], tuple[Batch, np.ndarray]]


def _halves(
    buf: ComposedReplayBuffer, size: int, method: str, args: dict[str, Any]
) -> tuple[_Draw, _Gather, int]:
    """The draw and the gather of ``method``, and how many rows past a slot its gather reads."""
    if method == "sample_nstep":
        n_step, gamma = args["n_step"], args["gamma"]
        return (
            lambda: windowed.nstep_draw(buf, size),
            lambda i, e: windowed.nstep_gather(buf, i, e, n_step, gamma),
            n_step,
        )
    if method == "sample_sequences":
        length, burn_in, pad = args["length"], args["burn_in"], args["pad"]
        return (
            lambda: windowed.sequence_draw(buf, size, length, pad),
            lambda i, e: windowed.sequence_gather(buf, i, e, length, burn_in),
            length,
        )
    return (lambda: buf._draw(size)), buf._gather, 1


class MixedPlan:
    """Draw and gather of a :class:`~replaybuf.MixedReplay`: one :class:`BufferPlan` per
    source with a share of the batch; its draws are made source by source, in order."""

    def __init__(
        self, mix: MixedReplay, size: int, method: str, args: dict[str, Any], timeout: float | None
    ) -> None:
        counts = mix.counts(size)
        self.mix = mix
        self.size = size
        self.parts = [
            (k, BufferPlan(buf, int(count), method, args, timeout))
            for k, (buf, count) in enumerate(zip(mix._buffers, counts, strict=True))
            if count
        ]
        self._partial: list[Any] = []  # draws of the batch under way, source by source

    def draw(self, wait: bool) -> Any:
        mix = self.mix
        for k, plan in self.parts:
            if len(plan.buf) == 0:
                raise ValueError(
                    f"source '{mix._names[k]}' holds no transitions to sample {plan.size} from"
                )
        drawn = self._partial
        for k, plan in self.parts[len(drawn) :]:
            try:
                token = plan.draw(wait)
            except ValueError as err:  # e.g. no sequence start of that length
                raise ValueError(f"source '{mix._names[k]}': {err}") from err
            if token is None:  # this source's limiter would wait: the rest comes later
                return None
            drawn.append(token)
        self._partial = []
        return drawn

    def hint(self, token: Any) -> None:
        for (_, plan), part in zip(self.parts, token, strict=True):
            plan.hint(part)

    def gather(self, token: Any) -> tuple[Batch, np.ndarray]:
        pieces = []
        for (k, plan), part in zip(self.parts, token, strict=True):
            batch, idx, generations = plan.gather_stamped(part)
            pieces.append((k, batch, idx, generations))
        return self.mix._assemble(self.size, pieces)
