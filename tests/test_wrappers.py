"""Single-agent views for the baselines."""

import warnings

import numpy as np
import pytest

from envs.space_manipulator import SpaceManipulatorEnv
from envs.wrappers import JointAgentWrapper, ManipulatorOnlyWrapper


def test_joint_agent_wrapper_spaces_reward_and_checker():
    from stable_baselines3.common.env_checker import check_env

    env = JointAgentWrapper(SpaceManipulatorEnv())
    obs, _ = env.reset(seed=0)
    assert obs.shape == (50,) and env.action_space.shape == (9,)
    obs, reward, _, _, info = env.step(np.r_[np.full(6, 0.1), np.full(3, 1.0)])
    assert reward == pytest.approx(sum(info["rewards"].values()))
    np.testing.assert_allclose(info["bus_torque"], 0.1)
    np.testing.assert_allclose(obs[47:50], info["bus_torque"], atol=1e-7)
    with pytest.raises(ValueError, match=r"shape \(9,\)"):
        env.step(np.zeros(6))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(JointAgentWrapper(SpaceManipulatorEnv()))


class ConstantTorque:
    def __init__(self):
        self.resets = 0

    def reset(self, info):
        self.resets += 1
        assert "base_euler" in info

    def __call__(self, info):
        return np.array([0.5, 0.0, -0.5])


def test_manipulator_only_wrapper_uses_the_bus_controller():
    ctrl = ConstantTorque()
    env = ManipulatorOnlyWrapper(SpaceManipulatorEnv(), base_controller=ctrl)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (41,) and env.action_space.shape == (6,) and ctrl.resets == 1
    _, reward, _, _, info = env.step(np.zeros(6))
    np.testing.assert_allclose(info["bus_torque"], [0.05, 0.0, -0.05])
    assert reward == pytest.approx(info["rewards"]["manipulator"])
    summed = ManipulatorOnlyWrapper(SpaceManipulatorEnv(), reward="sum")
    summed.reset(seed=0)
    _, reward, _, _, info = summed.step(np.zeros(6))
    assert reward == pytest.approx(sum(info["rewards"].values()))
    with pytest.raises(ValueError, match="reward"):
        ManipulatorOnlyWrapper(SpaceManipulatorEnv(), reward="base")
