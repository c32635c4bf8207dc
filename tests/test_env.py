"""SpaceManipulator-v0: API conformance, info contents, determinism, bad input, rendering."""

import warnings

import gymnasium as gym
import numpy as np
import pytest

from envs.space_manipulator import SpaceManipulatorEnv, kinematics as K, model
from envs.space_manipulator.env import OBS_DIMS

INFO_KEYS = {
    "e_pos", "e_ori", "e_att", "base_quat", "is_success", "collision", "joint_angles",
    "target_pos", "target_quat", "target_pos_base", "target_quat_base", "base_euler",
    "joint_torques", "goal_joint_angles",
}


def zero_action():
    return {"manipulator": np.zeros(6), "base": np.zeros(3)}


def test_gymnasium_make_registers_on_import():
    env = gym.make("envs:SpaceManipulator-v0")
    obs, _ = env.reset(seed=0)
    assert obs["manipulator"].shape == (41,) and obs["base"].shape == (15,)
    env.close()


def test_gymnasium_and_sb3_env_checkers_pass():
    from gymnasium.utils.env_checker import check_env as gym_check
    from stable_baselines3.common.env_checker import check_env as sb3_check

    env = SpaceManipulatorEnv()
    gym_check(env, skip_render_check=True)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*[Aa]ction space.*")
        sb3_check(env, warn=True)
    env.close()


def test_spaces_and_info(env):
    assert env.action_space["manipulator"].shape == (6,) and env.action_space["base"].shape == (3,)
    obs, info = env.reset(seed=1)
    assert INFO_KEYS <= set(info)
    for _ in range(3):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert INFO_KEYS | {"rewards", "reward_terms"} <= set(info)
    assert reward == pytest.approx(info["rewards"]["manipulator"] + info["rewards"]["base"])
    for agent in ("manipulator", "base"):
        assert info["rewards"][agent] == pytest.approx(sum(info["reward_terms"][agent].values()))
    assert not terminated and not truncated
    # the observation holds what the docs say
    m, b = obs["manipulator"], obs["base"]
    assert m[27] == pytest.approx(info["e_pos"], abs=1e-6) and m[28] == pytest.approx(info["e_ori"], abs=1e-6)
    np.testing.assert_allclose(m[29:35], info["joint_angles"], atol=1e-6)
    np.testing.assert_allclose(b[0:6], K.rot6(K.quat_to_matrix(info["base_quat"])), atol=1e-6)
    np.testing.assert_allclose(b[12:15], info["bus_torque"], atol=1e-7)
    np.testing.assert_allclose(m[0:3] + env.origin, info["ee_pos"], atol=1e-6)
    # target in the bus frame is the inertial target seen from the rotated bus
    r_bus = K.quat_to_matrix(info["base_quat"])
    np.testing.assert_allclose(r_bus @ info["target_pos_base"] + info["base_pos"], info["target_pos"], atol=1e-9)


def test_truncation_after_episode_steps_and_metrics():
    env = SpaceManipulatorEnv(episode_steps=5)
    env.reset(seed=0)
    for t in range(5):
        _, _, terminated, truncated, info = env.step(zero_action())
        assert not terminated and truncated == (t == 4)
    assert set(info["episode_metrics"]) >= {"success", "ape", "aoe", "abae", "first_success_step"}
    with pytest.raises(RuntimeError, match="reset"):
        env.step(zero_action())
    env.close()


def test_sampled_targets_are_reachable_without_collision(env):
    for seed in range(5):
        _, info = env.reset(seed=seed)
        goal = info["goal_joint_angles"]
        pos, rot = K.forward_kinematics(goal)
        np.testing.assert_allclose(pos + env.origin, info["target_pos"], atol=1e-5)
        np.testing.assert_allclose(K.matrix_to_quat(rot), info["target_quat"], atol=1e-5)
        assert not env.sim.in_collision_at(goal)
        rel = info["target_pos"] - env.origin
        assert 0.25 <= np.linalg.norm(rel) <= 0.65 and rel[2] >= 0


