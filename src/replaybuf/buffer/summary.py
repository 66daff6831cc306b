"""What ``repr(buf)`` prints: a few lines about the buffer, never its slots.

The reference prints every column in full, which for a buffer of a million
slots is a million rows per key. A summary says what one looks for: the face,
how full it is, its lanes and settings, and each stored key with its dtype and
per-transition shape. ``print(buf[:])`` still shows the data (a Batch).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from replaybuf.buffer.composed import ComposedReplayBuffer

__all__ = ["summary"]

# Keys listed before "... (N more keys)"; info dicts can hold hundreds.
MAX_KEYS = 16
# Settings shown only when they differ from the constructor's defaults.
_FLAG_DEFAULTS = {
    "stack_num": 1,
    "ignore_obs_next": False,
    "save_only_last_obs": False,
    "sample_avail": False,
}


def summary(buf: ComposedReplayBuffer) -> str:
    """The text of ``repr(buf)``; called under the buffer's lock."""
    name = type(buf).__name__
    leaves = list(buf._storage.leaves())
    if not leaves and not buf._storage.keys():
        return f"{name}()"  # as the reference (and the spec) print a new buffer
    head = [f"len={len(buf._lanes)}", f"maxsize={buf.maxsize}"]
    if buf.buffer_num > 1:
        head.append(f"buffer_num={buf.buffer_num}")
    for key, value in buf.options.items():  # the sampler's and transforms' settings too
        if key not in _FLAG_DEFAULTS or value != _FLAG_DEFAULTS[key]:
            head.append(f"{key}={value!r}")
    storage = buf.config.storage
    if storage != "ram":
        head.append(f"storage={storage!r}, path={buf.path!r}")
    if buf._limiter is not None:
        head.append(f"rate_limiter={buf._limiter!r}")
    lines = [f"{name}({', '.join(head)})"]
    for path, column in leaves[:MAX_KEYS]:
        lines.append(f"    {path.replace('/', '.')}: {_kind(column)}")
    if len(leaves) > MAX_KEYS:
        lines.append(f"    ... ({len(leaves) - MAX_KEYS} more keys)")
    return "\n".join(lines)


def _kind(column: np.ndarray) -> str:
    """``dtype`` and, for a non-scalar key, the shape of one transition's value."""
    dtype = "object" if column.dtype.hasobject else str(column.dtype)
    row = column.shape[1:]
    return f"{dtype} {row}" if row else dtype
