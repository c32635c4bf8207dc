"""Rotations and the closed-form UR5 inverse kinematics."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from envs.space_manipulator import kinematics as K


def test_rotation_helpers_match_scipy():
    rng = np.random.default_rng(0)
    r = K.random_rotation(rng, 50)
    ref = Rotation.from_matrix(r)
    quat = ref.as_quat()
    quat *= np.where(quat[:, 3:] < 0, -1, 1)
    np.testing.assert_allclose(K.matrix_to_quat(r), quat, atol=1e-12)
    np.testing.assert_allclose(K.quat_to_matrix(quat), r, atol=1e-12)
    np.testing.assert_allclose(K.rotation_log(r), ref.as_rotvec(), atol=1e-12)
    np.testing.assert_allclose(K.axis_angle_to_matrix(ref.as_rotvec()), r, atol=1e-12)
    np.testing.assert_allclose(K.euler_zyx(r), ref.as_euler("ZYX")[:, ::-1], atol=1e-12)
    np.testing.assert_allclose(K.rotation_angle(r), np.linalg.norm(ref.as_rotvec(), axis=1), atol=1e-12)


def test_jacobian_matches_finite_differences():
    q = np.array([0.3, -1.1, 1.4, -0.7, 0.9, 0.2])
    jac = K.jacobian(q)
    p0, r0 = K.forward_kinematics(q)
    eps = 1e-7
    for j in range(6):
        dq = np.zeros(6)
        dq[j] = eps
        p1, r1 = K.forward_kinematics(q + dq)
        np.testing.assert_allclose(jac[:3, j], (p1 - p0) / eps, atol=1e-6)
        np.testing.assert_allclose(jac[3:, j], K.rotation_log(r1 @ r0.T) / eps, atol=1e-6)


def test_analytic_ik_round_trip_recovers_every_configuration():
    rng = np.random.default_rng(1)
    q = rng.uniform(-np.pi, np.pi, (500, 6))
    pos, rot = K.forward_kinematics(q)
    sols, ok = K.analytic_ik(pos, rot)
    assert ok.any(1).all()
    p2, r2 = K.forward_kinematics(sols)
    assert np.abs(p2 - pos[:, None])[ok].max() < 1e-6
    assert np.abs(r2 - rot[:, None])[ok].max() < 1e-6
    dist = np.where(ok, np.abs(K.wrap_angle(sols - q[:, None])).max(-1), np.inf).min(1)
    assert dist.max() < 1e-6  # the configuration we started from is among the solutions
    assert ok.sum(1).max() == 8


def test_unreachable_pose_has_no_solution():
    assert K.inverse_kinematics(np.array([0.0, 0.0, 2.0]), np.eye(3)).shape == (0, 6)


def test_equivalents_shift_only_shoulder_joints_within_range():
    eq = K.equivalent_configurations(np.array([1.0, -2.0, 3.0, 0.0, 0.0, 0.0]))
    assert len(eq) == 4  # joint 1: 1, 1-2pi; joint 2: -2, -2+2pi
    assert np.all(eq[:, 2] == 3.0)
    np.testing.assert_allclose(np.sort(eq[:, 0]), np.sort([1.0, 1.0, 1 - 2 * np.pi, 1 - 2 * np.pi]))
