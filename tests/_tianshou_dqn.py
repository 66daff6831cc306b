"""Short, seeded Tianshou 2.0.1 DQN runs on CartPole, with the buffer passed in.

Everything but the buffer is Tianshou's own: its vector env, ``Collector``,
``DQN`` (double Q, n-step returns), ``OffPolicyTrainer``. Used by the tests
that check replaybuf's buffers train as Tianshou's do (:func:`train`) and by
those that load the files of real runs (:class:`Run`: training that can go on
with another buffer).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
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
from tianshou.utils.space_info import SpaceInfo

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


@dataclass
class Run:
    """A DQN on CartPole, its training envs and a ``Collector`` over some buffer.

    ``frames`` > 0 stacks that many observations in the env (as Atari runs do,
    for buffers with ``stack_num=frames, save_only_last_obs=True``); ``f32_rewards``
    makes the env's rewards float32 (the buffers' running returns become
    ``np.float32``).
    """

    algorithm: Any
    envs: Any
    collector: Any = None

    @classmethod
    def make(
        cls, seed: int, *, envs: int = ENVS, n_step: int = 3, frames: int = 0,
        f32_rewards: bool = False,
    ) -> Run:  # fmt: skip
        torch.set_num_threads(1)
        torch.manual_seed(seed)
        np.random.seed(seed)

        def make_env() -> gym.Env[Any, Any]:
            env: gym.Env[Any, Any] = gym.make("CartPole-v1")
            if frames:
                env = gym.wrappers.FrameStackObservation(env, frames)
            if f32_rewards:
                env = gym.wrappers.TransformReward(env, np.float32)
            return env

        vec = DummyVectorEnv([make_env for _ in range(envs)])
        vec.seed(seed)
        space = SpaceInfo.from_env(make_env())
        net = Net(state_shape=space.observation_info.obs_shape, action_shape=2, hidden_sizes=[32])
        policy = DiscreteQLearningPolicy(
            model=net, action_space=make_env().action_space, eps_training=0.2
        )
        algorithm = DQN(
            policy=policy,
            optim=AdamOptimizerFactory(lr=1e-3),
            gamma=0.95,
            n_step_return_horizon=n_step,
            target_update_freq=50,
        )
        return cls(algorithm, vec)

    def train(self, buffer: Any, steps: int, warmup: int = 0) -> Any:
        """Collect into ``buffer`` (``warmup`` random steps first) and train for ``steps``
        env steps: 2 gradient steps of 32 per 8 env steps, each updating priorities."""
        self.collector = Collector(self.algorithm, self.envs, buffer, exploration_noise=True)
        self.collector.reset(reset_buffer=False)  # a loaded buffer keeps what it holds
        if warmup:
            self.collector.collect(n_step=warmup, random=True)
        self.algorithm.run_training(
            OffPolicyTrainerParams(
                training_collector=self.collector,
                test_collector=None,
                max_epochs=1,
                epoch_num_steps=steps,
                collection_step_num_env_steps=8,
                update_step_num_gradient_steps_per_sample=0.25,
                batch_size=32,
                verbose=False,
                show_progress=False,
                test_in_training=False,
            )
        )
        return buffer
