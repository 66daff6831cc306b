"""``PrioritizedDQN``: SB3's DQN trained from prioritized replay (``replaybuf.sb3``)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3 import DQN

from replaybuf.integrations.sb3 import PrioritizedReplayBuffer

__all__ = ["PrioritizedDQN"]


class PrioritizedDQN(DQN):
    """SB3's DQN with prioritized experience replay.

    It takes DQN's arguments; ``replay_buffer_class`` defaults to
    :class:`~replaybuf.sb3.PrioritizedReplayBuffer` (``replay_buffer_kwargs``
    pass ``alpha``, ``beta``, ``beta_schedule``), and DQN's ``n_steps`` goes
    to that buffer, which computes the n-step returns. Each gradient step
    weighs the per-sample Huber loss by the batch's importance weights and
    sets the sampled transitions' priorities from their new TD errors; the
    beta schedule follows training progress. A ``replay_buffer_class``
    without ``update_priorities`` (a plain :class:`~replaybuf.sb3.ReplayBuffer`
    or SB3's own) is a TypeError at construction: for uniform replay, use
    SB3's ``DQN``.

    Examples
    --------
    >>> model = PrioritizedDQN("MlpPolicy", "CartPole-v1", learning_starts=50, n_steps=3,
    ...                        replay_buffer_kwargs={"alpha": 0.6, "beta": 0.4}, seed=0)
    >>> _ = model.learn(120)
    >>> model.replay_buffer.n_steps, model.replay_buffer.alpha
    (3, 0.6)
    """

    def _setup_model(self) -> None:
        n_steps = self.n_steps
        given = self.replay_buffer_class
        if given is not None and not callable(getattr(given, "update_priorities", None)):
            # Checked before SB3 builds anything: training would silently be uniform.
            raise TypeError(
                f"PrioritizedDQN needs a prioritized replay buffer: replay_buffer_class="
                f"{getattr(given, '__name__', given)!s} has no update_priorities (leave it "
                "out for replaybuf.sb3.PrioritizedReplayBuffer, or use stable_baselines3.DQN "
                "for uniform replay)"
            )
        if given is None:
            self.replay_buffer_class = PrioritizedReplayBuffer
            if n_steps > 1:
                self.replay_buffer_kwargs = {
                    "n_steps": n_steps,
                    "gamma": self.gamma,
                    **self.replay_buffer_kwargs,
                }
            # The buffer does the n-step returns: SB3's warning about a custom buffer
            # ignoring n_steps does not apply.
            self.n_steps = 1
        try:
            super()._setup_model()
        finally:
            self.n_steps = n_steps

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        """``gradient_steps`` prioritized DQN updates on batches of ``batch_size``."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        buffer: Any = self.replay_buffer
        if not callable(getattr(buffer, "update_priorities", None)):  # replaced after setup
            raise TypeError(
                f"PrioritizedDQN trains from a prioritized replay buffer; its replay_buffer "
                f"is a {type(buffer).__name__}, which has no update_priorities"
            )
        if isinstance(buffer, PrioritizedReplayBuffer):
            buffer.set_progress(self._current_progress_remaining)
        losses, mean_weights = [], []
        for _ in range(gradient_steps):
            data = buffer.sample(batch_size, env=self._vec_normalize_env)
            discount = self.gamma if data.discounts is None else data.discounts
            with th.no_grad():
                best_next = self.q_net_target(data.next_observations).max(dim=1).values
                target = data.rewards + (1 - data.dones) * discount * best_next.reshape(-1, 1)
            chosen = th.gather(self.q_net(data.observations), dim=1, index=data.actions.long())
            per_sample = F.smooth_l1_loss(chosen, target, reduction="none")
            weights = getattr(data, "weights", None)
            if weights is None:
                raise TypeError(
                    f"{type(buffer).__name__}.sample gave no importance weights (a "
                    "prioritized buffer's samples have 'weights' and 'indices')"
                )
            loss = (weights * per_sample).mean()
            mean_weights.append(float(weights.mean()))
            losses.append(loss.item())
            self.policy.optimizer.zero_grad()
            loss.backward()
            th.nn.utils.clip_grad_norm_(self.policy.parameters(), self.max_grad_norm)
            self.policy.optimizer.step()
            buffer.update_priorities(data.indices, (chosen - target).detach())
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/loss", np.mean(losses))
        if mean_weights:
            self.logger.record("train/is_weight_mean", np.mean(mean_weights))
            if hasattr(buffer, "beta"):
                self.logger.record("train/per_beta", buffer.beta)
