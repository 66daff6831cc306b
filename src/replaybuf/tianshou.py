"""Buffers for Tianshou 2.0.1 scripts: ``from replaybuf.tianshou import VectorReplayBuffer``.

Re-exports :mod:`replaybuf.integrations.tianshou` (needs the ``tianshou`` extra).
"""

from replaybuf.integrations.tianshou import (
    CachedReplayBuffer,
    HERReplayBuffer,
    HERReplayBufferManager,
    HERVectorReplayBuffer,
    PrioritizedReplayBuffer,
    PrioritizedReplayBufferManager,
    PrioritizedVectorReplayBuffer,
    ReplayBuffer,
    ReplayBufferManager,
    VectorReplayBuffer,
    from_tianshou_batch,
    to_tianshou_batch,
)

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
