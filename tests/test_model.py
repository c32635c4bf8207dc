"""The loaded multibody matches the model: URDF up to date, inertias, kinematics, collisions."""

import numpy as np
import pytest

from envs.space_manipulator import kinematics as K
from envs.space_manipulator import model
from envs.space_manipulator.robot import SpaceRobotSim


@pytest.fixture(scope="module")
def sim():
    s = SpaceRobotSim()
    yield s
    s.close()


def test_committed_urdf_is_generated_from_model():
    assert model.URDF_PATH.read_text() == model.build_urdf()


def test_urdf_names_its_end_effector_tool0(sim):
    """A massless fixed link ``tool0`` at the flange (DH frame 6), as ur_description names it."""
    import xml.etree.ElementTree as ET

    from envs.space_manipulator.robot import TOOL0_LINK

    root = ET.fromstring(model.URDF_PATH.read_text())
    joint = next(j for j in root.iter("joint") if j.find("child").get("link") == "tool0")
    assert joint.get("type") == "fixed" and joint.find("parent").get("link") == "wrist_3_link"
    assert float(root.find("link[@name='tool0']/inertial/mass").get("value")) == 0.0
    assert sim.client.getJointInfo(sim.body, TOOL0_LINK)[12] == b"tool0"
    q = np.array([0.3, -1.2, 1.1, -0.7, 0.4, 0.9])
    sim.set_pose([0, 0, 0], [0, 0, 0, 1], q)
    pos, rot = sim.flange_pose()  # read from tool0
    p_k, r_k = K.forward_kinematics(q)
    np.testing.assert_allclose(pos, p_k + np.array(model.MOUNT_POS), atol=1e-6)
    np.testing.assert_allclose(rot, r_k, atol=1e-6)


def test_every_link_mass_and_inertia_read_back_from_pybullet(sim):
    # PyBullet stores the principal inertia and the inertial frame; compare full tensors in the
    # link frame so that an axis permutation PyBullet may choose does not matter.
    from envs.space_manipulator.kinematics import quat_to_matrix

    for link, inertial in zip([-1, 0, 1, 2, 3, 4, 5, 6], model.link_inertials()):
        mass, diag, pos, quat = sim.dynamics_info(link)
        assert mass == pytest.approx(inertial.mass, rel=1e-9)
        r = quat_to_matrix(quat)
        loaded = r @ np.diag(diag) @ r.T
        np.testing.assert_allclose(loaded, inertial.inertia_in_link_frame(), atol=1e-9)
        if link >= 0:  # the bus's inertial origin is its link origin
            np.testing.assert_allclose(pos, inertial.com, atol=1e-9)
    assert model.SYSTEM_MASS == pytest.approx(100 + 4.0 + 3.7 + 8.393 + 2.275 + 2 * 1.219 + 0.1879)


def test_bus_parameters_of_table_1():
    assert model.BUS_MASS == 100.0 and model.BUS_INERTIA == (41.6, 52.9, 52.9)
    assert model.MOUNT_POS == (0.0, -0.4, 0.6)


def test_dh_forward_kinematics_matches_pybullet_flange(sim):
    rng = np.random.default_rng(0)
    for q in rng.uniform(-np.pi, np.pi, size=(10, 6)):
        sim.reset(q)
        pos, rot = sim.flange_pose()
        pk, rk = K.forward_kinematics(q)
        np.testing.assert_allclose(pos, pk + np.array(model.MOUNT_POS), atol=1e-6)
        np.testing.assert_allclose(rot, rk, atol=1e-6)


def test_home_configuration_is_collision_free(sim):
    sim.reset(model.HOME_JOINT_ANGLES)
    assert sim.contacts(refresh=True) == []


def test_collisions_are_detected_and_named(sim):
    sim.reset(model.HOME_JOINT_ANGLES)
    # Upper arm swung down onto the bus top face.
    assert sim.in_collision_at([np.pi / 2, 0.6, 0.0, 0.0, 0.0, 0.0])
    # Elbow folded: the wrist comes back onto the shoulder/upper arm.
    q_fold = [0.0, -np.pi / 2, 2.9, 0.0, 0.0, 0.0]
    sim.reset(q_fold)
    pairs = sim.contacts(refresh=True)
    assert pairs and all(a != b for a, b in pairs)
    # The probe restores the joint state.
    sim.reset(model.HOME_JOINT_ANGLES)
    sim.in_collision_at(q_fold)
    np.testing.assert_allclose(sim.joint_state()[0], model.HOME_JOINT_ANGLES)


@pytest.mark.parametrize("dt", [0.0, -1.0, 0.03, 0.2])
def test_bad_physics_step_is_rejected(dt):
    with pytest.raises(ValueError, match="physics_dt"):
        SpaceRobotSim(physics_dt=dt)


def test_bad_actuation_is_rejected():
    with pytest.raises(ValueError, match="actuation"):
        SpaceRobotSim(actuation="torque")


def test_momentum_model_matches_pybullets_floating_base_mass_matrix(sim):
    """The momentum backend's I(q), H(q) against the simulator's own generalized inertia
    (``calculateMassMatrix`` of the floating base, 12 x 12): the zero-momentum bus rate
    -I^-1 H qdot agrees to 1e-8, so the two models hold the same masses, inertias and frames."""
    from envs.space_manipulator.momentum import momentum_matrices

    rng = np.random.default_rng(0)
    for _ in range(20):
        q = model.HOME_JOINT_ANGLES + rng.normal(0, 1.0, 6)
        qd = rng.normal(0, 1.0, 6)
        sim.set_pose([0, 0, 0], [0, 0, 0, 1], q)
        m = np.array(sim.client.calculateMassMatrix(sim.body, [float(x) for x in q]))
        assert m.shape == (12, 12)
        assert m[3, 3] == pytest.approx(model.SYSTEM_MASS, rel=1e-12)
        base_twist = -np.linalg.solve(m[:6, :6], m[:6, 6:] @ qd)  # (angular, linear) of the bus at zero momentum
        i_sys, h, _ = momentum_matrices(q[None], np.ones(1))
        w = -np.linalg.solve(i_sys[0], h[0] @ qd)
        # 1e-8 of the rate's size: the URDF writes inertias with 9 significant digits
        assert np.abs(w - base_twist[:3]).max() <= 1e-8 * np.abs(w).max()
