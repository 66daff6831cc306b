"""replaybuf: fast, safe experience replay for reinforcement learning.

The public names follow Tianshou's buffer system, so code written for it
switches by changing an import::

    from replaybuf import Batch, ReplayBuffer, VectorReplayBuffer

Every buffer class is a preset of :class:`ComposedReplayBuffer`, which can
also be composed directly from lanes, a sampler spec (:mod:`replaybuf.sampling`)
and transforms.
"""

from replaybuf.batch import Batch
from replaybuf.buffer.composed import ComposedReplayBuffer
from replaybuf.buffer.config import BufferConfig
from replaybuf.buffer.mixed import MixedReplay
from replaybuf.buffer.prefetch import Prefetcher
from replaybuf.buffer.presets import (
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
)
from replaybuf.converters import to_numpy, to_torch, to_torch_as
from replaybuf.core.segtree import SegmentTree
from replaybuf.errors import BufferFileError, BufferFileNotFoundError, ReplayBufError
from replaybuf.limiter import MinSize, RateLimiter, SampleToInsertRatio

__version__ = "0.2.0.dev0"


def __getattr__(name: str) -> object:
    # Collector pulls in Gymnasium: import it only when asked for.
    if name in ("Collector", "CollectStats"):
        from replaybuf import collector

        return getattr(collector, name)
    # Minari is imported when these are called, not when they are looked up.
    if name in ("from_minari", "to_minari"):
        from replaybuf.io import minari

        return getattr(minari, name)
    raise AttributeError(f"module 'replaybuf' has no attribute {name!r}")


__all__ = [
    "Batch",
    "BufferConfig",
    "BufferFileError",
    "BufferFileNotFoundError",
    "CachedReplayBuffer",
    "CollectStats",
    "Collector",
    "ComposedReplayBuffer",
    "HERReplayBuffer",
    "HERReplayBufferManager",
    "HERVectorReplayBuffer",
    "MinSize",
    "MixedReplay",
    "Prefetcher",
    "PrioritizedReplayBuffer",
    "PrioritizedReplayBufferManager",
    "PrioritizedVectorReplayBuffer",
    "RateLimiter",
    "ReplayBufError",
    "ReplayBuffer",
    "ReplayBufferManager",
    "SampleToInsertRatio",
    "SegmentTree",
    "VectorReplayBuffer",
    "__version__",
    "from_minari",
    "to_minari",
    "to_numpy",
    "to_torch",
    "to_torch_as",
]
