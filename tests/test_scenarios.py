"""Each robustness scenario (paper, section 4.4) does what its keyword documents."""

import numpy as np
import pytest

from envs.space_manipulator import SpaceManipulatorEnv, model
from envs.space_manipulator.kinematics import quat_to_matrix, rotation_angle
from envs.space_manipulator.momentum import system_momentum

HOLD = {"manipulator": np.zeros(6), "base": np.zeros(3)}


@pytest.fixture(params=["pybullet", "momentum"])
def backend(request):
    return request.param


def make(backend="pybullet", **kw):
    env = SpaceManipulatorEnv(backend=backend, **kw)
    obs, info = env.reset(seed=0)
    return env, obs, info


def angular_momentum(env):
    if env.backend_name == "momentum":
        return np.linalg.norm(env.core.backend.L[0])
    s = env.sim.link_states()
    return np.linalg.norm(system_momentum(s["com"], s["rot"], s["lin_vel"], s["ang_vel"])[2])


def test_target_spin_rotates_the_target_at_the_given_rate(backend):
    env, _, info0 = make(backend, target_spin=0.2)
    for _ in range(10):
        _, _, _, _, info = env.step(HOLD)
    angle = rotation_angle(quat_to_matrix(info0["target_quat"]).T @ quat_to_matrix(info["target_quat"]))
    assert angle == pytest.approx(0.2 * 1.0, abs=1e-9)
    np.testing.assert_allclose(info["target_pos"], info0["target_pos"])


def test_default_disturbance_is_one_control_step_and_turns_a_free_bus_by_the_impulse(backend):
    """10 N m for one 0.1 s step: 1 N m s. With the arm at rest the free bus then turns at
    about L / I (the system inertia about the axis), so after 4.9 s by about 4.9 L / I."""
    from envs.space_manipulator.momentum import momentum_matrices

    env, _, info0 = make(backend, disturbance_torque=10.0)
    for _ in range(50):
        _, _, _, _, info = env.step(HOLD)
    assert angular_momentum(env) == pytest.approx(1.0, rel=0.01)
    i_sys = momentum_matrices(np.asarray(info0["joint_angles"])[None], np.ones(1))[0][0]
    axis = env.core.sc.disturbance_dir[0]
    expected = 1.0 / (axis @ i_sys @ axis) * 4.95  # the pulse's midpoint to the end of the episode
    angle = rotation_angle(quat_to_matrix(info["base_quat"]))
    assert angle == pytest.approx(expected, rel=0.1)


def test_disturbance_is_an_impulse_of_magnitude_times_duration(backend):
    env, _, _ = make(backend, disturbance_torque=10.0, disturbance_duration=0.0155, disturbance_step=2)
    for t in range(4):
        env.step(HOLD)
        l = angular_momentum(env)
        if t < 2:
            assert l < 1e-9
    assert l == pytest.approx(10.0 * 0.0155, rel=0.01)


def test_observation_delay_gives_the_preceding_steps_observation_not_a_chain(backend):
    move = {"manipulator": np.full(6, 0.3), "base": np.zeros(3)}
    ref, _, _ = make(backend)
    fresh = [ref.step(move)[0]["manipulator"] for _ in range(4)]
    env, _, _ = make(backend, obs_delay=1.0)
    delayed = [env.step(move)[0]["manipulator"] for _ in range(4)]
    np.testing.assert_array_equal(delayed[0], fresh[0])  # delays start at the second step
    for t in range(1, 4):  # each step one step stale: the observation moves on, it is not frozen
        np.testing.assert_allclose(delayed[t], fresh[t - 1], rtol=0, atol=1e-6)
    assert np.abs(delayed[3] - delayed[1]).max() > 0.01


def test_observation_delay_delays_the_measurements_in_info_too(backend):
    """What the priors read (info's measurements) is delayed with the observation, so a baseline
    evaluated under obs_delay meets the delay; errors and metrics stay this step's."""
    from envs.space_manipulator.core import MEASURED_KEYS

    move = {"manipulator": np.full(6, 0.5), "base": np.full(3, 0.5)}
    fresh_env, _, _ = make(backend)
    env, _, _ = make(backend, obs_delay=1.0)
    fresh = [fresh_env.step(move)[4] for _ in range(4)]
    delayed = [env.step(move)[4] for _ in range(4)]
    for k in MEASURED_KEYS:
        np.testing.assert_array_equal(delayed[0][k], fresh[0][k])  # delays start at the second step
        for t in (1, 2, 3):
            np.testing.assert_allclose(delayed[t][k], fresh[t - 1][k], rtol=0, atol=1e-9, err_msg=k)
    for t in (1, 2, 3):
        assert delayed[t]["e_pos"] == pytest.approx(fresh[t]["e_pos"], abs=1e-9)
        np.testing.assert_allclose(delayed[t]["target_pos"], fresh[t]["target_pos"])
    assert np.abs(delayed[3]["joint_angles"] - delayed[1]["joint_angles"]).max() > 0.01
    assert np.abs(delayed[3]["base_euler"] - delayed[1]["base_euler"]).max() > 1e-4


