"""The attitude forecast (the bus attitude error a straight joint path to the goal configuration
would leave) and the arm's shaping term on it (``RewardConfig.k_forecast``)."""

import numpy as np
import pytest

from envs.space_manipulator import kernels, momentum, task
from envs.space_manipulator.env import SpaceManipulatorEnv
from envs.space_manipulator.kinematics import matrix_to_quat
from envs.space_manipulator.relabel import HindsightRelabeller, rotation_from_rot6


def test_compiled_rotations_equal_numpy_and_their_angle_is_the_straight_path_attitude():
    rng = np.random.default_rng(0)
    q0, q1 = rng.uniform(-2, 2, (7, 6)), rng.uniform(-2, 2, (7, 6))
    ref = momentum.straight_path_rotation(q0, q1)
    got = np.zeros((7, 4))
    kernels.straight_path_rotations(q0, q1, 10, got)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12)
    angles = [momentum.straight_path_attitude(q0[b], q1[b][None])[0] for b in range(7)]
    np.testing.assert_allclose(2 * np.arccos(np.abs(ref[:, 3])), angles, atol=1e-12)
    assert min(angles) > 1e-3  # the paths do turn the bus
    with pytest.raises(ValueError, match="q0 and q1 must both be"):
        momentum.straight_path_rotation(q0, q1[:3])


@pytest.mark.parametrize("backend", ["momentum", "pybullet"])
def test_forecast_predicts_the_attitude_a_straight_path_to_the_goal_leaves(backend):
    """After a few steps of another motion (the bus already turned), the arm moves straight in
    joint space to its goal configuration with no bus torque: the attitude error it ends with is
    the forecast made before the straight motion, on either physics (PyBullet: an independent
    multibody simulation)."""
    env = SpaceManipulatorEnv(backend=backend, episode_steps=40, goal_joint_obs=True)
    env.reset(seed=4)
    core = env.unwrapped.core
    goal = core.goal[0].copy()
    assert not np.isnan(goal).any()
    zero = np.zeros(3)
    for _ in range(5):  # the shoulder and elbow swing: the bus turns
        env.step({"manipulator": 0.5 * np.array([1.0, -1.0, 0.5, 0.0, 0.0, 0.0]), "base": zero})
    s = core.state
    forecast = task.attitude_forecast(s["bus_rot"][:1], s["q"][:1], goal[None])[0]
    now = float(s["e_att"][0])
    steps = 30  # constant joint rates reach the goal in 30 steps, within the 2 rad/s limit
    rate = (goal - s["q"][0]) / (steps * core.control_dt)
    assert np.abs(rate).max() < 2.0
    for _ in range(steps):
        _, _, _, _, info = env.step({"manipulator": rate / 2.0, "base": zero})
    np.testing.assert_allclose(core.state["q"][0], goal, atol=2e-3)
    final = float(info["e_att"])
    assert abs(forecast - now) > 0.01  # the straight path changes the error: the forecast says by how much
    assert abs(final - forecast) < 0.05 * abs(forecast - now) + 1e-3, (now, forecast, final)
    env.close()


def _drive(env, options=None):
    obs, _ = env.reset(seed=5, options=options)
    manip, cmds, terms, fcs = [obs["manipulator"]], [], [], [env.unwrapped.core.state["e_fc"][0]]
    for t in range(10):
        a = 0.7 * np.array([1.0, -0.5, 0.3, 0.0, 0.2, 0.0]) * (1 if t < 5 else -0.5)
        obs, _, _, _, info = env.step({"manipulator": a, "base": np.full(3, 0.3)})
        manip.append(obs["manipulator"])
        cmds.append(info["joint_velocity_command"])
        terms.append(info["reward_terms"]["manipulator"])
        fcs.append(env.unwrapped.core.state["e_fc"][0])
    return np.array(manip), np.array(cmds), terms, np.array(fcs)