def test_reset_accepts_a_given_target(env):
    # the paper's Fig. 6 target, given in the bus frame (= inertial frame at reset)
    pos, quat = np.array([0.002, -0.632, 0.997]), np.array([0.632, -0.083, 0.330, -0.696])
    quat = quat / np.linalg.norm(quat)
    _, info = env.reset(seed=0, options={"target_pos": pos, "target_quat": quat})
    np.testing.assert_allclose(info["target_pos"], pos)
    assert abs(abs(np.dot(info["target_quat"], quat)) - 1) < 1e-9


def test_same_seed_same_episode_and_two_envs_do_not_interfere():
    a, b = SpaceManipulatorEnv(), SpaceManipulatorEnv()
    rng = np.random.default_rng(3)
    actions = [{"manipulator": rng.uniform(-1, 1, 6), "base": rng.uniform(-1, 1, 3)} for _ in range(10)]
    oa, _ = a.reset(seed=7)
    ob, _ = b.reset(seed=7)
    for act in actions:  # interleaved stepping in one process
        oa, ra, *_ = a.step(act)
        ob, rb, *_ = b.step(act)
        assert ra == rb
        for k in oa:
            np.testing.assert_array_equal(oa[k], ob[k])
    o1, i1 = a.reset(seed=8)
    o2, i2 = a.reset(seed=9)
    assert not np.allclose(i1["target_pos"], i2["target_pos"])
    a.close()
    b.close()


@pytest.mark.parametrize(
    "action, match",
    [
        (np.zeros(9), "dict with keys"),
        ({"manipulator": np.zeros(6)}, "dict with keys"),
        ({"manipulator": np.zeros(5), "base": np.zeros(3)}, r"action\['manipulator'\] must have shape"),
        ({"manipulator": np.zeros(6), "base": [0, np.nan, 0]}, r"action\['base'\] must be finite"),
        ({"manipulator": np.full(6, 1.5), "base": np.zeros(3)}, r"\[-1, 1\]"),
        ({"manipulator": "fast", "base": np.zeros(3)}, r"action\['manipulator'\]"),
    ],
)
def test_bad_actions_are_rejected(env, action, match):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=match):
        env.step(action)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"warp_drive": 1.0}, "unknown keyword"),
        ({"obs_delay": 1.5}, r"obs_delay must be in \[0.0, 1.0\]"),
        ({"disturbance_torque": -1.0}, "disturbance_torque"),
        ({"arm_efficiency_loss": float("nan")}, "arm_efficiency_loss"),
        ({"base_mass_variation": -1.0}, "base_mass_variation"),
        ({"wheel_saturation": 0.5}, "wheel_capacity"),
        ({"target_ori_obs_error": 4.0}, "target_ori_obs_error"),
        ({"disturbance_step": 1.5}, "disturbance_step"),
        ({"episode_steps": 0}, "episode_steps"),
        ({"render_mode": "human"}, "render_mode"),
    ],
)
def test_bad_options_are_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        SpaceManipulatorEnv(**kwargs)


def test_bad_reset_options_are_rejected(env):
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"goal": [0, 0, 0]})
    with pytest.raises(ValueError, match="together"):
        env.reset(options={"target_pos": [0, -0.4, 1.0]})
    with pytest.raises(ValueError, match="unit quaternion"):
        env.reset(options={"target_pos": [0, -0.4, 1.0], "target_quat": [0, 0, 0, 2]})
    with pytest.raises(ValueError, match="joint ranges"):
        env.reset(options={"joint_angles": [0, 0, 0, 4.0, 0, 0]})
    mount = np.array([0.0, -0.4, 0.6])  # the arm mount at reset (model.MOUNT_POS)
    for far in ([10.0, 0.0, 0.0], mount + [0.0, 0.0, 0.7], mount + [0.1, 0.0, 0.0], mount + [0.4, 0.0, -0.1]):
        with pytest.raises(ValueError, match=r"outside the workspace: targets must be 0.25-0.65 m from the arm mount"):
            env.reset(options={"target_pos": far, "target_quat": [0, 0, 0, 1]})
    env.reset(options={"target_pos": mount + [0.0, 0.3, 0.4], "target_quat": [0, 0, 0, 1]})  # 0.5 m above: accepted


