"""Samples past single transitions: n-step windows, sequences, and epochs over the buffer.

The buffer methods ``sample_nstep``, ``sample_sequences`` and ``iter_batches``
(:class:`~replaybuf.buffer.composed.ComposedReplayBuffer`) are these functions:
they draw with the buffer's sampler (uniform, prioritized, filtered for
complete frame stacks), so every face gets them, and read through
:mod:`replaybuf.buffer.reading`. The window rules are in
:mod:`replaybuf.sampling.nstep` and :mod:`replaybuf.sampling.sequences`.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import numpy as np

from replaybuf.batch import Batch
from replaybuf.buffer import reading
from replaybuf.sampling import SamplerContext
from replaybuf.sampling.nstep import check_nstep, nstep_windows
from replaybuf.sampling.sequences import (
    all_positions,
    all_steps_left,
    check_sequence_args,
    draw_starts,
    sequence_layout,
)

if TYPE_CHECKING:
    from replaybuf.buffer.composed import ComposedReplayBuffer

__all__ = [
    "iter_batches",
    "nstep_batch",
    "nstep_draw",
    "nstep_gather",
    "sample_nstep",
    "sample_sequences",
    "sequence_batch",
    "sequence_draw",
    "sequence_gather",
]

NSTEP_KEYS = ("returns", "bootstrap_discount")
SEQUENCE_KEYS = ("mask", "burn_in")


def _refuse_collisions(buf: ComposedReplayBuffer, keys: tuple[str, ...], what: str) -> None:
    taken = [k for k in keys if k in buf._storage]
    if taken:
        raise ValueError(f"stored keys {taken} collide with the keys {what} adds to a batch")


def _refuse_empty(buf: ComposedReplayBuffer, what: str) -> None:
    """Our own samplers never answer a request for rows with no rows (the reference's
    ``sample`` does, and keeps doing so)."""
    if len(buf._lanes) == 0:
        raise ValueError(
            f"{what}: the buffer holds no transitions to sample from (add some first, or "
            "give the buffer rate_limiter=MinSize(n) to wait for n of them)"
        )


def _refuse_without_obs(buf: ComposedReplayBuffer, what: str) -> None:
    if not reading.has_bootstrap_obs(buf._ctx):
        raise ValueError(
            f"{what} needs the observation to bootstrap from: the buffer stores neither "
            "obs_next nor obs"
        )


def _refuse_transforms(buf: ComposedReplayBuffer, what: str) -> None:
    if buf._transforms:
        names = [type(t).__name__ for t in buf._transforms]
        raise NotImplementedError(
            f"{what} is not available with batch transforms ({names}): relabelled "
            "rewards would have to be recomputed over the whole window"
        )


# -- n-step ------------------------------------------------------------------------------------


def nstep_batch(ctx: SamplerContext, slots: np.ndarray, n_step: int, gamma: float) -> Batch:
    """The plain batch at ``slots`` with ``returns``, ``bootstrap_discount`` and the
    bootstrap ``obs_next`` of each slot's n-step window."""
    windows = nstep_windows(ctx, slots, n_step, gamma)
    batch = reading.batch_at(ctx, slots, next_slots=windows.last)
    batch.__dict__["returns"] = windows.returns
    batch.__dict__["bootstrap_discount"] = windows.discount
    return batch


def sample_nstep(
    buf: ComposedReplayBuffer, batch_size: Any, n_step: Any, gamma: Any, timeout: Any = None
) -> tuple[Batch, np.ndarray]:
    """``buf.sample_nstep``: see :meth:`ComposedReplayBuffer.sample_nstep`."""
    from replaybuf.buffer.composed import _batch_size

    size = _batch_size(batch_size)
    if size is not None and size < 0:
        raise ValueError(f"sample_nstep: batch_size must be None or an int >= 0, got {size}")
    n_step, gamma = check_nstep(n_step, gamma)
    _refuse_transforms(buf, "sample_nstep")

    def draw() -> tuple[Batch, np.ndarray]:
        indices, extras = nstep_draw(buf, size)
        return nstep_gather(buf, indices, extras, n_step, gamma)

    return buf._limited(buf._limiter, "sample", draw, (), timeout)