def test_the_term_pays_the_forecasts_decrease_and_relabelling_replays_it():
    kw = dict(backend="momentum", episode_steps=10, workspace=(0.0, 5.0), bus_obs=True)
    plain = SpaceManipulatorEnv(**kw)
    plain.reset(seed=5)
    _, _, _, _, info = plain.step({"manipulator": np.zeros(6), "base": np.zeros(3)})
    assert "forecast" not in info["reward_terms"]["manipulator"]  # the paper's reward by default
    env = SpaceManipulatorEnv(**kw, reward_config={"k_forecast": 3.0})
    obs, cmds, terms, fcs = _drive(env)
    core = env.unwrapped.core
    # the forecast after each step, recomputed from the env's state, and the term its decrease
    np.testing.assert_allclose(fcs[-1], task.attitude_forecast(core.state["bus_rot"][:1], core.state["q"][:1], core.goal[:1])[0])
    np.testing.assert_allclose([t["forecast"] for t in terms], 3.0 * (fcs[:-1] - fcs[1:]), atol=1e-12)
    assert np.ptp(fcs) > 2e-3  # the forecast moves over the episode (0.003 here: nearly straight motions barely move it)

    relabeller = HindsightRelabeller(core.reward_config, workspace=(0.0, 5.0), bus_obs=True)
    _, new_rewards = relabeller.relabel(obs, {"joint_velocity_command": cmds})
    goal = {"target_pos": env.unwrapped.origin + obs[-1, 0:3].astype(float),
            "target_quat": matrix_to_quat(rotation_from_rot6(obs[-1, 3:9]))}
    _, _, ref_terms, ref_fcs = _drive(env, goal)
    ref_rewards = np.array([sum(t.values()) for t in ref_terms])
    assert np.abs(ref_fcs - fcs).max() > 1e-3  # another goal configuration, another forecast
    np.testing.assert_allclose(new_rewards, ref_rewards, atol=2e-5)
    env.close()


def test_the_term_needs_its_inputs():
    with pytest.raises(ValueError, match="relabelling it needs bus_obs=True"):
        HindsightRelabeller(task.RewardConfig(k_forecast=1.0))
    z = np.zeros(6)
    with pytest.raises(ValueError, match="k_forecast is set: pass the attitude forecast"):
        task.manipulator_reward_terms(0.1, 0.2, 0.3, z, z, task.RewardConfig(k_forecast=1.0))


@pytest.mark.parametrize("backend", ["momentum", "pybullet"])
def test_forecast_obs_is_the_rotation_the_straight_path_leaves_and_evaluation_infers_it(backend):
    """``forecast_obs``: the arm observes the forecast as a rotation vector; after a straight joint
    path to the goal with no bus torque the bus attitude is that rotation (PyBullet: an independent
    simulation); a model's observation length implies the option."""
    from scipy.spatial.transform import Rotation

    from envs.space_manipulator.layout import manipulator_layout, observation_options
    from sb3_dacmp.evaluate import model_env_kwargs

    env = SpaceManipulatorEnv(backend=backend, episode_steps=40, goal_joint_obs=True, bus_obs=True, forecast_obs=True)
    lay = manipulator_layout(True, True, False, True)
    obs, _ = env.reset(seed=4)
    core = env.unwrapped.core
    goal, zero = core.goal[0].copy(), np.zeros(3)
    for _ in range(5):
        obs, _, _, _, _ = env.step({"manipulator": 0.5 * np.array([1.0, -1.0, 0.5, 0.0, 0.0, 0.0]), "base": zero})
    assert obs["manipulator"].shape == (lay.dim,) == (41 + 6 + 7 + 3,)
    seen = obs["manipulator"][lay.slices["attitude_forecast"]].astype(float)
    s = core.state
    np.testing.assert_allclose(np.linalg.norm(seen), task.attitude_forecast(s["bus_rot"][:1], s["q"][:1], goal[None])[0], atol=1e-6)
    rate = (goal - s["q"][0]) / (30 * core.control_dt)
    for _ in range(30):
        obs, _, _, _, info = env.step({"manipulator": rate / 2.0, "base": zero})
    reached = Rotation.from_quat(info["base_quat"]).as_rotvec()  # the inertial frame is the bus frame at reset
    assert np.linalg.norm(seen) > 0.03
    assert np.linalg.norm(reached - seen) < 0.02 * np.linalg.norm(seen), (seen, reached)
    # at the goal the forecast is the present error
    np.testing.assert_allclose(np.linalg.norm(obs["manipulator"][lay.slices["attitude_forecast"]]), info["e_att"], atol=2e-3)

    class Model:
        observation_space = env.observation_space
    assert model_env_kwargs(Model()) == {"observation": ["goal_joints", "bus", "forecast"]}
    assert observation_options(41 + 3) == {"goal_joint_obs": False, "bus_obs": False, "coupling_obs": False, "forecast_obs": True,
                                           "forecast_grad_obs": False}
    env.close()
    with pytest.raises(ValueError, match="forecast_obs must be True or False"):
        SpaceManipulatorEnv(backend="momentum", forecast_obs="yes")
    with pytest.raises(ValueError, match="forecast_obs observes the attitude forecast.*needs bus_obs=True"):
        HindsightRelabeller(forecast_obs=True)


