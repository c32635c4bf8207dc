"""The generalized-Jacobian baseline: its Jacobian against the momentum backend, the servo on a
free bus, singular configurations, collision avoidance, the evaluation command."""

import numpy as np
import pytest

from envs.space_manipulator import SpaceManipulatorEnv, model
from envs.space_manipulator.kinematics import quat_to_matrix, rotation_log
from envs.space_manipulator.momentum import MomentumBackend
from sb3_dacmp.experts import GeneralizedJacobianArmExpert, generalized_jacobian, gjm_prior


def test_generalized_jacobian_predicts_the_flange_twist_of_the_momentum_backend():
    rng = np.random.default_rng(0)
    for _ in range(5):
        be = MomentumBackend(1, engine="numpy", contacts=False)
        be.reset(0, model.HOME_JOINT_ANGLES + rng.normal(0, 0.4, 6))
        be.step(rng.normal(0, 0.5, (1, 6)), np.zeros((1, 3)))  # a turned bus (zero momentum kept)
        s0 = be.state()
        j = generalized_jacobian(s0["q"][0], quat_to_matrix(s0["bus_quat"][0]))
        qd = rng.normal(0, 1, 6) * 1e-4  # a small step: the twist is linear in qdot
        be.step(qd[None], np.zeros((1, 3)))
        s1 = be.state()
        twist = np.concatenate([(s1["ee_pos"][0] - s0["ee_pos"][0]) / 0.1, rotation_log(s1["ee_rot"][0] @ s0["ee_rot"][0].T) / 0.1])
        np.testing.assert_allclose(twist, j @ qd, rtol=0, atol=2e-3 * np.abs(j @ qd).max())
        # the fixed-base Jacobian misses the bus reaction by far more than that
        from envs.space_manipulator.kinematics import jacobian

        rot = quat_to_matrix(s0["bus_quat"][0])
        fixed = np.concatenate([rot @ jacobian(s0["q"][0])[:3], rot @ jacobian(s0["q"][0])[3:]]) @ qd
        assert np.abs(fixed - twist).max() > 10 * 2e-3 * np.abs(twist).max()


def test_servo_reaches_a_reachable_target_with_the_bus_free():
    env = SpaceManipulatorEnv(backend="momentum")
    arm = GeneralizedJacobianArmExpert(1)
    _, info = env.reset(seed=3)
    arm.reset(0, info)
    start = info["e_pos"]
    for _ in range(50):
        a = arm.act([info])["manipulator"][0]
        _, _, _, _, info = env.step({"manipulator": a, "base": np.zeros(3)})  # no bus torque: the bus floats
    assert start > 0.1 and info["e_pos"] < 0.01 and info["e_ori"] < 0.02
    assert np.abs(info["base_euler"]).max() > 0.005  # the bus did turn; the servo accounted for it


def test_singular_configuration_gives_finite_bounded_rates():
    arm = GeneralizedJacobianArmExpert(1)
    q = np.array([np.pi / 2, -np.pi / 2, 0.0, -np.pi / 2, 0.0, 0.0])  # elbow stretched, wrist 2 at 0: singular
    env = SpaceManipulatorEnv(backend="momentum")
    _, info = env.reset(seed=0, options={"joint_angles": q})
    j = generalized_jacobian(q, np.eye(3))
    assert np.linalg.svd(j, compute_uv=False)[-1] < 1e-3
    qdot, acted = arm.joint_rates(info)
    assert acted["singular"] and np.all(np.isfinite(qdot)) and np.abs(qdot).max() <= model.JOINT_VELOCITY_LIMIT + 1e-12