def nstep_draw(
    buf: ComposedReplayBuffer, size: int | None
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The slots of an n-step sample and their extras (the buffer's lock held): the draw,
    which :func:`nstep_gather` turns into the batch (``prefetch`` runs them apart)."""
    # Checked once the limiter lets the call in: adds may arrive while it waits.
    _refuse_collisions(buf, NSTEP_KEYS, "sample_nstep")
    _refuse_empty(buf, "sample_nstep")
    _refuse_without_obs(buf, "sample_nstep")
    indices, extras = buf._draw(size)
    if indices.size == 0:
        raise ValueError(
            "sample_nstep: no stored transition can be sampled (with sample_avail, "
            "none has a complete frame stack yet)"
        )
    return indices, extras


def nstep_gather(
    buf: ComposedReplayBuffer,
    indices: np.ndarray,
    extras: dict[str, np.ndarray],
    n_step: int,
    gamma: float,
) -> tuple[Batch, np.ndarray]:
    """``(batch, indices)`` of drawn n-step slots (the buffer's lock held)."""
    batch = nstep_batch(buf._ctx, indices, n_step, gamma)
    if extras:
        batch.__dict__.update(extras)
    return batch, indices


# -- sequences ---------------------------------------------------------------------------------


def sequence_batch(ctx: SamplerContext, starts: np.ndarray, length: int, burn_in: int) -> Batch:
    """Sequences of ``length`` steps from ``starts``: leaves ``(len(starts), length, ...)``,
    zero past each episode's end, with ``mask`` (real steps) and ``burn_in`` (the prefix)."""
    slots, mask = sequence_layout(ctx, starts, length)
    batch = reading.batch_at(ctx, slots)
    steps = np.flatnonzero(~mask)
    if steps.size:
        _zero(batch, mask, steps)
    marks = np.zeros((slots.shape[0], length), dtype=np.bool_)
    marks[:, :burn_in] = True
    batch.__dict__["mask"] = mask
    batch.__dict__["burn_in"] = marks
    return batch


def _zero(node: Batch, mask: np.ndarray, steps: np.ndarray) -> None:
    """Blank the padding (``steps``: flat positions where ``mask`` is False) of every leaf."""
    for value in node.__dict__.values():
        if isinstance(value, Batch):
            _zero(value, mask, steps)
        elif isinstance(value, np.ndarray) and value.shape[:2] == mask.shape:
            blank = None if value.dtype.hasobject else 0
            if value.flags.c_contiguous:  # then reshape is a view: rows of flat steps
                value.reshape(mask.size, -1)[steps] = blank
            else:
                value[~mask] = blank


def sample_sequences(
    buf: ComposedReplayBuffer,
    batch_size: Any,
    length: Any,
    burn_in: Any,
    pad: Any,
    timeout: Any = None,
) -> tuple[Batch, np.ndarray]:
    """``buf.sample_sequences``: see :meth:`ComposedReplayBuffer.sample_sequences`."""
    from replaybuf.buffer.composed import _batch_size

    size = _batch_size(batch_size)
    if size is None or size < 0:
        raise ValueError(f"batch_size must be an int >= 0 for sequences, got {batch_size!r}")
    length, burn_in, pad = check_sequence_args(length, burn_in, pad)
    _refuse_transforms(buf, "sample_sequences")

    def draw() -> tuple[Batch, np.ndarray]:
        starts, extras = sequence_draw(buf, size, length, pad)
        return sequence_gather(buf, starts, extras, length, burn_in)

    # Each sequence counts as one sample; zero sequences neither wait nor count.
    return buf._limited(buf._limiter if size else None, "sample", draw, (), timeout)


def sequence_draw(
    buf: ComposedReplayBuffer, size: int, length: int, pad: bool
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """The starts of a sequence sample and their extras (the buffer's lock held): the
    draw, which :func:`sequence_gather` turns into the batch."""
    _refuse_collisions(buf, SEQUENCE_KEYS, "sample_sequences")
    if size == 0:  # no sequence asked for, none given (an empty buffer included)
        starts = np.zeros(0, dtype=np.int64)
        return starts, buf.sampler.extras(starts)
    _refuse_empty(buf, "sample_sequences")
    # pad=False draws and rejects before it can know that no start is valid: a
    # refused call must leave the generators as they were.
    streams = buf._streams
    saved = None if pad or length == 1 else streams.state_dict()
    starts, extras = draw_starts(buf.sampler, size, length, pad)
    if starts.size == 0:
        if saved is not None:
            streams.keys[...], streams.pos[...] = saved["keys"], saved["pos"]
            streams.gauss[...] = saved["gauss"]
        why = (
            f"no stored episode has {length} steps left from any start (pad=False)"
            if not pad and length > 1
            else "with sample_avail, no transition has a complete frame stack yet"
        )
        raise ValueError(f"sample_sequences: nothing can be sampled: {why}")
    return starts, extras


def sequence_gather(
    buf: ComposedReplayBuffer,
    starts: np.ndarray,
    extras: dict[str, np.ndarray],
    length: int,
    burn_in: int,
) -> tuple[Batch, np.ndarray]:
    """``(seq, starts)`` of drawn sequence starts (the buffer's lock held)."""
    seq = sequence_batch(buf._ctx, starts, length, burn_in)
    if extras:
        seq.__dict__.update(extras)
    return seq, starts


# -- epochs ------------------------------------------------------------------------------------


def epoch_order(
    buf: ComposedReplayBuffer,
    shuffle: bool,
    length: int | None,
    pad: bool,
    stride: int,
) -> np.ndarray:
    """Slots one epoch visits: every sampleable transition (or sequence start) once."""
    ctx = buf._ctx
    order = buf.sampler.candidates()
    if length is not None and order.size:
        order = order[all_positions(ctx)[order] % stride == 0]
        if not pad:
            order = order[all_steps_left(ctx, length)[order] >= length]
    if shuffle and order.size:
        with buf._streams.borrowed(stream=0) as rs:
            order = rs.permutation(order)
    return order


def iter_batches(
    buf: ComposedReplayBuffer,
    batch_size: Any,
    shuffle: Any,
    drop_last: Any,
    n_step: Any,
    gamma: Any,
    length: Any,
    burn_in: Any,
    pad: Any,
    stride: Any,
) -> Iterator[tuple[Batch, np.ndarray]]:
    """``buf.iter_batches``: see :meth:`ComposedReplayBuffer.iter_batches`.

    Arguments are checked when this is called, before the first batch is asked for.
    """
    from replaybuf.buffer.composed import _batch_size

    size = _batch_size(batch_size)
    if size is None or size < 1:
        raise ValueError(f"batch_size must be an int >= 1, got {batch_size!r}")
    for name, flag in (("shuffle", shuffle), ("drop_last", drop_last)):
        if not isinstance(flag, bool | np.bool_):
            raise TypeError(f"{name} must be a bool, got {type(flag).__name__}")
    if n_step is not None and length is not None:
        raise ValueError("iter_batches takes n_step or length (sequences), not both")
    if n_step is not None:
        n_step, gamma = check_nstep(n_step, gamma)
        _refuse_transforms(buf, "n-step epochs")
    if length is not None:
        length, burn_in, pad = check_sequence_args(length, burn_in, pad)
        stride = length if stride is None else stride
        if isinstance(stride, bool) or not isinstance(stride, int | np.integer) or stride < 1:
            raise ValueError(f"stride must be an int >= 1, got {stride!r}")
        _refuse_transforms(buf, "sequence epochs")
    elif stride is not None:
        raise ValueError("stride applies to sequence epochs (give length too)")
    with buf._lock:
        if n_step is not None:
            _refuse_collisions(buf, NSTEP_KEYS, "n-step epochs")
            if len(buf._lanes):
                _refuse_without_obs(buf, "an n-step epoch")
        if length is not None:
            _refuse_collisions(buf, SEQUENCE_KEYS, "sequence epochs")
        order = epoch_order(buf, bool(shuffle), length, bool(pad), int(stride or 1))
        clock = int(buf._lanes.clock[0])
    return _batches(buf, order, clock, size, bool(drop_last), n_step, gamma, length, burn_in)


def _batches(
    buf: ComposedReplayBuffer,
    order: np.ndarray,
    clock: int,
    size: int,
    drop_last: bool,
    n_step: int | None,
    gamma: float,
    length: int | None,
    burn_in: int,
) -> Iterator[tuple[Batch, np.ndarray]]:
    stop = order.size - order.size % size if drop_last else order.size
    for lo in range(0, stop, size):
        with buf._lock:
            if int(buf._lanes.clock[0]) != clock:
                raise RuntimeError(
                    "the buffer was written during an epoch: its transitions are not "
                    "the ones the epoch started with (start a new epoch)"
                )
            indices = buf.sampler.stamp(order[lo : lo + size])
            ctx = buf._ctx
            if n_step is not None:
                batch = nstep_batch(ctx, indices, n_step, gamma)
            elif length is not None:
                batch = sequence_batch(ctx, indices, length, burn_in)
            else:
                batch = reading.batch_at(ctx, indices)
                for transform in buf._transforms:
                    transform.apply(batch, indices)
            extras = buf.sampler.extras(indices)
            if extras:
                batch.__dict__.update(extras)
        yield batch, indices
