"""Reading transitions out of a buffer: gathers, frame stacks, rebuilt obs_next.

The functions read through a :class:`~replaybuf.sampling.SamplerContext`, the
same view of a buffer's parts that samplers get.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from replaybuf.batch import Batch
from replaybuf.core import outpool as _outpool
from replaybuf.core.lazy import gather_kernels, kernels
from replaybuf.core.storage import gather_rows
from replaybuf.sampling import SamplerContext

# The keys of a transition, in the order a sampled batch shows them.
RESERVED_KEYS = (
    "obs",
    "act",
    "rew",
    "terminated",
    "truncated",
    "done",
    "obs_next",
    "info",
    "policy",
)
# Keys a batch always has (empty when nothing was stored under them).
NESTED_DEFAULTS = ("info", "policy")


# What batch_at does for each key of the read plan.
_TAKE, _GATHER, _DONE, _EMPTY, _OBS, _OBS_NEXT, _PER_FRAME = range(7)
# Stacked with obs when stack_num > 1, as the reference's reads stack them (its get());
# the other keys are the sampled transition's own.
_STACKED_WITH_OBS = ("info", "policy")


def read_plan(ctx: SamplerContext) -> list[tuple[str, int, int]]:
    """``(key, action, row limit)`` per key of a batch, in batch order: decided once per
    set of columns (the storage's ``version``), not on every read. The row limit is the
    largest gather that a plain ``take`` serves (larger ones use the output pool)."""
    storage = ctx.storage
    cached = ctx.read_plan
    if cached is not None and cached[0] == storage.version:
        return cached[1]
    tree = storage.tree
    plan: list[tuple[str, int, int]] = []
    for key in RESERVED_KEYS:
        node = tree.get(key)
        if key == "obs_next":
            plan.append((key, _OBS_NEXT, 0))
        elif key == "obs" and node is not None:
            plan.append((key, _OBS, 0))
        elif node is None:
            if key in NESTED_DEFAULTS:
                plan.append((key, _EMPTY, 0))
        elif key in _STACKED_WITH_OBS:
            plan.append((key, _PER_FRAME, 0))
        elif key == "done" and "terminated" in tree and "truncated" in tree:
            # done == terminated | truncated for every stored slot: one random gather
            # fewer (the add path and file loading keep this invariant).
            plan.append((key, _DONE, 0))
        else:
            plan.append((key, *_gather_kind(node)))
    plan.extend((key, *_gather_kind(tree[key])) for key in tree if key not in RESERVED_KEYS)
    ctx.read_plan = (storage.version, plan)
    return plan


def _gather_kind(node: Any) -> tuple[int, int]:
    if type(node) is np.ndarray and not node.dtype.hasobject and node.strides[0] > 0:
        return _TAKE, -(-_outpool.MIN_BYTES // node.strides[0]) - 1
    return _GATHER, 0


def batch_at(ctx: SamplerContext, slots: Any, next_slots: np.ndarray | None = None) -> Batch:
    """The Batch of transitions at already-validated ``slots`` (an int or an int array).

    With ``next_slots`` (an array shaped like ``slots``), ``obs_next`` is read
    at those slots instead: the observation an n-step window bootstraps from.
    """
    if isinstance(slots, int):
        # One transition reads as 0-d arrays (copies), as the spec prints it.
        return _first_row(batch_at(ctx, np.array([slots])))
    tree = ctx.storage.tree
    stacked = ctx.stack_num > 1
    fused = stacked_frames(ctx, slots, next_slots is None) if stacked else None
    matrix = (
        stack_slots(ctx, slots, ctx.stack_num)
        if stacked and "obs" in tree and (fused is None or "obs_next" in tree)
        else None
    )
    rows = slots.size if type(slots) is np.ndarray else -1
    out: dict[str, Any] = {}
    for key, action, limit in read_plan(ctx):
        if action == _TAKE:
            node = tree[key]
            if rows <= limit:
                out[key] = node.take(slots, axis=0)  # type: ignore[union-attr]  # a column
            else:
                out[key] = gather_rows(node, slots)
        elif action == _DONE:
            out[key] = out["terminated"] | out["truncated"]
        elif action == _EMPTY:
            out[key] = Batch._from_dict({})
        elif action == _OBS:
            if fused is not None:
                out[key] = fused[0]
            else:
                out[key] = gather_rows(tree[key], slots if matrix is None else matrix)
        elif action == _OBS_NEXT:
            out[key] = _obs_next(ctx, slots, next_slots, fused, matrix, out)
        elif action == _PER_FRAME:
            if stacked and matrix is None:
                matrix = stack_slots(ctx, slots, ctx.stack_num)
            out[key] = gather_rows(tree[key], slots if matrix is None else matrix)
        else:
            out[key] = gather_rows(tree[key], slots)
    return Batch._from_dict(out)


def _obs_next(
    ctx: SamplerContext,
    slots: Any,
    next_slots: np.ndarray | None,
    fused: tuple[np.ndarray, np.ndarray | None] | None,
    matrix: np.ndarray | None,
    out: dict[str, Any],
) -> Any:
    tree = ctx.storage.tree
    if next_slots is not None:
        return obs_next_at(ctx, next_slots)
    if fused is not None and fused[1] is not None:
        return fused[1]
    if not ctx.save_obs_next:
        if "obs" not in tree:
            return Batch._from_dict({})
        if matrix is not None and np.ndim(slots) == 1 and type(out.get("obs")) is np.ndarray:
            return shifted_obs_next(ctx, slots, out["obs"])
        return rebuilt_obs_next(ctx, slots)
    node = tree.get("obs_next")
    if node is None:
        return Batch._from_dict({})
    return gather_rows(node, slots if matrix is None else matrix)


def stacked_frames(
    ctx: SamplerContext, slots: np.ndarray, with_next: bool
) -> tuple[np.ndarray, np.ndarray | None] | None:
    """Stacked obs of ``slots`` (and rebuilt obs_next if ``with_next`` and not stored), in
    one compiled pass that reads each stack once; None where that does not apply
    (obs is nested or holds objects): then the general gathers do it."""
    column = ctx.storage.tree.get("obs")
    if type(column) is not np.ndarray or column.dtype.hasobject or column.ndim < 2:
        return None
    if not column.flags.c_contiguous or type(slots) is not np.ndarray:
        return None
    n = ctx.stack_num
    flat = np.ascontiguousarray(slots, dtype=np.int64).reshape(-1)
    shape = (*slots.shape, n, *column.shape[1:])
    row_bytes = column.strides[0]
    frames = column.reshape(column.shape[0], -1).view(np.uint8)
    with_next = with_next and not ctx.save_obs_next
    obs = _outpool.empty(shape, column.dtype)
    obs_next = _outpool.empty(shape, column.dtype) if with_next else obs
    kernels_ = gather_kernels()
    kernels_.gather_stacks(
        frames,
        flat,
        n,
        *ctx.nav(),
        obs.reshape(flat.shape[0], n, row_bytes // obs.itemsize).view(np.uint8),
        obs_next.reshape(flat.shape[0], n, row_bytes // obs.itemsize).view(np.uint8),
        with_next,
    )
    return obs, (obs_next if with_next else None)


def obs_next_at(ctx: SamplerContext, slots: np.ndarray) -> Any:
    """``obs_next`` of the transitions at ``slots``: the observation to bootstrap from.

    Stored ``obs_next`` is read (stacked); where none is stored (``ignore_obs_next``,
    or it was never given) it is rebuilt from the next transition's ``obs``, as
    :func:`rebuilt_obs_next` does. Check :func:`has_bootstrap_obs` first: without
    either key there is nothing to read.
    """
    tree = ctx.storage.tree
    if not (ctx.save_obs_next and "obs_next" in tree):
        return rebuilt_obs_next(ctx, slots)
    if ctx.stack_num > 1:
        return ctx.storage.gather("obs_next", stack_slots(ctx, slots, ctx.stack_num))
    return ctx.storage.gather("obs_next", slots)


def has_bootstrap_obs(ctx: SamplerContext) -> bool:
    """Whether :func:`obs_next_at` has something to read: ``obs_next`` stored, or ``obs``."""
    tree = ctx.storage.tree
    return "obs" in tree or (ctx.save_obs_next and "obs_next" in tree)


def stack_slots(ctx: SamplerContext, slots: Any, stack_num: int) -> np.ndarray:
    """Slots of the frames stacked at ``slots``: shape ``slots.shape + (stack_num,)``."""
    n = stack_num
    arr = np.asarray(slots, dtype=np.int64)
    flat = kernels().stack_index(arr.reshape(-1), n, *ctx.nav())
    return flat.reshape((*arr.shape, n))


def shifted_obs_next(ctx: SamplerContext, slots: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """Stacked obs_next from the stacked obs: the next stack is this one shifted by a frame.

    (When ``next(i) != i``, ``prev(next(i)) == i``.) So only one new frame per
    row is read from the buffer; rows at an episode end repeat their obs.
    """
    flat = np.asarray(slots, dtype=np.int64).reshape(-1)
    nxt = kernels().next_index(flat, *ctx.nav())
    column: Any = ctx.storage.tree["obs"]  # an array, or a compressed column (it decodes)
    out = _outpool.empty(obs.shape, obs.dtype)
    out[:, :-1] = obs[:, 1:]
    column.take(nxt, axis=0, out=out[:, -1], mode="clip")
    same = nxt == flat
    if same.any():
        out[same] = obs[same]
    return out


def rebuilt_obs_next(ctx: SamplerContext, slots: Any) -> Any:
    """obs_next of ``slots`` read from the next transitions' obs (``ignore_obs_next``)."""
    arr = np.asarray(slots, dtype=np.int64)
    n = ctx.stack_num
    if n > 1:
        flat = kernels().next_stack_index(arr.reshape(-1), n, *ctx.nav())
        return ctx.storage.gather("obs", flat.reshape((*arr.shape, n)))
    nxt = kernels().next_index(arr.reshape(-1), *ctx.nav()).reshape(arr.shape)
    return ctx.storage.gather("obs", nxt if arr.ndim else int(nxt))


def _first_row(batch: Batch) -> Batch:
    """Row 0 of every leaf as an array (0-d for scalar columns), not as NumPy scalars."""
    out = {
        k: _first_row(v) if isinstance(v, Batch) else v[0, ...] for k, v in batch.__dict__.items()
    }
    return Batch._from_dict(out)