def test_joint_stop_limits_the_command_and_reports_it():
    q0 = model.HOME_JOINT_ANGLES.copy()
    q0[5] = np.pi - 0.05
    env = SpaceManipulatorEnv(initial_joint_angles=q0)
    env.reset(seed=0)
    _, _, _, _, info = env.step({"manipulator": np.array([0, 0, 0, 0, 0, 1.0]), "base": np.zeros(3)})
    assert info["joint_limited"][5] and not info["joint_limited"][:5].any()
    assert info["joint_angles"][5] == pytest.approx(np.pi, abs=1e-3)
    env.close()


@pytest.mark.parametrize("backend", ["pybullet", "momentum"])
def test_episode_metrics_count_the_steps_that_push_a_joint_stop(backend):
    q0 = model.HOME_JOINT_ANGLES.copy()
    q0[5] = np.pi - 0.25  # wrist 3: one 0.2 rad step (2 rad/s for 0.1 s) from its +pi stop, then 0.05
    push = {"manipulator": np.array([0, 0, 0, 0, 0, 1.0]), "base": np.zeros(3)}
    env = SpaceManipulatorEnv(initial_joint_angles=q0, episode_steps=10, backend=backend)
    for pushed_steps, at_end in ((7, 0.0), (10, 1.0)):
        env.reset(seed=0)
        for t in range(10):
            _, _, _, _, info = env.step(push if t < pushed_steps else zero_action())
        m = info["episode_metrics"]
        # the first push is free; every later push is cut by the stop; the commands of 0 are not
        assert (m["joint_stop_steps"], m["joint_stop_at_end"]) == (pushed_steps - 1, at_end)
    env.close()


def test_episode_metrics_refuse_joint_stop_flags_of_the_wrong_length():
    from envs.space_manipulator import task
    with pytest.raises(ValueError, match=r"joint_stop must hold one flag per step \(3\)"):
        task.episode_metrics([0.1] * 3, [0.1] * 3, [0.1] * 3, joint_stop=[True, False])
    m = task.episode_metrics([0.1] * 3, [0.1] * 3, [0.1] * 3, joint_stop=[True, False, True])
    assert (m["joint_stop_steps"], m["joint_stop_at_end"]) == (2.0, 1.0)
    agg = task.aggregate_metrics([m, {**m, "joint_stop_at_end": 0.0}])
    assert agg["joint_stop_end_rate"] == 0.5


def test_rgb_rendering_and_gif(tmp_path):
    from envs.space_manipulator.rendering import record_episode

    env = SpaceManipulatorEnv(render_mode="rgb_array", episode_steps=3, render_size=(64, 48))
    pan = {"manipulator": np.array([1.0, 0, 0, 0, 0, 0]), "base": np.zeros(3)}  # frames differ
    infos = record_episode(env, lambda obs, info: pan, tmp_path / "ep.gif", seed=0)
    frame = env.render()
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8 and frame.std() > 0
    assert len(infos) == 4 and (tmp_path / "ep.gif").stat().st_size > 0
    from PIL import Image

    assert Image.open(tmp_path / "ep.gif").n_frames == 4
    env.close()


def test_observation_bounds_are_declared_for_every_key(env):
    for k, n in OBS_DIMS.items():
        assert env.observation_space[k].shape == (n,)


@pytest.mark.parametrize("backend", ["momentum", "pybullet"])
def test_goal_joint_observation_is_the_offset_to_the_env_goal_at_every_step(backend):
    """goal_joint_obs=True appends q_goal - q (q_goal: info["goal_joint_angles"], the target's IK
    solution picked at reset) after the paper's 41 entries, which stay as they are."""
    plain = SpaceManipulatorEnv(backend=backend, episode_steps=5)
    env = SpaceManipulatorEnv(backend=backend, episode_steps=5, goal_joint_obs=True)
    assert env.observation_space["manipulator"].shape == (47,) and env.observation_space["base"].shape == (15,)
    obs, info = env.reset(seed=4)
    ref, _ = plain.reset(seed=4)
    goal = np.asarray(info["goal_joint_angles"])
    rng = np.random.default_rng(0)
    for t in range(5):
        np.testing.assert_allclose(obs["manipulator"][:41], ref["manipulator"], atol=1e-6)
        np.testing.assert_allclose(obs["manipulator"][41:], goal - obs["manipulator"][29:35], atol=1e-5)
        np.testing.assert_array_equal(obs["base"], ref["base"])
        a = {"manipulator": rng.uniform(-1, 1, 6), "base": rng.uniform(-1, 1, 3)}
        obs, *_ , info = env.step(a)
        ref, *_ = plain.step(a)
        np.testing.assert_array_equal(np.asarray(info["goal_joint_angles"]), goal)  # solved once, at reset
    assert np.abs(obs["manipulator"][41:] - (goal - np.asarray(info["joint_angles"]))).max() < 1e-5
    env.close()
    plain.close()


