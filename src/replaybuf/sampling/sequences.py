"""Sequences of consecutive steps within one episode, for recurrent models.

A sequence of ``length`` steps starts at a sampled slot and follows the
episode forward; it never crosses into another episode (nor past a lane's
newest transition). With ``pad=True`` any stored slot may start one and the
steps past its episode's end are padding (``mask`` False, values zero); with
``pad=False`` only starts with ``length`` steps left in their episode are
drawn, exactly in proportion to the sampler's weights among them (uniform, or
priority ** alpha).

Prioritized sequences take R2D2's priority (Kapturowski et al., 2019): the
start slot holds the sequence's priority, and an update from TD errors of
shape ``(batch, length)`` sets it from ``eta * max|d| + (1 - eta) * mean|d|``
over the sequence's real steps.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from replaybuf.sampling.base import Sampler, SamplerContext, empty_slots
from replaybuf.sampling.nstep import window_kernels

__all__ = [
    "all_positions",
    "all_steps_left",
    "check_sequence_args",
    "draw_starts",
    "sequence_layout",
    "sequence_priorities",
    "valid_starts",
]

# Draws of rejection (per requested start) before the exact draw over every valid start.
_MAX_DRAWS = 32


def check_sequence_args(length: Any, burn_in: Any, pad: Any) -> tuple[int, int, bool]:
    """``(length, burn_in, pad)`` validated: ``1 <= length``, ``0 <= burn_in < length``."""
    for name, value in (("length", length), ("burn_in", burn_in)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer):
            raise TypeError(f"{name} must be an int, got {type(value).__name__}")
    if length < 1:
        raise ValueError(f"length must be >= 1, got {length}")
    if not 0 <= burn_in < length:
        raise ValueError(f"burn_in must lie in [0, length={length}), got {burn_in}")
    if not isinstance(pad, bool | np.bool_):
        raise TypeError(f"pad must be a bool, got {type(pad).__name__}")
    return int(length), int(burn_in), bool(pad)


def sequence_layout(
    ctx: SamplerContext, starts: np.ndarray, length: int
) -> tuple[np.ndarray, np.ndarray]:
    """``(slots, mask)`` of shape ``(len(starts), length)``: each sequence's steps."""
    flat = np.ascontiguousarray(starts, dtype=np.int64).reshape(-1)
    slots = np.empty((flat.shape[0], length), dtype=np.int64)
    mask = np.empty((flat.shape[0], length), dtype=np.bool_)
    if flat.shape[0]:
        window_kernels().sequence_slots(flat, length, *ctx.nav(), slots, mask)
    return slots, mask


def valid_starts(ctx: SamplerContext, slots: np.ndarray, length: int) -> np.ndarray:
    """Which of ``slots`` have ``length`` steps left in their episode (a bool array)."""
    flat = np.ascontiguousarray(slots, dtype=np.int64).reshape(-1)
    if length == 1 or flat.shape[0] == 0:
        return np.ones(flat.shape[0], dtype=np.bool_)
    left = window_kernels().steps_left(flat, length, *ctx.nav())
    return np.asarray(left >= length)


def _per_slot(ctx: SamplerContext, walk: Any, *args: Any) -> np.ndarray:
    """``walk(order, done, newest, *args)`` over every lane's stored slots (oldest first),
    scattered back to one value per slot (0 for slots that hold nothing)."""
    lanes = ctx.lanes
    order = lanes.stored_in_order()
    out = np.zeros(ctx.maxsize, dtype=np.int64)
    if order.size:
        newest = np.zeros(ctx.maxsize, dtype=np.bool_)
        newest[lanes.newest()[lanes.lengths > 0]] = True
        out[order] = walk(order, ctx.nav()[2], newest, *args)
    return out


def all_steps_left(ctx: SamplerContext, cap: int) -> np.ndarray:
    """Per slot, the stored steps of its episode from it on, counted up to ``cap``
    (0 for slots that hold nothing): one backward pass over every lane."""
    return _per_slot(ctx, window_kernels().steps_left_in_order, cap)