def test_collision_avoidance_keeps_pairs_apart():
    from envs.space_manipulator import collision
    from sb3_dacmp.shield import project_clearance

    arm = GeneralizedJacobianArmExpert(1, stop_distance=0.01)
    rng = np.random.default_rng(1)
    hits = 0
    for _ in range(30):
        q = model.HOME_JOINT_ANGLES + rng.normal(0, 0.8, 6)
        if collision.in_collision(q[None])[0]:
            continue
        clear0, grad0 = (x[0] for x in collision.clearance_jacobians(q[None]))
        qdot = rng.uniform(-2, 2, 6)
        out, acted = project_clearance(clear0, grad0, qdot, arm.stop_distance, arm.watch_distance)
        clear1 = collision.clearance_jacobians((q + 1e-3 * out)[None])[0][0]  # a short step along the result
        rate = (clear1 - clear0) / 1e-3
        # pairs no joint can move apart (a shoulder capsule turning about its own axis) are exempt
        near = (clear0 < arm.watch_distance) & (np.abs(grad0).max(1) > 1e-6)
        # every watched pair's clearance rate respects its bound (to first order)
        assert np.all(rate[near] >= (arm.stop_distance - clear0[near]) / 0.1 - 0.05)
        hits += acted
    assert hits > 0


def test_evaluate_command_reports_failure_causes(capsys):
    from sb3_dacmp.evaluate import evaluate_expert, main

    res = evaluate_expert(4, seed=0, n_envs=1, env_kwargs={"backend": "momentum"}, kind="gjm")
    assert sum(res["failure_causes"].values()) == 4 and res["config"]["policy"] == "GJM+PID"
    assert all(r["failure_cause"] in ("success", "collision", "bus_drift", "collision_avoid", "joint_limit", "singular", "slow")
               for r in res["per_episode"])
    assert main(["--expert", "gjm", "--episodes", "2", "--backend", "momentum", "--no-progress"]) == 0
    assert "GJM+PID over 2 episodes" in capsys.readouterr().out
    with pytest.raises(ValueError, match="kind must be one of"):
        evaluate_expert(1, kind="jacobian")
    assert gjm_prior(2).agents == ("manipulator", "base")


def test_batched_compiled_servo_equals_the_numpy_reference():
    """The expert's path (compiled momentum and clearance kernels, far pairs filtered by lower
    bounds, all envs at once) gives the joint rates and limit flags of the NumPy reference (every
    pair exact), over random episodes in which every limit acts."""
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv

    venv = SpaceManipulatorVecEnv(12)
    venv.seed(5)
    venv.reset()
    arm = GeneralizedJacobianArmExpert(12)
    infos = venv.reset_infos
    rng = np.random.default_rng(0)
    flags = {"singular": 0, "joint_limit": 0, "collision_avoid": 0}
    for _ in range(15):
        fast, fast_acted = arm.joint_rates_batch(infos)
        ref, ref_acted = arm.joint_rates_batch(infos, engine="numpy")
        np.testing.assert_allclose(fast, ref, atol=1e-7)
        for k in flags:
            np.testing.assert_array_equal(fast_acted[k], ref_acted[k])
            flags[k] += int(ref_acted[k].sum())
        one, one_acted = arm.joint_rates(infos[3])  # the one-env call is the batch of one
        np.testing.assert_allclose(one, fast[3], atol=1e-12)
        step = fast / model.JOINT_VELOCITY_LIMIT + rng.normal(0, 0.3, fast.shape)
        _, _, _, infos = venv.step([{"manipulator": np.clip(step[i], -1, 1), "base": np.zeros(3)} for i in range(12)])
    assert all(v > 0 for v in flags.values()), flags  # every limit acted somewhere, so each path was compared


def test_servo_steers_to_the_observed_target_not_the_hidden_true_one():
    """Under a target observation error the servo's rates depend on the observed target only."""
    env = SpaceManipulatorEnv(backend="momentum", target_pos_obs_error=0.15, target_ori_obs_error=0.3)
    _, info = env.reset(seed=1)
    expert = GeneralizedJacobianArmExpert(n_envs=1)
    rates, _ = expert.joint_rates(info)
    moved = dict(info, target_pos=info["target_pos"] + 0.3, target_quat=np.array([1.0, 0, 0, 0]))
    np.testing.assert_array_equal(expert.joint_rates(moved)[0], rates)  # the true target is not seen
    seen_elsewhere = dict(info, observed_target_pos=info["target_pos"], observed_target_quat=info["target_quat"])
    assert np.abs(expert.joint_rates(seen_elsewhere)[0] - rates).max() > 0.05
    env.close()