def _observed_goal(obs, info):
    """The goal configuration the manipulator observation holds (q_goal = (q_goal - q) + q)."""
    return obs["manipulator"][41:47].astype(float) + np.asarray(info["joint_angles"])


def test_goal_joint_observation_tracks_a_spinning_target():
    """Under target_spin the observed goal configuration reaches the target's pose at each step
    (the forward kinematics of q_goal is the turning target, in the mount frame), moves
    continuously, and the paper's 41 entries are those of the plain env with the same spin."""
    kw = dict(backend="momentum", episode_steps=12, target_spin=0.2)
    env, plain = SpaceManipulatorEnv(goal_joint_obs=True, **kw), SpaceManipulatorEnv(**kw)
    obs, info = env.reset(seed=3)
    ref, _ = plain.reset(seed=3)
    np.testing.assert_allclose(_observed_goal(obs, info), info["goal_joint_angles"], atol=1e-5)  # step 0: the reset goal
    rng = np.random.default_rng(1)
    prev, first_rot = _observed_goal(obs, info), K.quat_to_matrix(np.asarray(info["target_quat"]))
    for _ in range(12):
        a = {"manipulator": rng.uniform(-1, 1, 6), "base": rng.uniform(-1, 1, 3)}
        (obs, _, _, _, info), (ref, *_) = env.step(a), plain.step(a)
        np.testing.assert_allclose(obs["manipulator"][:41], ref["manipulator"], atol=1e-6)
        goal = _observed_goal(obs, info)
        pos, rot = K.forward_kinematics(goal)
        target_rot = K.quat_to_matrix(np.asarray(info["target_quat"]))
        np.testing.assert_allclose(pos, np.asarray(info["target_pos"]) - np.asarray(model.MOUNT_POS), atol=1e-4)
        np.testing.assert_allclose(rot, target_rot, atol=1e-4)
        assert np.abs(goal - prev).max() < 0.2  # the target turns 0.02 rad a step: no jump to another branch
        prev = goal
    assert K.rotation_angle(first_rot.T @ target_rot) > 0.2  # the target did turn (0.2 rad/s for 1.2 s)
    # the true target's reset goal in the info is unchanged, the observed one has moved
    assert np.abs(goal - np.asarray(info["goal_joint_angles"])).max() > 0.05
    env.close()
    plain.close()


def test_goal_joint_observation_follows_the_perceived_target_under_observation_errors():
    """With a target position observation error the observed goal configuration is that of the
    perceived target (it does not reveal the true one) until the error has faded, then the true
    target's."""
    kw = dict(backend="momentum", episode_steps=6, target_pos_obs_error=0.1, obs_error_steps=4)
    env = SpaceManipulatorEnv(goal_joint_obs=True, **kw)
    obs, info = env.reset(seed=5)
    true_pos = np.asarray(info["target_pos"]) - np.asarray(model.MOUNT_POS)
    perceived = obs["manipulator"][9:12].astype(float)  # the observed target position, mount frame
    assert np.linalg.norm(perceived - true_pos) > 0.09
    pos, _ = K.forward_kinematics(_observed_goal(obs, info))
    np.testing.assert_allclose(pos, perceived, atol=1e-4)
    zero = {"manipulator": np.zeros(6), "base": np.zeros(3)}
    for t in range(1, 7):
        obs, _, _, _, info = env.step(zero)
        pos, _ = K.forward_kinematics(_observed_goal(obs, info))
        np.testing.assert_allclose(pos, obs["manipulator"][9:12].astype(float), atol=1e-4)
        if t >= 4:  # the error is gone: the true target
            np.testing.assert_allclose(pos, true_pos, atol=1e-4)
    env.close()


def test_goal_joint_observation_refuses_non_booleans():
    with pytest.raises(ValueError, match="goal_joint_obs must be True or False"):
        SpaceManipulatorEnv(backend="momentum", goal_joint_obs="yes")