def test_delays_leave_the_episodes_targets_those_of_the_nominal_env(backend):
    """A delay sweep compares like with like: the delays draw from a side stream, so with the same
    seed the env runs the nominal env's targets episode after episode (they used to draw from the
    episode's own stream and shifted every later target), and the same delays again."""
    def targets_and_obs(**kw):
        env = SpaceManipulatorEnv(backend=backend, episode_steps=6, **kw)
        _, info = env.reset(seed=3)
        out, obs_seen = [], []
        for _ in range(3):
            out.append(np.r_[info["target_pos"], info["target_quat"]])
            for _ in range(6):
                obs, _, _, trunc, info = env.step({"manipulator": np.full(6, 0.5), "base": np.zeros(3)})
                obs_seen.append(obs["manipulator"].copy())
            _, info = env.reset()
        return np.array(out), np.array(obs_seen)

    nominal, obs_nominal = targets_and_obs()
    delayed, obs_delayed = targets_and_obs(obs_delay=0.5, action_delay=0.5)
    again, obs_again = targets_and_obs(obs_delay=0.5, action_delay=0.5)
    np.testing.assert_array_equal(delayed, nominal)
    assert np.abs(obs_delayed - obs_nominal).max() > 1e-3  # the delays did act
    np.testing.assert_array_equal(obs_again, obs_delayed)


def test_action_delay_executes_the_action_sent_at_the_preceding_step(backend):
    env, _, _ = make(backend, action_delay=1.0)
    sent = [0.5, -0.5, 0.25, -0.25]
    commands = []
    for a in sent:
        _, _, _, _, info = env.step({"manipulator": np.full(6, a), "base": np.zeros(3)})
        commands.append(info["joint_velocity_command"][0] / model.JOINT_VELOCITY_LIMIT)
    np.testing.assert_allclose(commands, [0.5, 0.5, -0.5, 0.25])  # one step stale, never a chain


def test_efficiency_losses_scale_joint_velocities_and_bus_torque(backend):
    env, _, _ = make(backend, arm_efficiency_loss=0.5, base_efficiency_loss=0.25)
    _, _, _, _, info = env.step({"manipulator": np.full(6, 0.5), "base": np.ones(3)})
    np.testing.assert_allclose(info["joint_velocity_command"], np.full(6, 0.5))
    np.testing.assert_allclose(info["joint_velocities"], np.full(6, 0.5), atol=1e-3)
    np.testing.assert_allclose(info["bus_torque"], np.full(3, 0.075))


def test_saturated_reaction_wheels_cannot_push_further(backend):
    env, _, info = make(backend, wheel_capacity=3.0, wheel_saturation=1.0)
    h = info["wheel_momentum"]
    np.testing.assert_allclose(np.abs(h), 3.0)
    # a torque tau changes h by -tau dt: the sign of -h would push |h| beyond capacity
    _, _, _, _, info = env.step({"manipulator": np.zeros(6), "base": -np.sign(h)})
    np.testing.assert_allclose(info["bus_torque"], 0.0)
    _, _, _, _, info = env.step({"manipulator": np.zeros(6), "base": np.sign(h)})
    np.testing.assert_allclose(info["bus_torque"], 0.1 * np.sign(h))
    np.testing.assert_allclose(np.abs(info["wheel_momentum"]), 3.0 - 0.01)


