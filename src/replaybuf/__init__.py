"""replaybuf: fast, safe experience replay for reinforcement learning.

The public names follow Tianshou's buffer system, so code written for it
switches by changing an import::

    from replaybuf import Batch, ReplayBuffer, VectorReplayBuffer
"""

from replaybuf.batch import Batch
from replaybuf.buffer.base import ReplayBuffer
from replaybuf.buffer.cached import CachedReplayBuffer
from replaybuf.buffer.her import HERReplayBuffer, HERVectorReplayBuffer
from replaybuf.buffer.manager import (
    PrioritizedVectorReplayBuffer,
    ReplayBufferManager,
    VectorReplayBuffer,
)
from replaybuf.buffer.prio import PrioritizedReplayBuffer
from replaybuf.errors import BufferFileError, BufferFileNotFoundError, ReplayBufError
from replaybuf.segtree import SegmentTree

__version__ = "0.1.0"


def __getattr__(name: str) -> object:
    # Collector pulls in Gymnasium: import it only when asked for.
    if name in ("Collector", "CollectStats"):
        from replaybuf import collector

        return getattr(collector, name)
    raise AttributeError(f"module 'replaybuf' has no attribute {name!r}")


__all__ = [
    "Batch",
    "BufferFileError",
    "BufferFileNotFoundError",
    "CachedReplayBuffer",
    "CollectStats",
    "Collector",
    "HERReplayBuffer",
    "HERVectorReplayBuffer",
    "PrioritizedReplayBuffer",
    "PrioritizedVectorReplayBuffer",
    "ReplayBufError",
    "ReplayBuffer",
    "ReplayBufferManager",
    "SegmentTree",
    "VectorReplayBuffer",
    "__version__",
]
