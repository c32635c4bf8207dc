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


# ------------------------------------------------------------------------------------------
# Batched views (AgentView)
# ------------------------------------------------------------------------------------------
def _momentum_env(**kw):
    return SpaceManipulatorEnv(backend="momentum", **kw)


def test_batched_arm_view_replays_the_per_env_wrapper_with_the_pid():
    """AgentView(layout='arm', bus=PID) over a batch gives each env the observations, rewards and
    bus torques of ManipulatorOnlyWrapper(env, AttitudePID()) on the same seed and actions."""
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from envs.wrappers import AgentView
    from sb3_dacmp.experts.pid import AttitudePID

    n = 3
    view = AgentView(SpaceManipulatorVecEnv(n), "arm", bus="sb3_dacmp.experts.PIDExpert", flat=True)
    view.seed(4)
    obs = view.reset()
    singles = [ManipulatorOnlyWrapper(_momentum_env(), base_controller=AttitudePID()) for _ in range(n)]
    ref = np.stack([s.reset(seed=4 + i)[0] for i, s in enumerate(singles)])
    np.testing.assert_allclose(obs, ref, atol=1e-6)
    rng = np.random.default_rng(0)
    for t in range(60):  # past the end of the first episodes: auto-reset and the PID reset with it
        act = rng.uniform(-1, 1, (n, 6))
        obs, rew, dones, infos = view.step(act)
        for i, s in enumerate(singles):
            o, r, term, trunc, info = s.step(act[i])
            np.testing.assert_allclose(infos[i]["bus_torque"], info["bus_torque"], atol=1e-9)
            assert rew[i] == pytest.approx(info["rewards"]["manipulator"], abs=1e-5)
            assert infos[i]["rewards"] == {"manipulator": pytest.approx(info["rewards"]["manipulator"], abs=1e-5)}
            assert infos[i]["base_reward"] == pytest.approx(info["rewards"]["base"], abs=1e-6)
            if term or trunc:
                assert dones[i]
                np.testing.assert_allclose(infos[i]["terminal_observation"], o, atol=1e-6)
                o, _ = s.reset()
            np.testing.assert_allclose(obs[i], o, atol=1e-6)


def test_batched_joint_view_matches_the_joint_wrapper_and_its_relabeller():
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from envs.wrappers import AgentView, JointRelabeller

    view = AgentView(SpaceManipulatorVecEnv(2), "joint")
    assert set(view.observation_space.spaces) == {"joint"} and view.action_space["joint"].shape == (9,)
    view.seed(1)
    obs = view.reset()["joint"]
    single = JointAgentWrapper(_momentum_env())
    np.testing.assert_allclose(obs[0], single.reset(seed=1)[0], atol=1e-6)
    rng = np.random.default_rng(1)
    traj, cmds, base_r = [obs[0]], [], []
    for t in range(50):
        act = rng.uniform(-1, 1, (2, 9))
        o, r, d, infos = view.step([{"joint": a} for a in act])
        so, sr, _, _, sinfo = single.step(act[0])
        assert r[0] == pytest.approx(sr, abs=1e-5)  # r_m + r_b
        cmds.append(infos[0]["joint_velocity_command"])
        base_r.append(infos[0]["base_reward"])
        traj.append(infos[0]["terminal_observation"]["joint"] if d[0] else o["joint"][0])
    rel = view.relabeller
    assert isinstance(rel, JointRelabeller) and rel.agent == "joint"
    # relabelling with the episode's own goal reproduces its observations and rewards
    obs_ep = np.array(traj)
    goal = obs_ep.copy()
    out = rel.relabel(obs_ep, {"joint_velocity_command": np.array(cmds), "base_reward": np.array(base_r)})
    assert out is not None  # this episode ends inside the workspace
    new, r_new = out
    np.testing.assert_allclose(new[:, 41:], obs_ep[:, 41:])  # the bus part does not depend on the goal
    np.testing.assert_allclose(new[-1, 18:21], 0.0, atol=1e-6)  # the final pose is the goal
    # r' = r_m' + r_b: the manipulator relabeller's reward for the same goal plus the recorded r_b
    r_m = view.venv.relabeller.relabel(obs_ep[:, :41], {"joint_velocity_command": np.array(cmds)})[1]
    np.testing.assert_allclose(r_new, r_m + np.array(base_r, np.float32), rtol=1e-6)
    with pytest.raises(ValueError, match=r"\(T \+ 1, 50\)"):
        rel.relabel(goal[:, :41], {"joint_velocity_command": np.array(cmds), "base_reward": np.array(base_r)})


def test_agent_view_refuses_what_it_cannot_honour():
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from envs.wrappers import AgentView

    venv = SpaceManipulatorVecEnv(2)
    with pytest.raises(ValueError, match="layout"):
        AgentView(venv, "base")
    with pytest.raises(ValueError, match="bus must be None"):
        AgentView(venv, "joint", bus="zero")
    with pytest.raises(ValueError, match="cannot be imported"):
        AgentView(venv, "arm", bus="no.such.Controller")
    view = AgentView(venv, "arm")
    with pytest.raises(RuntimeError, match="reset"):
        view.step(np.zeros((2, 6)))
    view.reset()
    with pytest.raises(ValueError, match=r"shape \(2, 6\)"):
        view.step(np.zeros((2, 9)))
    with pytest.raises(ValueError, match="dicts"):
        view.step([{"base": np.zeros(3)}] * 2)
    with pytest.raises(ValueError, match="41-D manipulator observation"):
        AgentView(SpaceManipulatorVecEnv(2, goal_joint_obs=True), "arm")


def test_rtpc_reward_preset_has_the_signed_alignment_term():
    from envs.space_manipulator import task

    cfg = task.REWARD_PRESETS["rtpc"]
    z = np.zeros(6)
    worse = task.manipulator_reward_terms(np.array(0.1), np.array(0.5), np.array(0.3), z, z, cfg)["align"]
    better = task.manipulator_reward_terms(np.array(0.1), np.array(0.3), np.array(0.5), z, z, cfg)["align"]
    assert worse == pytest.approx(-0.02) and better == pytest.approx(0.02)  # 0.1 x (e[t-1] - e[t])
    paper = task.manipulator_reward_terms(np.array(0.1), np.array(0.5), np.array(0.3), z, z, task.DEFAULT_REWARD)["align"]
    assert paper == 0.0  # the paper's term rewards the decrease only
