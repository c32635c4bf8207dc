"""The trajectory-optimisation expert (issue 33): its symbolic model is the momentum backend's,
a reachable target gets a plan that meets the thresholds on the model, and a failed solve is
reported, never raised or NaN."""

import numpy as np
import pytest

from envs.space_manipulator import model, task
from envs.space_manipulator.kinematics import forward_kinematics, matrix_to_quat, quat_to_matrix
from envs.space_manipulator.momentum import MomentumBackend, momentum_matrices
from sb3_dacmp.experts import make_expert
from sb3_dacmp.experts import trajopt as T

SHORT = 15  # control steps of the test problems (the env's episode is 50): one solver build for the module


@pytest.fixture(scope="module")
def sym():
    return T.SymbolicModel()


def test_symbolic_momentum_equals_the_backends_model(sym):
    rng = np.random.default_rng(3)
    q = rng.uniform(-1, 1, (6, 6)) * model.JOINT_LIMITS
    for scale in (1.0, 0.7):
        i_ref, h_ref, extra = momentum_matrices(q, np.full(len(q), scale))
        fn = sym.momentum if scale == 1.0 else T.SymbolicModel(scale).momentum
        for k in range(len(q)):
            i_sys, h, c, p, r = (np.asarray(v) for v in fn(q[k]))
            np.testing.assert_allclose(i_sys, i_ref[k], rtol=0, atol=1e-12)
            np.testing.assert_allclose(h, h_ref[k], rtol=0, atol=1e-12)
            np.testing.assert_allclose(c.ravel(), extra["com"][k], rtol=0, atol=1e-14)
            np.testing.assert_allclose(p.ravel(), extra["ee_pos"][k], rtol=0, atol=1e-14)
            np.testing.assert_allclose(r, extra["ee_rot"][k], rtol=0, atol=1e-14)
    # the model moves with q: a check that could not fail would not tell these apart
    assert np.abs(i_ref[0] - i_ref[1]).max() > 1e-3


def test_symbolic_step_equals_the_backends_step(sym):
    rng = np.random.default_rng(4)
    be = MomentumBackend(1, engine="numpy", contacts=False)
    be.reset(0, np.array([0.3, -1.2, 1.4, -0.5, 0.8, 0.1]))
    st = be.get_state()
    x = np.concatenate([st["q"][0], st["quat"][0], st["L"][0]])
    for _ in range(8):
        u = np.concatenate([rng.uniform(-2, 2, 6), rng.uniform(-0.1, 0.1, 3)])
        be.step(u[None, :6], u[None, 6:])
        x = np.asarray(sym.step(x, u)).ravel()
        st = be.get_state()
        np.testing.assert_allclose(x, np.concatenate([st["q"][0], st["quat"][0], st["L"][0]]), rtol=0, atol=1e-12)
    assert np.linalg.norm(x[6:9]) > 1e-3  # the bus did turn


def _start_info(q0, target_pos, target_rot):
    """A reset info as the env gives it: the bus at rest at the origin, the arm at q0."""
    _, _, extra = momentum_matrices(q0[None], np.ones(1))
    return {"joint_angles": q0, "joint_velocities": np.zeros(6), "base_quat": np.array([0.0, 0, 0, 1]),
            "base_pos": np.zeros(3), "base_ang_vel": np.zeros(3),
            "observed_target_pos": target_pos, "observed_target_quat": matrix_to_quat(target_rot),
            "observed_target_pos_base": target_pos, "observed_target_quat_base": matrix_to_quat(target_rot)}


def test_state_from_info_recovers_the_backends_momentum():
    be = MomentumBackend(1)
    be.reset(0, model.HOME_JOINT_ANGLES)
    for k in range(5):
        be.step(np.full((1, 6), 0.4 * (-1) ** k), np.array([[0.1, -0.05, 0.02]]))
    s = be.state()
    info = {"joint_angles": s["q"][0], "joint_velocities": s["qdot"][0], "base_quat": s["bus_quat"][0],
            "base_pos": s["bus_pos"][0], "base_ang_vel": s["bus_ang_vel"][0]}
    x, com0 = T.state_from_info(info)
    st = be.get_state()
    np.testing.assert_allclose(x[10:], st["L"][0], atol=1e-12)
    np.testing.assert_allclose(com0, st["com0"][0], atol=1e-12)
    assert np.linalg.norm(st["L"][0]) > 1e-3


