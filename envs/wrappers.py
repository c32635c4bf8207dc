"""Single-agent views of ``SpaceManipulator-v0`` for the baselines of the paper's Table 2.

* :class:`JointAgentWrapper` — one agent for the whole system (RTPC-9D, single-agent PPO, the
  "w/o dual-agent" ablation): a 9-D action (6 joint velocities, then 3 bus torques) and the union
  of both agents' observations, 50-D: the 41-D manipulator observation followed by the base
  observation's entries that the manipulator's does not already hold (CRR_bus, 6, and the
  previous bus torque, 3). The reward is the env's, r_m + r_b.
* :class:`ManipulatorOnlyWrapper` — the manipulator agent alone (RTPC, TD3 baselines), the bus
  torque chosen by a controller from the step ``info`` (privileged state). Reward: r_m by default.

A bus controller is any object with ``reset(info)`` and ``__call__(info) -> action (3,)`` in the
env's normalised units ([-1, 1] = +-0.1 N m); :class:`ZeroTorque` is the free-floating default.
"""

from __future__ import annotations

from typing import Any, Dict, Optional

import gymnasium as gym
import numpy as np
from gymnasium import spaces

_BASE_EXTRA = np.r_[0:6, 12:15]  # base-observation entries not already in the manipulator's


class JointAgentWrapper(gym.Wrapper):
    """One agent, 9-D action, 50-D observation, summed reward."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.observation_space = spaces.Box(-np.inf, np.inf, (50,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (9,), np.float32)

    @staticmethod
    def flatten_observation(obs: Dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate([obs["manipulator"], obs["base"][_BASE_EXTRA]]).astype(np.float32)

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return self.flatten_observation(obs), info

    def step(self, action):
        a = np.asarray(action, dtype=float)
        if a.shape != (9,):
            raise ValueError(f"action must have shape (9,) (6 joint velocities, 3 bus torques), got {a.shape}")
        obs, reward, terminated, truncated, info = self.env.step({"manipulator": a[:6], "base": a[6:]})
        return self.flatten_observation(obs), reward, terminated, truncated, info


class ZeroTorque:
    """Bus controller that applies no torque (free-floating bus)."""

    def reset(self, info: Dict[str, Any]) -> None:
        pass

    def __call__(self, info: Dict[str, Any]) -> np.ndarray:
        return np.zeros(3)


class ManipulatorOnlyWrapper(gym.Wrapper):
    """The manipulator agent alone; the bus is held by ``base_controller``.

    :param base_controller: ``reset(info)`` / ``__call__(info) -> (3,)`` in [-1, 1]
        (default :class:`ZeroTorque`; the attitude PID of ``sb3_dacmp.experts`` plugs in here)
    :param reward: ``"manipulator"`` (r_m, default) or ``"sum"`` (r_m + r_b)
    """

    def __init__(self, env: gym.Env, base_controller: Optional[Any] = None, reward: str = "manipulator"):
        super().__init__(env)
        if reward not in ("manipulator", "sum"):
            raise ValueError(f"reward must be 'manipulator' or 'sum', got {reward!r}")
        self.base_controller = base_controller if base_controller is not None else ZeroTorque()
        self.reward_mode = reward
        self.observation_space = env.observation_space["manipulator"]
        self.action_space = env.action_space["manipulator"]
        self._info: Dict[str, Any] = {}

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.base_controller.reset(info)
        self._info = info
        return obs["manipulator"], info

    def step(self, action):
        base = np.asarray(self.base_controller(self._info), dtype=float)
        obs, reward, terminated, truncated, info = self.env.step({"manipulator": action, "base": base})
        self._info = info
        if self.reward_mode == "manipulator":
            reward = info["rewards"]["manipulator"]
        return obs["manipulator"], reward, terminated, truncated, info
