"""Physics laws of the free-floating system, checked at the default physics step.

Momentum and the centre of mass are computed from link states and the model's inertias
(``momentum.py``), not read from PyBullet.
"""

import numpy as np
import pytest

from envs.space_manipulator import SpaceManipulatorEnv, model
from envs.space_manipulator.kinematics import rotation_angle, rotation_log, quat_to_matrix
from envs.space_manipulator.momentum import system_inertia, system_momentum
from envs.space_manipulator.robot import DEFAULT_PHYSICS_DT, SpaceRobotSim

from .conftest import COLLISION_FREE_SEEDS, random_commands

ZERO_BASE = np.zeros(3)


def momentum_of(sim):
    s = sim.link_states()
    return system_momentum(s["com"], s["rot"], s["lin_vel"], s["ang_vel"])


def run_random_episode(seed, physics_dt=DEFAULT_PHYSICS_DT, steps=50, stop_after=None):
    """Random joint-velocity commands, zero bus torque; per-step (c, |L|, bus quat, contacts)."""
    env = SpaceManipulatorEnv(physics_dt=physics_dt, episode_steps=steps)
    env.reset(seed=0)
    rows = []
    for t, a in enumerate(random_commands(seed, steps)):
        if stop_after is not None and t >= stop_after:
            a = np.zeros(6)
        _, _, _, _, info = env.step({"manipulator": a, "base": ZERO_BASE})
        c, p, l = momentum_of(env.sim)
        rows.append((c, np.linalg.norm(l), info["base_quat"], info["collision"], p))
    env.close()
    return rows


@pytest.mark.parametrize("seed", COLLISION_FREE_SEEDS)
def test_centre_of_mass_stays_and_angular_momentum_stays_small(seed):
    env = SpaceManipulatorEnv()
    env.reset(seed=0)
    c0, p0, l0 = momentum_of(env.sim)
    assert np.linalg.norm(l0) < 1e-12 and np.linalg.norm(p0) < 1e-12
    env.close()
    rows = run_random_episode(seed)
    assert not any(r[3] for r in rows), "command sequence collided: pick another seed"
    drift = max(np.linalg.norm(r[0] - c0) for r in rows)
    assert drift < 2e-3
    assert max(r[1] for r in rows) < 0.05  # a tenth of the 0.5 N m s the bus torque can give


def test_angular_momentum_error_shrinks_with_the_physics_step():
    seed = COLLISION_FREE_SEEDS[0]
    errors = [max(r[1] for r in run_random_episode(seed, dt)) for dt in (1 / 250, 1 / 500, 1 / 1000)]
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 0.5 * errors[0]


def test_bus_stops_rotating_when_the_arm_stops():
    rows = run_random_episode(COLLISION_FREE_SEEDS[1], steps=40, stop_after=25)
    assert not any(r[3] for r in rows)
    quats = [r[2] for r in rows]
    moved_while_arm_moved = rotation_angle(quat_to_matrix(quats[0]).T @ quat_to_matrix(quats[24]))
    assert moved_while_arm_moved > 1e-2  # the reaction really rotates the bus
    for a, b in zip(quats[26:], quats[27:]):
        assert rotation_angle(quat_to_matrix(a).T @ quat_to_matrix(b)) < 2e-4


def test_constant_bus_torque_rotates_by_tau_t2_over_2I():
    sim = SpaceRobotSim()
    sim.reset(model.HOME_JOINT_ANGLES)
    s = sim.link_states()
    inertia = system_inertia(s["com"], s["rot"])
    tau = np.array([0.0, 0.1, 0.0])
    steps = 50
    for _ in range(steps):
        sim.step(np.zeros(6), tau)
    t = steps * sim.control_dt
    rotvec = rotation_log(quat_to_matrix(sim.bus_state()[1]))
    expected = np.linalg.solve(inertia, tau) * t**2 / 2
    np.testing.assert_allclose(rotvec, expected, rtol=0.02, atol=2e-4)
    sim.close()