def test_reachable_target_gets_a_plan_meeting_the_thresholds_on_the_model():
    q0 = model.HOME_JOINT_ANGLES.copy()
    q_goal = q0 + np.array([0.35, -0.25, 0.3, 0.2, -0.3, 0.25])
    pos, rot = forward_kinematics(q_goal)  # arm base frame
    target_pos, target_rot = pos + np.array(model.MOUNT_POS), rot  # the bus frame at rest = inertial
    expert = T.TrajOptExpert(1, episode_steps=SHORT, goals=1)
    expert.reset(0, _start_info(q0, target_pos, target_rot))
    st = expert.status[0]
    assert st["status"] == "feasible", st
    # The model check, redone here from the executed plan: the last 10 steps within the thresholds.
    be = MomentumBackend(1)
    be.reset(0, q0)
    errs = []
    for u in expert.plans[0]:
        be.step(u[None, :6], u[None, 6:])
        s = be.state()
        e_pos, e_ori = task.pose_errors(s["ee_pos"][0], s["ee_rot"][0], target_pos, target_rot)
        e_att, _ = task.attitude_error(quat_to_matrix(s["bus_quat"][0]))
        errs.append((e_pos, e_ori, e_att))
    errs = np.array(errs)
    assert task.within_thresholds(*errs[-task.SUCCESS_HOLD_STEPS:].T).all(), errs[-task.SUCCESS_HOLD_STEPS:]
    assert not task.within_thresholds(*errs[0]), "the start already met the target: the test would prove nothing"
    # Its actions are the plan in the env's units, within the bounds.
    act = expert.act([_start_info(q0, target_pos, target_rot)])
    np.testing.assert_allclose(act["manipulator"][0], expert.plans[0][0, :6] / model.JOINT_VELOCITY_LIMIT)
    np.testing.assert_allclose(act["base"][0], expert.plans[0][0, 6:] / model.BUS_TORQUE_LIMIT)
    assert np.abs(expert.plans[0][:, :6]).max() <= model.JOINT_VELOCITY_LIMIT
    assert np.abs(expert.plans[0][:, 6:]).max() <= model.BUS_TORQUE_LIMIT


def test_unreachable_target_is_reported_not_raised():
    q0 = model.HOME_JOINT_ANGLES.copy()
    target_pos = np.array([3.0, 0.0, 2.0])  # 3 m away: out of the arm's reach
    expert = T.TrajOptExpert(1, episode_steps=SHORT, goals=1)
    expert.reset(0, _start_info(q0, target_pos, np.eye(3)))
    st = expert.status[0]
    assert st["status"] == "infeasible"
    assert st["model_check"]["success"] is False and st["model_check"]["e_pos"] > 1.0
    plan = expert.plans[0]
    assert plan.shape == (SHORT, 9) and np.all(np.isfinite(plan))


def test_config_round_trip_and_bad_arguments():
    expert = make_expert({"class": "sb3_dacmp.experts.trajopt.TrajOptExpert", "kwargs": {"replan_every": 5}}, n_envs=2)
    assert expert.replan_every == 5 and expert.n_envs == 2
    assert make_expert(expert.to_config(), 2).to_config() == expert.to_config()
    for kwargs, word in (({"replan_every": -1}, "replan_every"), ({"goals": 0}, "goals"), ({"margin": 1.5}, "margin"),
                         ({"clearance": -0.1}, "clearance"), ({"episode_steps": 80}, "episode_steps")):
        with pytest.raises(ValueError, match=word):
            T.TrajOptExpert(1, **kwargs)


