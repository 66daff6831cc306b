"""A short, seeded Tianshou 2.0.1 DQN run on CartPole, with the buffer passed in.

Everything but the buffer is Tianshou's own: its vector env, ``Collector``,
``DQN`` (double Q, n-step returns), ``OffPolicyTrainer``. Used by the tests
that check replaybuf's buffers train as Tianshou's do.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tianshou.algorithm import DQN
from tianshou.algorithm.modelfree.dqn import DiscreteQLearningPolicy
from tianshou.algorithm.optim import AdamOptimizerFactory
from tianshou.data import Collector
from tianshou.env import DummyVectorEnv
from tianshou.trainer import OffPolicyTrainerParams
from tianshou.utils.net.common import Net

ENVS = 4


def train(
    make_buffer: Callable[[], Any],
    seed: int,
    *,
    steps: int = 3000,
    n_step: int = 3,
    eval_episodes: int = 10,
) -> tuple[float, Any]:
    """Train for ``steps`` environment steps; the greedy policy's mean return and the buffer."""
    torch.set_num_threads(1)
    torch.manual_seed(seed)
    np.random.seed(seed)
    train_envs = DummyVectorEnv([lambda: gym.make("CartPole-v1") for _ in range(ENVS)])
    test_envs = DummyVectorEnv([lambda: gym.make("CartPole-v1") for _ in range(ENVS)])
    train_envs.seed(seed)
    test_envs.seed(seed + 100)
    env = gym.make("CartPole-v1")
    net = Net(state_shape=4, action_shape=2, hidden_sizes=[64, 64])
    policy = DiscreteQLearningPolicy(
        model=net, action_space=env.action_space, eps_training=0.1, eps_inference=0.0
    )
    algorithm = DQN(
        policy=policy,
        optim=AdamOptimizerFactory(lr=1e-3),
        gamma=0.95,
        n_step_return_horizon=n_step,
        target_update_freq=200,
    )
    buffer = make_buffer()
    train_collector = Collector(algorithm, train_envs, buffer, exploration_noise=True)
    test_collector = Collector(algorithm, test_envs, exploration_noise=False)
    train_collector.reset()
    train_collector.collect(n_step=256, random=True)
    epochs = 3
    algorithm.run_training(
        OffPolicyTrainerParams(
            training_collector=train_collector,
            test_collector=None,
            max_epochs=epochs,
            epoch_num_steps=steps // epochs,
            collection_step_num_env_steps=8,
            update_step_num_gradient_steps_per_sample=0.25,
            batch_size=64,
            verbose=False,
            show_progress=False,
            test_in_training=False,
        )
    )
    policy.is_within_training_step = False
    test_collector.reset()
    stats = test_collector.collect(n_episode=eval_episodes, reset_before_collect=True)
    train_envs.close()
    test_envs.close()
    return float(stats.returns.mean()), buffer