def test_bus_attitude_agrees_with_a_finer_physics_step():
    # The default step is 1 ms (1 kHz); compare it with 0.5 ms.
    seed = COLLISION_FREE_SEEDS[2]
    coarse = run_random_episode(seed)[-1][2]
    fine = run_random_episode(seed, physics_dt=5e-4)[-1][2]
    assert rotation_angle(quat_to_matrix(coarse).T @ quat_to_matrix(fine)) < 0.005


def test_kinematic_actuation_realises_the_commanded_displacement():
    env = SpaceManipulatorEnv()
    env.reset(seed=0)
    worst = 0.0
    for a in random_commands(COLLISION_FREE_SEEDS[0]):
        q0 = env.sim.joint_state()[0]
        _, _, _, _, info = env.step({"manipulator": a, "base": ZERO_BASE})
        moved = info["joint_angles"] - q0
        worst = max(worst, np.abs(moved - info["joint_velocity_command"] * 0.1).max())
        assert np.all(np.isfinite(info["joint_torques"]))
    assert worst < 1e-3
    env.close()


def test_ur5_torque_limits_make_the_heavy_joints_lag():
    env = SpaceManipulatorEnv(actuation="ur5")
    env.reset(seed=0)
    misses = []
    for a in random_commands(COLLISION_FREE_SEEDS[0], steps=20):
        q0 = env.sim.joint_state()[0]
        _, _, _, _, info = env.step({"manipulator": a, "base": ZERO_BASE})
        misses.append(np.abs(info["joint_angles"] - q0 - info["joint_velocity_command"] * 0.1))
        assert np.all(np.abs(info["joint_torques"]) <= np.array(model.UR5_EFFORT_LIMITS) + 1e-6)
    misses = np.array(misses)
    assert misses[:, :2].max() > 0.01  # shoulder joints miss by centiradians
    env.close()


@pytest.mark.parametrize("dt", [1 / 240, 0.1])
def test_pybullet_itself_holds_the_wrist_at_its_pi_stop(dt):
    """The paper's wrist ranges (+-pi, its Table 1) are in the URDF and PyBullet enforces them:
    a wrist motor at the UR5's 28 N m driven at -2 rad/s from -pi/2 stops at -pi, without the
    env's own kinematic clip, at a fine step and at one 0.1 s step per control step."""
    import pybullet as p

    cid = p.connect(p.DIRECT)
    try:
        p.setGravity(0, 0, 0, physicsClientId=cid)
        p.setTimeStep(dt, physicsClientId=cid)
        body = p.loadURDF(str(model.URDF_PATH), useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
        joints = {p.getJointInfo(body, j, physicsClientId=cid)[1].decode(): j for j in range(p.getNumJoints(body, physicsClientId=cid))}
        wrist = joints["wrist_1_joint"]
        assert p.getJointInfo(body, wrist, physicsClientId=cid)[8:10] == pytest.approx((-np.pi, np.pi))
        p.resetJointState(body, wrist, -np.pi / 2, physicsClientId=cid)
        for name, j in joints.items():
            if p.getJointInfo(body, j, physicsClientId=cid)[2] == p.JOINT_REVOLUTE:
                p.setJointMotorControl2(body, j, p.VELOCITY_CONTROL, targetVelocity=-2.0 if j == wrist else 0.0, force=28.0,
                                        physicsClientId=cid)
        qs = []
        for _ in range(int(round(3.0 / dt))):
            p.stepSimulation(physicsClientId=cid)
            qs.append(p.getJointState(body, wrist, physicsClientId=cid)[0])
        assert qs[-1] == pytest.approx(-np.pi, abs=2e-3)  # held at the stop after 3 s of pushing
        assert min(qs) > -np.pi - 0.05  # a transient overshoot of a few hundredths at most
    finally:
        p.disconnect(cid)