def test_observations_follow_the_one_layout_field_by_field():
    """The env builds each agent's vector in ``envs.space_manipulator.layout``'s order: every field
    read through the layout's slices equals the state it describes (from the infos)."""
    from scipy.spatial.transform import Rotation

    from envs.space_manipulator.kinematics import rot6
    from envs.space_manipulator.layout import layouts
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv

    venv = SpaceManipulatorVecEnv(2, goal_joint_obs=True)
    venv.seed(3)
    venv.reset()
    act = [{"manipulator": np.full(6, 0.3, np.float32), "base": np.array([0.5, -0.2, 0.1], np.float32)}] * 2
    obs, _, _, infos = venv.step(act)
    lay = layouts(goal_joint_obs=True)
    assert {a: lay[a].dim for a in lay} == {a: obs[a].shape[1] for a in obs}
    for i, info in enumerate(infos):
        m = {f.name: obs["manipulator"][i, s] for f, s in zip(lay["manipulator"], lay["manipulator"].slices.values())}
        b = {f.name: obs["base"][i, s] for f, s in zip(lay["base"], lay["base"].slices.values())}
        q = np.asarray(info["joint_angles"])
        np.testing.assert_allclose(m["q"], q, atol=1e-6)
        np.testing.assert_allclose(m["qdot"], info["joint_velocities"], atol=1e-5)
        np.testing.assert_allclose(m["e_pos"], [info["e_pos"]], atol=1e-6)
        np.testing.assert_allclose(m["e_ori"], [info["e_ori"]], atol=1e-6)
        np.testing.assert_allclose(m["delta_pos"], m["target_pos"] - m["ee_pos"], atol=1e-6)
        ee_rot = Rotation.from_quat(info["ee_quat"]).as_matrix()
        np.testing.assert_allclose(m["ee_rot6"], rot6(ee_rot[None])[0], atol=1e-5)
        np.testing.assert_allclose(m["goal_joints"], np.asarray(info["goal_joint_angles"]) - q, atol=1e-5)
        np.testing.assert_allclose(b["q_123"], q[:3], atol=1e-6)
        np.testing.assert_allclose(b["qdot_123"], m["qdot"][:3], atol=1e-6)
        np.testing.assert_allclose(b["torque_prev"], [0.05, -0.02, 0.01], atol=1e-6)
        bus_rot = Rotation.from_quat(info["base_quat"]).as_matrix()
        np.testing.assert_allclose(b["bus_rot6"], rot6(bus_rot[None])[0], atol=1e-5)


def test_bus_obs_appends_the_bus_state_and_evaluation_infers_the_options():
    from scipy.spatial.transform import Rotation

    from envs.space_manipulator.layout import manipulator_layout, observation_options
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from sb3_dacmp.evaluate import model_env_kwargs

    for goal in (False, True):
        venv = SpaceManipulatorVecEnv(2, goal_joint_obs=goal, bus_obs=True)
        venv.seed(1)
        venv.reset()
        obs = None
        for _ in range(3):
            obs, _, _, infos = venv.step([{"manipulator": np.full(6, 0.8, np.float32), "base": np.zeros(3, np.float32)}] * 2)
        lay = manipulator_layout(goal, True)
        assert obs["manipulator"].shape == (2, lay.dim) == (2, 41 + 6 * goal + 7)
        for i, info in enumerate(infos):
            row = obs["manipulator"][i]
            np.testing.assert_allclose(row[lay.slices["bus_euler"]], info["base_euler"], atol=1e-6)
            np.testing.assert_allclose(row[lay.slices["e_att"]], [info["e_att"]], atol=1e-6)
            omega = Rotation.from_quat(info["base_quat"]).as_matrix().T @ np.asarray(info["base_ang_vel"])
            np.testing.assert_allclose(row[lay.slices["bus_ang_vel"]], omega, atol=1e-6)
            assert np.abs(omega).max() > 1e-4  # the arm's motion turns the bus: the check sees values, not zeros
        # the relabeller takes these observations (the bus state kept as recorded)
        assert venv.relabeller.obs_dim == lay.dim

        class Model:
            observation_space = venv.observation_space
        assert model_env_kwargs(Model()) == {"observation": ["goal_joints", "bus"] if goal else ["bus"]}
        with pytest.raises(ValueError, match="bus_obs"):
            model_env_kwargs(Model(), {"bus_obs": False})
    assert observation_options(41) == {"goal_joint_obs": False, "bus_obs": False, "coupling_obs": False, "forecast_obs": False,
                                       "forecast_grad_obs": False}
    with pytest.raises(ValueError, match="no observation layout"):
        observation_options(49)