def test_receding_horizon_resolves_from_the_measured_state():
    """Re-solved every 5 steps from the measured state of a plant whose bus is 20 % lighter than
    the model's: the re-plans happen and the final window still meets the thresholds."""
    q0 = model.HOME_JOINT_ANGLES.copy()
    q_goal = q0 + np.array([-0.3, 0.2, -0.25, 0.3, 0.25, -0.2])
    pos, rot = forward_kinematics(q_goal)
    target_pos, target_rot = pos + np.array(model.MOUNT_POS), rot
    be = MomentumBackend(1)
    be.reset(0, q0)
    be.set_bus_mass_scale(0, 0.8)

    def info():
        s = be.state()
        return {**_start_info(s["q"][0], target_pos, target_rot), "joint_velocities": s["qdot"][0],
                "base_quat": s["bus_quat"][0], "base_pos": s["bus_pos"][0], "base_ang_vel": s["bus_ang_vel"][0]}

    expert = T.TrajOptExpert(1, episode_steps=SHORT, goals=1, replan_every=5)
    expert.reset(0, info())
    errs = []
    for _ in range(SHORT):
        a = expert.act([info()])
        be.step(a["manipulator"] * model.JOINT_VELOCITY_LIMIT, a["base"] * model.BUS_TORQUE_LIMIT)
        s = be.state()
        e_pos, e_ori = task.pose_errors(s["ee_pos"][0], s["ee_rot"][0], target_pos, target_rot)
        errs.append((e_pos, e_ori, task.attitude_error(quat_to_matrix(s["bus_quat"][0]))[0]))
    assert expert.status[0]["replans"] == 2  # at steps 5 and 10
    assert task.within_thresholds(*np.array(errs)[-task.SUCCESS_HOLD_STEPS:].T).all()


def test_dualppo_trains_with_the_trajectory_optimiser_as_its_prior():
    """The teacher form: DualPPO's TESG executes the optimiser's plans (planned once per episode
    at reset) for both agents; the stored actions are the plans'."""
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from sb3_dacmp import DualPPO

    class Recording(T.TrajOptExpert):
        def _reset(self, env_index, info):
            super()._reset(env_index, info)
            self.first.setdefault(env_index, self.plans[env_index].copy())  # the first episode's plan

    venv = SpaceManipulatorVecEnv(2, episode_steps=SHORT)
    expert = Recording(2, episode_steps=SHORT, goals=1)
    expert.first = {}
    model = DualPPO("DualAgentPolicy", venv, n_steps=SHORT, batch_size=2 * SHORT, n_epochs=1, expert=expert, k_g=4,
                    guidance_p0=0.0, guidance_span=0.0, policy_kwargs=dict(net_arch=[16]), seed=0)  # p(k) = 0: the expert always
    _, callback = model._setup_learn(2 * SHORT, callback=None)
    assert model.collect_rollouts(model.env, callback, model.rollout_buffer, n_rollout_steps=SHORT)
    plans = np.stack([expert.first[0], expert.first[1]])  # (2 envs, SHORT steps, 9)
    arm = model.rollout_buffer["manipulator"].actions  # (SHORT, 2 envs, 6)
    np.testing.assert_allclose(arm, np.swapaxes(plans[:, :, :6], 0, 1) / model_limits()[0], atol=1e-6)
    np.testing.assert_allclose(model.rollout_buffer["base"].actions, np.swapaxes(plans[:, :, 6:], 0, 1) / model_limits()[1], atol=1e-6)
    assert all(s["planning_time"] > 0 for s in expert.status)


def model_limits():
    return model.JOINT_VELOCITY_LIMIT, model.BUS_TORQUE_LIMIT


def test_the_solver_cache_drops_the_least_recently_used_past_its_limit():
    from sb3_dacmp.experts.trajopt import SolverCache

    cache = SolverCache(2)
    cache.put((50,), "a")
    cache.put((47,), "b")
    assert cache.get((50,)) == "a"  # now the most recent
    cache.put((30,), "c")
    assert cache.keys() == [(50,), (30,)] and cache.get((47,)) is None and len(cache) == 2
    with pytest.raises(ValueError, match="limit must be an integer >= 1"):
        SolverCache(0)
