"""Reading transitions out of a buffer: gathers, frame stacks, rebuilt obs_next."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from replaybuf import _outpool
from replaybuf._lazy import kernels
from replaybuf.batch import Batch
from replaybuf.buffer._inputs import _NESTED_DEFAULTS

if TYPE_CHECKING:
    from replaybuf.buffer.base import ReplayBuffer


def batch_at(buf: ReplayBuffer, slots: Any) -> Batch:
    """The Batch of transitions at already-validated ``slots``."""
    storage = buf._storage
    tree = storage.tree
    out: dict[str, Any] = {}
    if isinstance(slots, int):
        # One transition reads as 0-d arrays (copies), as the spec prints it.
        return _first_row(buf._batch_at(np.array([slots])))
    stacked = buf.stack_num > 1
    matrix = stack_slots(buf, slots, buf.stack_num) if stacked and "obs" in tree else None
    for key in buf._reserved_keys:
        if key == "obs_next" and not buf._save_obs_next:
            if "obs" not in tree:
                out[key] = Batch()
            elif matrix is not None and np.ndim(slots) == 1 and type(out["obs"]) is np.ndarray:
                out[key] = shifted_obs_next(buf, slots, out["obs"])
            else:
                out[key] = rebuilt_obs_next(buf, slots)
        elif key in tree:
            if matrix is not None and key in ("obs", "obs_next"):
                out[key] = storage.gather(key, matrix)
            elif key == "done" and "truncated" in out:
                # done == terminated | truncated for every stored slot: one random
                # gather fewer (the add path and file loading keep this invariant).
                out[key] = out["terminated"] | out["truncated"]
            else:
                out[key] = storage.gather(key, slots)
        elif key in ("obs_next", *_NESTED_DEFAULTS):
            out[key] = Batch()
    for key in tree:
        if key not in out:
            out[key] = storage.gather(key, slots)
    return Batch._from_dict(out)


def stack_slots(buf: ReplayBuffer, slots: Any, stack_num: int) -> np.ndarray:
    """Slots of the frames stacked at ``slots``: shape ``slots.shape + (stack_num,)``."""
    n = stack_num
    arr = np.asarray(slots, dtype=np.int64)
    flat = kernels().stack_index(arr.reshape(-1), n, *buf._nav_args())
    return flat.reshape((*arr.shape, n))


def shifted_obs_next(buf: ReplayBuffer, slots: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """Stacked obs_next from the stacked obs: the next stack is this one shifted by a frame.

    (When ``next(i) != i``, ``prev(next(i)) == i``.) So only one new frame per
    row is read from the buffer; rows at an episode end repeat their obs.
    """
    flat = np.asarray(slots, dtype=np.int64).reshape(-1)
    nxt = kernels().next_index(flat, *buf._nav_args())
    column = buf._storage.tree["obs"]
    assert isinstance(column, np.ndarray)
    out = _outpool.empty(obs.shape, obs.dtype)
    out[:, :-1] = obs[:, 1:]
    column.take(nxt, axis=0, out=out[:, -1], mode="clip")
    same = nxt == flat
    if same.any():
        out[same] = obs[same]
    return out


def rebuilt_obs_next(buf: ReplayBuffer, slots: Any) -> Any:
    arr = np.asarray(slots, dtype=np.int64)
    if buf.stack_num > 1:
        flat = kernels().next_stack_index(arr.reshape(-1), buf.stack_num, *buf._nav_args())
        return buf._storage.gather("obs", flat.reshape((*arr.shape, buf.stack_num)))
    nxt = kernels().next_index(arr.reshape(-1), *buf._nav_args()).reshape(arr.shape)
    return buf._storage.gather("obs", nxt if arr.ndim else int(nxt))


def _first_row(batch: Batch) -> Batch:
    """Row 0 of every leaf as an array (0-d for scalar columns), not as NumPy scalars."""
    out = {
        k: _first_row(v) if isinstance(v, Batch) else v[0, ...] for k, v in batch.__dict__.items()
    }
    return Batch._from_dict(out)
