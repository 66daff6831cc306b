"""``buf.stack_num = n`` on a built buffer: the reads, and ``sample_avail``, follow.

What depends on ``stack_num`` is few parts: the configuration, the sampling
context that the reading code and the samplers share (``ctx.stack_num``), and,
with ``sample_avail``, the complete-stack filter around the sampler (present
only when ``stack_num > 1``), whose per-slot flags are marked for one value.
So a change replaces the configuration, sets the context's value, wraps or
unwraps the sampler (the inner sampler, with its priorities, is kept; the add
path is rebuilt to notify the new one) and marks the flags again. Lane views
made from the buffer are changed with it. Everything that can fail (the
checks, allocating the filter's flags) happens before anything is changed.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from replaybuf.buffer.config import positive_int
from replaybuf.sampling import Sampler, StackAvailable

if TYPE_CHECKING:
    from replaybuf.buffer.composed import ComposedReplayBuffer

__all__ = ["set_stack_num"]


def set_stack_num(buf: ComposedReplayBuffer, value: int) -> None:
    """Make ``value`` the stack_num of ``buf`` and of its lane views (see ``stack_num``)."""
    n = positive_int(value, "stack_num")
    with buf._lock:
        old = buf.config
        if n == old.stack_num:
            return
        if "_backing" in buf.__dict__:
            raise ValueError(
                f"the stack_num of a {old.storage} buffer cannot change: other handles of "
                f"{buf.path} read with {old.stack_num}; make the buffer with the stack_num "
                "it needs"
            )
        # replace() checks the value as the constructor does (lane capacity, transforms).
        changes = [_staged(buf, n)]
        changes += [_staged(view, n) for view in list(buf._views)]
        for apply in changes:
            apply()


def _staged(buf: ComposedReplayBuffer, n: int) -> Callable[[], None]:
    """Check and allocate what ``buf`` needs for ``n`` frames; return what makes it so."""
    from replaybuf.buffer.composed import api_of, make_writer

    config = buf.config.replace(stack_num=n)
    ctx = buf._ctx
    current = buf.sampler
    inner = current.inner if isinstance(current, StackAvailable) else current
    sampler: Sampler = inner
    if config.sample_avail and n > 1:
        # A new filter allocates its flags: done here, before anything changes.
        sampler = current if isinstance(current, StackAvailable) else StackAvailable(inner, ctx)
    writer = make_writer(config, ctx, sampler, buf._transforms) if sampler is not current else None

    def apply() -> None:
        ctx.stack_num = n
        state = buf.__dict__
        state["config"] = config
        if writer is not None:
            state.update(sampler=sampler, _writer=writer, _api=api_of(sampler, buf._transforms))
        if isinstance(sampler, StackAvailable):
            sampler.restack()

    return apply