def test_base_forecast_obs_shows_the_base_the_arms_forecast_and_evaluation_infers_it():
    from envs.space_manipulator.layout import BASE, base_layout, manipulator_layout
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from envs.wrappers import AgentView, JointAgentWrapper
    from sb3_dacmp.evaluate import model_env_kwargs

    venv, plain = (SpaceManipulatorVecEnv(2, goal_joint_obs=True, bus_obs=True, forecast_obs=True, base_forecast_obs=flag)
                   for flag in (True, False))
    for env in (venv, plain):
        env.seed(2)
        env.reset()
    act = {"manipulator": np.full((2, 6), 0.5, np.float32), "base": np.full((2, 3), 0.3, np.float32)}
    for _ in range(4):
        obs, _, _, _ = venv.step(act)
        ref, _, _, _ = plain.step(act)
    lay, blay = manipulator_layout(True, True, False, True), base_layout(True)
    assert obs["base"].shape == (2, BASE.dim + 3) == (2, blay.dim)
    np.testing.assert_array_equal(obs["base"][:, :BASE.dim], ref["base"])  # the paper's 15 entries as without the option
    forecast = obs["base"][:, blay.slices["attitude_forecast"]]
    np.testing.assert_array_equal(forecast, obs["manipulator"][:, lay.slices["attitude_forecast"]])  # the arm's own
    s = venv.core.state
    np.testing.assert_allclose(np.linalg.norm(forecast, axis=1), task.attitude_forecast(s["bus_rot"], s["q"], venv.core.goal), atol=1e-6)
    assert np.linalg.norm(forecast, axis=1).min() > 1e-3

    class Model:
        observation_space = venv.observation_space
    assert "base_forecast" in model_env_kwargs(Model())["observation"]
    with pytest.raises(ValueError, match="base_forecast_obs"):
        model_env_kwargs(Model(), {"base_forecast_obs": False})
    only_base = SpaceManipulatorVecEnv(1, base_forecast_obs=True)
    with pytest.raises(ValueError, match="15-D base observation"):
        AgentView(only_base, "arm")
    with pytest.raises(ValueError, match="JointAgentWrapper takes the paper's observations"):
        JointAgentWrapper(SpaceManipulatorEnv(backend="momentum", base_forecast_obs=True))
    with pytest.raises(ValueError, match="base_forecast_obs must be True or False"):
        SpaceManipulatorVecEnv(1, base_forecast_obs=1)


def test_forecast_gradient_is_the_slope_of_the_forecast_along_each_joint():
    """Entry j is the change of the forecast error when joint j moves first by a small step and the
    straight path then starts from there: checked against ``momentum.path_rotation`` of that whole
    path (NumPy, its own segment rule), from a turned bus; an unknown goal has slope 0."""
    from envs.space_manipulator.kinematics import axis_angle_to_matrix, quat_to_matrix, rotation_angle

    rng = np.random.default_rng(3)
    q = rng.uniform(-2.0, 2.0, (4, 6))
    goal = q + rng.uniform(-1.5, 1.5, (4, 6))
    bus = axis_angle_to_matrix(rng.normal(0.0, 0.04, (4, 3)))
    slope = task.attitude_forecast_gradient(bus, q, goal)
    h, s = 1e-4, np.linspace(0.0, 1.0, 11)[None, :, None]
    now = rotation_angle(bus @ quat_to_matrix(momentum.straight_path_rotation(q, goal, 10)))
    for j in range(6):
        moved = q.copy()
        moved[:, j] += h
        path = np.concatenate([q[:, None], moved[:, None] + s * (goal - moved)[:, None]], 1)
        after = rotation_angle(bus @ quat_to_matrix(momentum.path_rotation(path)))
        np.testing.assert_allclose(slope[:, j], (after - now) / h, atol=3e-5 + 0.01 * np.abs(slope[:, j]).max())
    assert np.abs(slope).max() > 5e-3  # not a vanishing quantity
    goal[1] = np.nan
    np.testing.assert_array_equal(task.attitude_forecast_gradient(bus, q, goal)[1], np.zeros(6))
    with pytest.raises(ValueError, match="step must be > 0"):
        task.attitude_forecast_gradient(bus, q, goal, step=0.0)
    with pytest.raises(ValueError, match="segments must be an integer >= 1"):
        task.attitude_forecast_gradient(bus, q, goal, segments=0)