@pytest.mark.parametrize("backend", ["pybullet", "momentum"])
def test_coupling_obs_predicts_the_bus_rate_the_arm_makes(backend):
    """With zero momentum (no bus torque, an arm starting at rest) the bus angular velocity is the
    observed coupling term times the observed joint rates: checked against the backend's own bus
    rate — on PyBullet an independent simulation of the multibody, not the momentum model."""
    from scipy.spatial.transform import Rotation

    from envs.space_manipulator.layout import manipulator_layout
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv

    venv = SpaceManipulatorVecEnv(2, backend=backend, goal_joint_obs=True, bus_obs=True, coupling_obs=True)
    venv.seed(3)
    venv.reset()
    lay = manipulator_layout(True, True, True)
    rng = np.random.default_rng(0)
    checked = 0
    for _ in range(4):
        cmd = rng.uniform(-0.8, 0.8, (2, 6)).astype(np.float32)
        obs, _, _, infos = venv.step([{"manipulator": cmd[i], "base": np.zeros(3, np.float32)} for i in range(2)])
        assert obs["manipulator"].shape == (2, lay.dim) == (2, 41 + 6 + 7 + 18)
        for i, info in enumerate(infos):
            row = obs["manipulator"][i].astype(float)
            g = row[lay.slices["bus_coupling"]].reshape(3, 6)
            omega = Rotation.from_quat(info["base_quat"]).as_matrix().T @ np.asarray(info["base_ang_vel"])
            predicted = g @ row[lay.slices["qdot"]]
            assert np.abs(omega).max() > 1e-3  # the bus turns: the comparison is of values, not zeros
            # within 1 % of the rate's size (PyBullet's multibody drifts from zero momentum by ~0.1 %)
            assert np.linalg.norm(predicted - omega) <= 0.01 * np.linalg.norm(omega), (predicted, omega)
            checked += 1
    assert checked == 8


def test_coupling_obs_is_the_momentum_models_coupling_and_evaluation_infers_it():
    """The observed entries equal -I⁻¹H from ``momentum.bus_coupling`` at the observed joint
    angles (the compiled kernel against the NumPy model); a model's 72-D observation implies the
    option; the relabeller keeps the entries as recorded; a bad value is refused."""
    from envs.space_manipulator import kernels, momentum
    from envs.space_manipulator.layout import manipulator_layout, observation_options
    from envs.space_manipulator.relabel import HindsightRelabeller
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from sb3_dacmp.evaluate import model_env_kwargs

    q = np.random.default_rng(1).uniform(-3, 3, (16, 6))
    out = np.empty((16, 3, 6))
    kernels.bus_coupling(q, out)
    np.testing.assert_allclose(out, momentum.bus_coupling(q), rtol=0, atol=1e-12)
    # L = I w + H qdot = 0 for w = G qdot (the defining property, on the NumPy model)
    i_sys, h, _ = momentum.momentum_matrices(q, np.ones(16))
    qdot = np.random.default_rng(2).normal(size=(16, 6))
    w = np.einsum("bij,bj->bi", out, qdot)
    np.testing.assert_allclose(np.einsum("bij,bj->bi", i_sys, w) + np.einsum("bij,bj->bi", h, qdot), 0, atol=1e-12)

    venv = SpaceManipulatorVecEnv(3, coupling_obs=True)
    venv.seed(0)
    obs = venv.reset()
    lay = manipulator_layout(False, False, True)
    assert obs["manipulator"].shape == (3, 41 + 18)
    for _ in range(2):
        obs, _, _, _ = venv.step([{"manipulator": np.full(6, 0.5, np.float32), "base": np.zeros(3, np.float32)}] * 3)
    qs = obs["manipulator"][:, lay.slices["q"]].astype(float)
    np.testing.assert_allclose(obs["manipulator"][:, lay.slices["bus_coupling"]], momentum.bus_coupling(qs).reshape(3, 18),
                               atol=1e-5)
    assert venv.relabeller.obs_dim == lay.dim and venv.relabeller.coupling_obs

    class Model:
        observation_space = venv.observation_space
    assert model_env_kwargs(Model()) == {"observation": ["coupling"]}
    with pytest.raises(ValueError, match="coupling_obs"):
        model_env_kwargs(Model(), {"coupling_obs": False})
    assert observation_options(41 + 6 + 7 + 18) == {"goal_joint_obs": True, "bus_obs": True, "coupling_obs": True,
                                                    "forecast_obs": False, "forecast_grad_obs": False}
    with pytest.raises(ValueError, match="coupling_obs must be True or False"):
        SpaceManipulatorVecEnv(1, coupling_obs="yes")
    with pytest.raises(ValueError, match="coupling_obs must be True or False"):
        HindsightRelabeller(coupling_obs=1)