def all_positions(ctx: SamplerContext) -> np.ndarray:
    """Per slot, its position in its episode (a lane's oldest stored slot counts as 0)."""
    return _per_slot(ctx, window_kernels().episode_positions)


def draw_starts(
    sampler: Sampler, batch_size: int, length: int, pad: bool
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """``batch_size`` sequence starts and their per-row extras (importance weights...).

    With ``pad=False`` starts are drawn from the sampler and the ones without
    ``length`` steps left are drawn again (rejection: the accepted draws
    follow the sampler's distribution restricted to valid starts); after a
    few rounds, the rest is drawn exactly over every valid start. No starts
    when nothing (or, with ``pad=False``, no valid start) can be drawn.
    """
    if pad or length == 1:
        return sampler.draw(batch_size)
    ctx = sampler.ctx
    accepted: list[np.ndarray] = []
    missing, drawn, kept = batch_size, 0, 0
    while missing and drawn < _MAX_DRAWS * batch_size:
        # Draw enough for the acceptance rate seen so far (plus a margin), so that a
        # few rounds suffice; the surplus is dropped in draw order, which keeps the
        # accepted draws independent and distributed as the sampler's restriction.
        rate = (kept + 1) / (drawn + 2)
        count = min(int(missing / rate * 1.25) + 8, _MAX_DRAWS * batch_size - drawn)
        slots = np.asarray(sampler.draw_slots(count), dtype=np.int64)
        if slots.size == 0:
            return empty_slots(), sampler.extras(empty_slots())
        ok = valid_starts(ctx, slots, length)
        drawn += slots.size
        kept += int(ok.sum())
        good = slots[ok][:missing]
        accepted.append(good)
        missing -= good.size
    if missing:
        rest = _exact_draw(sampler, missing, length)
        if rest.size == 0:
            return empty_slots(), sampler.extras(empty_slots())
        accepted.append(rest)
    starts = sampler.stamp(np.concatenate(accepted))
    return starts, sampler.extras(starts)


def _exact_draw(sampler: Sampler, count: int, length: int) -> np.ndarray:
    """``count`` draws over every valid start, by the sampler's weights (none if none)."""
    ctx = sampler.ctx
    pool = sampler.candidates()
    pool = pool[all_steps_left(ctx, length)[pool] >= length]
    if pool.size == 0:
        return empty_slots()
    weights = sampler.weights_of(pool)
    u = ctx.streams.uniform(count, stream=0)
    if weights is None:
        pick = np.minimum((u * pool.size).astype(np.int64), pool.size - 1)
    else:
        cdf = np.cumsum(weights)
        if not cdf[-1] > 0:
            return empty_slots()
        pick = np.minimum(np.searchsorted(cdf, u * cdf[-1], side="right"), pool.size - 1)
    return np.asarray(pool[pick], dtype=np.int64)


def sequence_priorities(
    ctx: SamplerContext, starts: np.ndarray, td: np.ndarray, eta: float
) -> np.ndarray:
    """R2D2's ``eta * max|td| + (1 - eta) * mean|td|`` per row, over each sequence's real steps.

    ``td`` has shape ``(len(starts), length)``; steps that were padding (past
    the episode's end, as the buffer stands now) are left out.
    """
    if not (isinstance(eta, int | float | np.number) and math.isfinite(eta) and 0 <= eta <= 1):
        raise ValueError(f"eta must be a number in [0, 1], got {eta!r}")
    count, length = td.shape
    if count == 0:
        return np.zeros(0)
    _, mask = sequence_layout(ctx, starts, length)
    size = np.abs(td)
    real = np.where(mask, size, 0.0)
    steps = np.maximum(mask.sum(axis=1), 1)
    peak = real.max(axis=1)  # sizes are >= 0; a NaN propagates and the update refuses it
    return np.asarray(eta * peak + (1 - eta) * real.sum(axis=1) / steps)
