"""Contacts: the momentum backend's one-sided kinematic stops against PyBullet's contacts, the
exact clearance geometry they rest on, and frame-sensitive physics laws in both backends."""

import numpy as np
import pytest

from envs.space_manipulator import SpaceManipulatorEnv, collision, contact, model
from envs.space_manipulator.kinematics import quat_to_matrix, rotation_angle, rotation_log
from envs.space_manipulator.momentum import MomentumBackend, system_inertia, system_momentum
from envs.space_manipulator.robot import SpaceRobotSim

from .test_batched import _link_states

ZERO = np.zeros(3)
PUSH = np.array([0.0, 1.0, -1.0, 0.0, 0.0, 0.0])  # drives the upper arm onto the bus top


def _side_by_side(actions, seed=0, options=None):
    """Per step: largest joint difference, bus attitude difference, and both contact flags."""
    envs = {b: SpaceManipulatorEnv(backend=b) for b in ("pybullet", "momentum")}
    for e in envs.values():
        e.reset(seed=seed, options=options)
    rows = []
    for a in actions:
        act = {"manipulator": a, "base": ZERO}
        i_pb = envs["pybullet"].step(act)[-1]
        i_mm = envs["momentum"].step(act)[-1]
        dq = np.abs(i_pb["joint_angles"] - i_mm["joint_angles"]).max()
        da = rotation_angle(quat_to_matrix(i_pb["base_quat"]).T @ quat_to_matrix(i_mm["base_quat"]))
        rows.append((dq, da, i_pb["collision"], i_mm["collision"], i_pb["joint_angles"][1], i_mm["joint_angles"][1]))
    for e in envs.values():
        e.close()
    return np.array(rows, float)


def test_arm_pressed_onto_the_bus_stops_there_in_both_backends():
    # The case: 20 steps pushing the shoulder-lift joint into the bus, then 10 at rest.
    rows = _side_by_side([PUSH] * 20 + [np.zeros(6)] * 10)
    assert rows[:, 2].sum() >= 15  # PyBullet really holds the arm against the bus
    assert abs(rows[-1, 4] - 0.19) < 0.01  # PyBullet's stop (issue measurement)
    assert abs(rows[-1, 5] - rows[-1, 4]) < 0.01  # the momentum backend stops at the same angle
    assert rows[:, 0].max() < 0.1  # joints (floor 0.1 rad)
    assert rows[:, 1].max() < 0.01  # bus attitude (floor 0.01 rad); 0.071 without contacts
    assert (rows[:, 2] == rows[:, 3]).mean() >= 0.95


def test_without_contacts_the_arm_passes_through_the_bus():
    """The control: the old model (contacts=False) drives the joint through the bus."""
    b = MomentumBackend(1, contacts=False)
    b.reset(0, model.HOME_JOINT_ANGLES)
    for _ in range(20):
        b.step(model.JOINT_VELOCITY_LIMIT * PUSH[None], np.zeros((1, 3)))
    assert b.q[0, 1] > 2.0


def test_random_colliding_episodes_agree_with_pybullet():
    """Random commands held for 5 steps (half a second), 12 episodes of which most touch the
    bus or the arm itself. Measured over 40 such episodes (README): flags agree on 98.3 % of
    steps, joints within 0.1 rad on 69.9 %, attitude within 0.01 rad on 93.3 % (without
    contacts: 84.6 %, 54.8 %, 66.4 %). Multi-contact episodes diverge: where a wrist link hits,
    which wrist joint gives way depends on details (compliance, inertia) the kinematic stop
    does not have, and after that the two runs are different episodes."""
    rows = []
    for seed in range(12):
        rng = np.random.default_rng(seed)
        acts = np.repeat(rng.uniform(-1, 1, (10, 6)), 5, 0)
        rows.append(_side_by_side(acts, seed=seed))
    rows = np.concatenate(rows)
    assert rows[:, 2].mean() > 0.15  # contacts are common in this set
    assert (rows[:, 2] == rows[:, 3]).mean() >= 0.95
    assert (rows[:, 1] < 0.01).mean() >= 0.9
    assert (rows[:, 0] < 0.1).mean() >= 0.6


def test_contact_keeps_momentum_and_centre_of_mass_to_round_off():
    b = MomentumBackend(1)
    b.reset(0, model.HOME_JOINT_ANGLES)
    tau = np.array([[0.03, -0.05, 0.08]])
    t = 0.0
    for k in range(14):
        b.step(model.JOINT_VELOCITY_LIMIT * PUSH[None], tau)
        t += b.control_dt
    assert b._touched.any()  # pressed onto the bus for the last steps
    com, rot, lin, ang, v_bus, s = _link_states(b)
    c, p, l = system_momentum(com[0], rot[0], lin[0], ang[0])
    np.testing.assert_allclose(c, b.com0[0], atol=1e-12)
    assert np.linalg.norm(p) < 1e-8
    # L from the link states equals the bus torque's impulse integrated in the inertial frame
    # (which the backend carries as L); contact forces add nothing.
    np.testing.assert_allclose(l, b.L[0], atol=1e-8)
    assert np.linalg.norm(b.L[0]) > 0.5 * np.linalg.norm(tau) * t


