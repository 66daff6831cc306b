"""Replay across machines on Ray: a sharded buffer sampled exactly as one buffer.

:class:`DistributedReplayBuffer` deals the lanes of a vector buffer to shard
actors (each owning a replaybuf buffer), adds from any Ray actor that holds
a handle, and samples with the distribution of one buffer of all shards'
contents: uniform, or proportional to ``priority ** alpha`` with importance
weights from the global minimum. ``save``/``restore`` write and read a
checkpoint (one file per shard and a manifest, atomic as a whole); a shard
that dies is restarted from the last checkpoint by Ray, with a report of what
was lost.

This module imports Ray (the ``ray`` extra); ``import replaybuf`` does not.
"""

from replaybuf.ray._buffer import (
    DistributedReplayBuffer,
    ShardRestartedWarning,
    ShardUnavailableError,
)

__all__ = ["DistributedReplayBuffer", "ShardRestartedWarning", "ShardUnavailableError"]
