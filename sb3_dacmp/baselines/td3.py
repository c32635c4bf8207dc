"""TD3 with separate actor and critic learning rates (the paper's TD3 row: 2e-4 / 1e-4)."""

from __future__ import annotations

from typing import Any, Union

from stable_baselines3 import TD3
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.common.utils import FloatSchedule, update_learning_rate

from ..dual_ppo import view_spec_of


class SplitTD3(TD3):
    """SB3's TD3 whose critic has its own learning rate.

    :param critic_learning_rate: the critic's rate (schedule allowed); ``learning_rate`` stays
        the actor's. Every other keyword is TD3's.
    """

    def __init__(self, policy: Any, env: Any, learning_rate: Union[float, Schedule] = 2e-4,
                 critic_learning_rate: Union[float, Schedule] = 1e-4, **kwargs: Any):
        self.critic_learning_rate = critic_learning_rate
        super().__init__(policy, env, learning_rate=learning_rate, **kwargs)
        self.view_spec = view_spec_of(self.env)  # the single-agent view it trains on: evaluation rebuilds it

    def _setup_model(self) -> None:
        self.critic_lr_schedule = FloatSchedule(self.critic_learning_rate)
        super()._setup_model()
        update_learning_rate(self.critic.optimizer, self.critic_lr_schedule(1.0))

    def _update_learning_rate(self, optimizers) -> None:
        progress = self._current_progress_remaining
        self.logger.record("train/learning_rate", self.lr_schedule(progress))
        self.logger.record("train/critic_lr", self.critic_lr_schedule(progress))
        update_learning_rate(self.actor.optimizer, self.lr_schedule(progress))
        update_learning_rate(self.critic.optimizer, self.critic_lr_schedule(progress))