def test_a_link_cannot_pass_a_panel_within_one_step():
    """A command that carries a link through an obstacle and out again within one control step:
    the old end-of-step check sees nothing; both backends now flag it, and the momentum
    backend stops the link instead of letting it through."""
    rng = np.random.default_rng(3)
    dt = 0.1
    found = None
    while found is None:  # a few thousand random fast motions contain such a pass
        q0 = rng.uniform(-np.pi, np.pi, (2000, 6))
        v = rng.choice([-1.0, 1.0], (2000, 6)) * rng.uniform(1.0, 2.0, (2000, 6))
        hit = collision.in_collision((q0[:, None] + v[:, None] * np.linspace(0, dt, 21)[None, :, None]).reshape(-1, 6)).reshape(2000, 21)
        ok = np.flatnonzero(~hit[:, 0] & ~hit[:, -1] & hit[:, 1:-1].any(1))
        if len(ok):
            found = q0[ok[0]], v[ok[0]]
    q0, v = found
    env = {b: SpaceManipulatorEnv(backend=b) for b in ("pybullet", "momentum")}
    infos = {}
    for name, e in env.items():
        e.reset(seed=0, options={"joint_angles": q0})
        infos[name] = e.step({"manipulator": v / model.JOINT_VELOCITY_LIMIT, "base": ZERO})[-1]
        e.close()
    assert infos["pybullet"]["collision"] and infos["momentum"]["collision"]
    old = MomentumBackend(1, contacts=False)
    old.reset(0, q0)
    old.step(v[None], np.zeros((1, 3)))
    assert old.contacts() == [[]]  # what both backends reported before
    assert not np.allclose(infos["momentum"]["joint_angles"], q0 + v * dt, atol=1e-3)  # stopped


def test_clearance_gradients_match_finite_differences():
    rng = np.random.default_rng(1)
    q = rng.uniform(-3, 3, (200, 6))
    clear, grad = collision.clearance_jacobians(q)
    eps = 1e-6
    fd = np.stack(
        [(collision.clearance_jacobians(q + eps * e)[0] - collision.clearance_jacobians(q - eps * e)[0]) / (2 * eps) for e in np.eye(6)], -1
    )
    valid = clear > 1e-3 - 0.04  # the segment distance is positive (radii are >= 0.02 m)
    assert np.abs(fd - grad)[valid].max() < 1e-6
    # Selected pairs give the same values as the full computation.
    mask = rng.random(clear.shape) < 0.2
    c_sel, g_sel = collision.clearance_jacobians(q, mask)
    np.testing.assert_allclose(c_sel, clear[mask], atol=1e-12)
    np.testing.assert_allclose(g_sel, grad[mask], atol=1e-12)


def test_segment_box_distance_is_exact():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(500, 3)), rng.normal(size=(500, 3))
    center, half = np.array([0.1, -0.2, 0.0]), np.array([0.3, 0.5, 0.2])
    d = collision.segment_box_distance(a, b, center, half)
    s = np.linspace(0, 1, 20001)
    pts = a[:, None] + s[None, :, None] * (b - a)[:, None]
    brute = np.sqrt((np.maximum(np.abs(pts - center) - half, 0) ** 2).sum(-1)).min(1)
    assert np.abs(d - brute).max() < 2e-6  # the brute force's own grid error


def test_reach_bounds_the_clearance_rate():
    rng = np.random.default_rng(2)
    q = rng.uniform(-3, 3, (300, 6))
    v = rng.uniform(-2, 2, (300, 6))
    _, grad = collision.clearance_jacobians(q)
    rate = np.abs(np.einsum("npj,nj->np", grad, v))
    bound = np.abs(v) @ collision.PAIR_REACH.T
    assert (rate <= bound + 1e-12).all()
    assert (rate / np.maximum(bound, 1e-12)).max() > 0.3  # and is not vacuous
    # per joint too: a joint that turns both bodies of a pair together cannot change its clearance
    assert (np.abs(grad) <= collision.PAIR_REACH[None] + 1e-12).all()
    assert (collision.PAIR_REACH == 0).any(1).mean() > 0.5  # most pairs have such joints


