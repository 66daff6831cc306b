"""The buffer classes a file may name: loading never imports anything else."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from replaybuf.buffer.base import ReplayBuffer


def buffer_class(name: str) -> type[ReplayBuffer] | None:
    """The replaybuf buffer class called ``name``, or None."""
    import replaybuf

    known = {
        cls.__name__: cls
        for cls in (
            replaybuf.ReplayBuffer,
            replaybuf.ReplayBufferManager,
            replaybuf.VectorReplayBuffer,
            replaybuf.PrioritizedReplayBuffer,
            replaybuf.PrioritizedVectorReplayBuffer,
            replaybuf.CachedReplayBuffer,
            replaybuf.HERReplayBuffer,
            replaybuf.HERVectorReplayBuffer,
        )
    }
    return known.get(name)