def test_forecast_grad_obs_points_where_the_forecast_falls_and_relabelling_rebuilds_it():
    """The arm observes the slope of its forecast; a joint step against it lowers the forecast of
    the env's next state (momentum physics, bus torque and all), a step along it raises it. The
    relabeller rebuilds the slope for the achieved goal as the env computes it for that goal; the
    option needs the goal offset and the forecast, and evaluation infers it."""
    from envs.space_manipulator.layout import manipulator_layout, observation_options
    from sb3_dacmp.evaluate import model_env_kwargs

    kw = dict(backend="momentum", episode_steps=10, workspace=(0.0, 5.0), goal_joint_obs=True, bus_obs=True, forecast_obs=True,
              forecast_grad_obs=True)
    env = SpaceManipulatorEnv(**kw)
    lay = manipulator_layout(True, True, False, True, True)
    obs, _ = env.reset(seed=4)
    core = env.unwrapped.core
    for _ in range(3):
        obs, _, _, _, _ = env.step({"manipulator": 0.5 * np.array([1.0, -1.0, 0.5, 0.0, 0.0, 0.0]), "base": np.zeros(3)})
    assert obs["manipulator"].shape == (lay.dim,) == (41 + 6 + 7 + 3 + 6,)
    slope = obs["manipulator"][lay.slices["forecast_gradient"]].astype(float)
    s = core.state
    np.testing.assert_allclose(slope, task.attitude_forecast_gradient(s["bus_rot"][:1], s["q"][:1], core.goal[:1],
                                                                       segments=task.FORECAST_GRADIENT_SEGMENTS)[0], rtol=1e-5, atol=1e-8)
    assert np.linalg.norm(slope) > 1e-3
    forecasts = {}
    for sign in (-1.0, 1.0):
        trial = SpaceManipulatorEnv(**kw)
        trial.reset(seed=4)
        for _ in range(3):
            trial.step({"manipulator": 0.5 * np.array([1.0, -1.0, 0.5, 0.0, 0.0, 0.0]), "base": np.zeros(3)})
        step = sign * 0.05 * slope / np.linalg.norm(slope)  # rad, one control step
        trial.step({"manipulator": step / (2.0 * trial.unwrapped.core.control_dt), "base": np.zeros(3)})
        t = trial.unwrapped.core
        forecasts[sign] = task.attitude_forecast(t.state["bus_rot"][:1], t.state["q"][:1], t.goal[:1])[0]
        trial.close()
    before = task.attitude_forecast(s["bus_rot"][:1], s["q"][:1], core.goal[:1])[0]
    assert forecasts[-1.0] < before < forecasts[1.0], (forecasts, before)
    np.testing.assert_allclose(before - forecasts[-1.0], 0.05 * np.linalg.norm(slope), rtol=0.2)

    # relabelling: the slope for the final pose's goal, as an env given that goal observes it
    obs, _ = env.reset(seed=5)
    manip, cmds = [obs["manipulator"]], []
    for t in range(6):
        obs, _, _, _, info = env.step({"manipulator": 0.7 * np.array([1.0, -0.5, 0.3, 0.0, 0.2, 0.0]), "base": np.full(3, 0.3)})
        manip.append(obs["manipulator"])
        cmds.append(info["joint_velocity_command"])
    manip = np.array(manip)
    new, _ = core.make_relabeller().relabel(manip, {"joint_velocity_command": np.array(cmds)})
    goal = {"target_pos": env.unwrapped.origin + manip[-1, 0:3].astype(float),
            "target_quat": matrix_to_quat(rotation_from_rot6(manip[-1, 3:9]))}
    obs, _ = env.reset(seed=5, options=goal)
    ref = [obs["manipulator"]]
    for a in cmds:
        obs, _, _, _, _ = env.step({"manipulator": a / 2.0, "base": np.full(3, 0.3)})
        ref.append(obs["manipulator"])
    ref = np.array(ref)
    sl = lay.slices["forecast_gradient"]
    assert np.abs(ref[:, sl] - manip[:, sl]).max() > 1e-3  # another goal, another slope
    np.testing.assert_allclose(new[:, sl], ref[:, sl], atol=2e-4)

    class Model:
        observation_space = env.observation_space
    assert model_env_kwargs(Model()) == {"observation": ["goal_joints", "bus", "forecast", "forecast_gradient"]}
    assert observation_options(41 + 6 + 3 + 6)["forecast_grad_obs"] is True
    env.close()
    with pytest.raises(ValueError, match="'forecast_gradient' needs 'goal_joints' and 'forecast'"):
        SpaceManipulatorEnv(backend="momentum", bus_obs=True, forecast_obs=True, forecast_grad_obs=True)
    with pytest.raises(ValueError, match="forecast_grad_obs must be True or False"):
        SpaceManipulatorEnv(backend="momentum", goal_joint_obs=True, forecast_obs=True, forecast_grad_obs=1)
