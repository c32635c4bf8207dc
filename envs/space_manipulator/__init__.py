"""The spacecraft–UR5 manipulation environment: model, simulation, task, scenarios, env."""

from .env import AGENTS, SpaceManipulatorEnv
from .scenario import Scenario
from .task import RewardConfig, aggregate_metrics, compute_manipulator_reward, episode_metrics

__all__ = [
    "AGENTS",
    "SpaceManipulatorEnv",
    "Scenario",
    "RewardConfig",
    "aggregate_metrics",
    "compute_manipulator_reward",
    "episode_metrics",
]