def test_repair_gives_the_blocked_motion_to_the_weakest_joint():
    # One row pressing on joints 1 and 2 (equal motor limits): joint 2, the larger lever,
    # gives way; joint 1 keeps its command. A wrist row moves a wrist joint (28 N m motors).
    v = np.array([[0.5, 2.0, -2.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0, 1.0, 0.0]])
    g = np.array([[[0.3, -0.8, 0.0, 0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0, -0.2, -0.3, 0.0]]])
    out = contact.project(v, g, np.zeros((2, 1)), np.ones((2, 1), bool))
    np.testing.assert_allclose(np.einsum("kj,kj->k", g[:, 0], out), 0.0, atol=1e-12)
    np.testing.assert_allclose(out[0, [0, 2, 3, 4, 5]], v[0, [0, 2, 3, 4, 5]])
    np.testing.assert_allclose(out[1, [0, 1, 2, 3, 5]], v[1, [0, 1, 2, 3, 5]])
    # A command that already moves away is left alone.
    away = contact.project(-v, g, np.zeros((2, 1)), np.ones((2, 1), bool))
    np.testing.assert_array_equal(away, -v)


# ---------------------------------------------------------------------------------------------
# Frame-sensitive laws (a body/world frame mix-up fails these)
# ---------------------------------------------------------------------------------------------
R0_ROTVEC = np.array([0.9, -0.6, 1.3])  # a large pre-rotation of the bus
TAU_BODY = np.array([0.1, 0.04, -0.07])  # off every principal axis of the pre-rotated bus


def _rotvec_to_quat(r):
    angle = np.linalg.norm(r)
    axis = r / angle
    return np.concatenate([axis * np.sin(angle / 2), [np.cos(angle / 2)]])


def _system_inertia(q_arm):
    """Composite inertia about the system COM in the bus frame, from PyBullet's link states."""
    sim = SpaceRobotSim()
    sim.reset(q_arm)
    s = sim.link_states()
    i_sys = system_inertia(s["com"], s["rot"])
    sim.close()
    return i_sys


@pytest.mark.parametrize("backend", ["pybullet", "momentum"])
def test_off_axis_body_torque_on_a_pre_rotated_bus(backend):
    q_arm = model.HOME_JOINT_ANGLES
    r0 = quat_to_matrix(_rotvec_to_quat(R0_ROTVEC))
    steps, dt = 20, 0.1
    if backend == "pybullet":
        sim = SpaceRobotSim()
        sim.set_pose([0, 0, 0], _rotvec_to_quat(R0_ROTVEC), q_arm)
        for _ in range(steps):
            sim.step(np.zeros(6), TAU_BODY)
        quat = sim.bus_state()[1]
        sim.close()
    else:
        b = MomentumBackend(1)
        b.reset(0, q_arm)
        b.quat[0] = _rotvec_to_quat(R0_ROTVEC)
        for _ in range(steps):
            b.step(np.zeros((1, 6)), TAU_BODY[None])
        quat = b.quat[0]
        # the inertial angular momentum is the body torque turned by the (slowly changing) attitude
        np.testing.assert_allclose(b.L[0], r0 @ TAU_BODY * steps * dt, rtol=2e-3)
    # Small-angle attitude change (bus frame) from rest: the rotation vector I^-1 tau t^2 / 2.
    t = steps * dt
    i_sys = _system_inertia(q_arm)
    body_rot = rotation_log(r0.T @ quat_to_matrix(quat))
    expected = np.linalg.solve(i_sys, TAU_BODY) * t**2 / 2
    np.testing.assert_allclose(body_rot, expected, rtol=0.02, atol=2e-6)
    # The torque read as a world-frame torque would turn the bus about another axis: the
    # test tells the frames apart.
    world_reading = np.linalg.solve(i_sys, r0.T @ TAU_BODY) * t**2 / 2
    assert np.linalg.norm(world_reading - expected) > 0.5 * np.linalg.norm(expected)


def test_momentum_backend_initial_momentum_spins_the_bus():
    """With the arm at rest and an initial angular momentum L0 (inertial), the bus turns at
    I^-1 R^T L0; over a short time the rotation vector is I^-1 L0 t (bus frame = inertial)."""
    b = MomentumBackend(1)
    b.reset(0, model.HOME_JOINT_ANGLES)
    l0 = np.array([0.02, -0.05, 0.03])
    b.L[0] = l0
    for _ in range(5):
        b.step(np.zeros((1, 6)), np.zeros((1, 3)))
    i_sys = _system_inertia(model.HOME_JOINT_ANGLES)
    rot = rotation_log(quat_to_matrix(b.quat[0]))
    np.testing.assert_allclose(rot, np.linalg.solve(i_sys, l0) * 0.5, rtol=1e-3)
    np.testing.assert_allclose(b.L[0], l0, atol=1e-15)  # no torque: L is conserved
