"""Reward scaling (``DualPPO(reward_scaling=True)``), beyond the paper's text.

Each agent's rewards are divided by the running standard deviation of its discounted return
(the predecessor's "reward scaling", the statistic SB3's ``VecNormalize(norm_reward=True)``
keeps; no mean is subtracted, nothing is clipped), so every critic fits targets of about unit
scale whatever its reward's magnitude. The statistic is updated with the raw rewards of each
rollout; then that rollout's rewards — real and relabelled alike — are divided by the one scale
it gives, before GAE. ``model.reward_rms`` is saved and resumed with the model.
"""

from __future__ import annotations

from typing import Optional

import numpy as np
from stable_baselines3.common.running_mean_std import RunningMeanStd

from .plugins import Plugin


def reward_scale(model, agent: str) -> float:
    """The divisor of ``agent``'s rewards (1.0 without scaling): the running std of its discounted return."""
    if not model.reward_scaling:
        return 1.0
    return float(np.sqrt(model.reward_rms[agent].var + 1e-8))


class RewardScaling(Plugin):
    """Tracks each agent's discounted return, step by step, as VecNormalize does."""

    @classmethod
    def build(cls, model) -> Optional["RewardScaling"]:
        if not model.reward_scaling:
            return None
        if getattr(model, "reward_rms", None) is None:  # load() brings the saved ones
            model.reward_rms = {a: RunningMeanStd(shape=()) for a in model.agents}
        return cls()

    def rewards(self, model, ro) -> None:
        """R <- gamma R + r, the statistic updated, R zeroed at episode ends."""
        running = model._running_returns
        if running is None or len(next(iter(running.values()))) != model.n_envs:
            running = model._running_returns = {a: np.zeros(model.n_envs) for a in model.agents}
        for a in model.agents:
            ret = running[a] * model.gamma + ro.rewards[a]
            model.reward_rms[a].update(ret)
            ret[ro.dones] = 0.0
            running[a] = ret

    def rollout_end(self, model, ro) -> None:
        for a in model.agents:
            model.logger.record(f"train/{a}/reward_scale", ro.scales[a])


def store_scaling(model, reward_scaling) -> None:
    if not isinstance(reward_scaling, (bool, np.bool_)):
        raise ValueError(f"reward_scaling must be True or False, got {reward_scaling!r}")
    model.reward_scaling = bool(reward_scaling)
    model.reward_rms = None  # per agent, built with the plug-in
    model._running_returns = None
