"""stable-baselines3 with replaybuf's buffers: ``replay_buffer_class=replaybuf.sb3.ReplayBuffer``.

Needs the ``sb3`` extra (``pip install "replaybuf[sb3]"``). See
:mod:`replaybuf.integrations.sb3` for what the samples mean and
:mod:`replaybuf.integrations.sb3_dqn` for :class:`PrioritizedDQN`.
"""

from replaybuf.integrations.sb3 import (
    DictReplayBuffer,
    PrioritizedReplayBuffer,
    PrioritizedReplayBufferSamples,
    ReplayBuffer,
)
from replaybuf.integrations.sb3_dqn import PrioritizedDQN

__all__ = [
    "DictReplayBuffer",
    "PrioritizedDQN",
    "PrioritizedReplayBuffer",
    "PrioritizedReplayBufferSamples",
    "ReplayBuffer",
]