def test_bus_obs_changes_what_the_arm_observes_not_the_episode():
    """The same seed and actions give the same episode with and without bus_obs: the paper's 41
    entries, the base's observation, the rewards and the errors (so evaluations of the two pair
    episode by episode, sb3_dacmp.analysis.paired)."""
    plain = SpaceManipulatorEnv(backend="momentum", episode_steps=6)
    env = SpaceManipulatorEnv(backend="momentum", episode_steps=6, bus_obs=True)
    obs, info = env.reset(seed=5)
    ref, ref_info = plain.reset(seed=5)
    rng = np.random.default_rng(2)
    for _ in range(6):
        np.testing.assert_array_equal(obs["manipulator"][:41], ref["manipulator"])
        np.testing.assert_array_equal(obs["base"], ref["base"])
        assert info["e_pos"] == ref_info["e_pos"] and info["e_att"] == ref_info["e_att"]
        a = {"manipulator": rng.uniform(-1, 1, 6), "base": rng.uniform(-1, 1, 3)}
        obs, r, *_, info = env.step(a)
        ref, r_ref, *_, ref_info = plain.step(a)
        assert r == r_ref and info["rewards"] == ref_info["rewards"]
    env.close()
    plain.close()


def test_one_observation_config_builds_the_same_env_as_its_legacy_keywords():
    from envs.space_manipulator.layout import OBSERVATION_GROUPS, ObservationConfig, observation_of
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv

    cfg = ObservationConfig.parse("forecast, goal_joints,bus")  # any order: kept in the groups' order
    assert cfg.groups == ("goal_joints", "bus", "forecast") and str(cfg) == "goal_joints,bus,forecast"
    assert ObservationConfig.from_flags(**cfg.flags()) == cfg and str(ObservationConfig.parse(None)) == "paper"
    new, old = SpaceManipulatorVecEnv(2, observation=["goal_joints", "bus", "forecast"]), \
        SpaceManipulatorVecEnv(2, goal_joint_obs=True, bus_obs=True, forecast_obs=True)
    for env in (new, old):
        env.seed(5)
    a, b = new.reset(), old.reset()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])
    assert new.model_options["observation"] == old.model_options["observation"] == ["goal_joints", "bus", "forecast"]
    assert observation_of(a["manipulator"].shape[1], a["base"].shape[1]) == cfg  # how an older model is read
    # every group has its own length, so every config is read back from its spaces
    for name in OBSERVATION_GROUPS:
        groups = {"forecast_gradient": ["goal_joints", "forecast", "forecast_gradient"]}.get(name, [name])
        one = ObservationConfig.parse(groups)
        dims = {a: lay.dim for a, lay in one.layouts().items()}
        assert observation_of(dims["manipulator"], dims["base"]) == one
    with pytest.raises(ValueError, match=r"groups \['bus_state'\] are unknown"):
        SpaceManipulatorVecEnv(1, observation=["bus_state"])
    with pytest.raises(ValueError, match="describe different observations"):
        SpaceManipulatorVecEnv(1, observation=["bus"], goal_joint_obs=True)
    with pytest.raises(ValueError, match="observation must be None, 'paper'"):
        SpaceManipulatorVecEnv(1, observation=3)
    assert SpaceManipulatorVecEnv(1, observation=["bus"], bus_obs=True).model_options["observation"] == ["bus"]  # agreeing: fine