def test_budget_wheels_allow_the_remaining_capacity_in_either_direction(backend):
    """The paper's reading of saturation: at 85 % of 3 N m s, 0.45 N m s remain, either way."""
    for sign in (1.0, -1.0):
        env, _, _ = make(backend, wheel_capacity=3.0, wheel_saturation=0.85, wheel_model="budget")
        delivered = 0.0
        for _ in range(50):  # full torque one way: 0.1 N m x 5 s = 0.5 N m s asked for
            _, _, _, _, info = env.step({"manipulator": np.zeros(6), "base": np.full(3, sign)})
            delivered += info["bus_torque"][0] * 0.1
        assert delivered == pytest.approx(sign * 0.45, rel=1e-9)
    env, _, _ = make(backend, wheel_capacity=3.0, wheel_saturation=1.0, wheel_model="budget")
    _, _, _, _, info = env.step({"manipulator": np.zeros(6), "base": np.ones(3)})
    np.testing.assert_allclose(info["bus_torque"], 0.0)  # fully saturated: no authority at all
    with pytest.raises(ValueError, match="wheel_model must be"):
        SpaceManipulatorEnv(wheel_capacity=3.0, wheel_model="ideal")


def test_base_observation_holds_the_commanded_torque_under_faults(backend):
    env, _, _ = make(backend, base_efficiency_loss=0.5)
    obs, _, _, _, info = env.step({"manipulator": np.zeros(6), "base": np.ones(3)})
    np.testing.assert_allclose(info["bus_torque"], 0.05)  # delivered
    np.testing.assert_allclose(obs["base"][-3:], 0.1, rtol=1e-6)  # commanded: the agent's own history


def test_bus_mass_variation_scales_mass_and_inertia():
    env, _, _ = make(base_mass_variation=-0.5)
    mass, diag, _, _ = env.sim.dynamics_info(-1)
    assert mass == pytest.approx(50.0)
    np.testing.assert_allclose(diag, np.array(model.BUS_INERTIA) * 0.5)
    light = []
    for env_kw in ({"base_mass_variation": -0.5}, {}):
        env, _, _ = make(**env_kw)
        for _ in range(5):
            _, _, _, _, info = env.step({"manipulator": np.array([1.0, 0, 0, 0, 0, 0]), "base": np.zeros(3)})
        light.append(info["e_att"])
    assert light[0] > 1.5 * light[1]  # a lighter bus rotates more under the same arm motion


@pytest.mark.parametrize("kind", ["pos", "ori"])
def test_target_observation_error_decays_to_zero_at_step_30(kind, backend):
    kw = {"target_pos_obs_error": 0.2} if kind == "pos" else {"target_ori_obs_error": 0.3}
    env, obs, info = make(backend, **kw)
    true_target = info["target_pos"] - env.origin

    def seen_error(o, i):
        if kind == "pos":
            return np.linalg.norm(o["manipulator"][9:12] - (i["target_pos"] - env.origin))
        return abs(o["manipulator"][28] - i["e_ori"])

    assert seen_error(obs, info) == pytest.approx(0.2, abs=1e-6) if kind == "pos" else seen_error(obs, info) > 0
    errs = []
    for _ in range(30):
        obs, _, _, _, info = env.step(HOLD)
        errs.append(seen_error(obs, info))
    if kind == "pos":
        assert errs[14] == pytest.approx(0.2 * (1 - 15 / 30), abs=1e-6)
    assert errs[-1] == pytest.approx(0.0, abs=1e-6)
    np.testing.assert_allclose(info["target_pos"] - env.origin, true_target)  # truth untouched


def test_the_observed_goal_configuration_follows_a_spinning_target_and_is_the_goal_otherwise():
    still = SpaceManipulatorEnv(backend="momentum", goal_joint_obs=True)
    _, info = still.reset(seed=4)
    np.testing.assert_array_equal(info["observed_goal_joint_angles"], info["goal_joint_angles"])
    spin = SpaceManipulatorEnv(backend="momentum", goal_joint_obs=True, target_spin=0.2)
    _, info0 = spin.reset(seed=4)
    np.testing.assert_allclose(info0["observed_goal_joint_angles"], info0["goal_joint_angles"], atol=1e-9)
    for _ in range(20):
        _, _, _, _, info = spin.step(HOLD)
    np.testing.assert_array_equal(info["goal_joint_angles"], info0["goal_joint_angles"])  # the reset solution stays
    moved = np.abs(info["observed_goal_joint_angles"] - info0["goal_joint_angles"]).max()
    assert moved > 0.05, moved  # 0.4 rad of target rotation moves the observed goal
    # and it is the goal configuration the arm observes (q_goal - q, the first 6 entries after the 41)
    obs = spin.core.obs["manipulator"][0]
    np.testing.assert_allclose(obs[41:47], info["observed_goal_joint_angles"] - info["joint_angles"], atol=1e-5)
