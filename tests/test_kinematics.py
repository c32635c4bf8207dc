"""Rotations and the closed-form UR5 inverse kinematics."""

import numpy as np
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


def _candidates_by_definition(q, ok, q0):
    """ik_candidates spelled out: distinct solutions, each one's 2pi-shifted equivalents, sorted."""
    sols = [c for s in K.distinct_solutions(q, ok) for c in K.equivalent_configurations(s)]
    return sorted(sols, key=lambda c: np.abs(c - q0).max())


def test_batched_ik_candidates_are_the_definitions_bit_for_bit():
    rng = np.random.default_rng(3)
    n = 400
    pos, rot = K.forward_kinematics(rng.uniform(-np.pi, np.pi, (n, 6)))
    q, ok = K.analytic_ik(pos, rot)
    # the awkward cases: a repeated solution (dropped as not distinct), a shoulder angle exactly 0
    # (both shifts inside the range) and exactly -pi, unreachable poses, ties of the sort key
    q[:40, 1], ok[:40, 1] = q[:40, 0] + 5e-4, ok[:40, 0]
    q[40:80, :, 0] = 0.0
    q[80:120, :, 1] = -np.pi
    ok[120:140] = False
    q0 = rng.uniform(-2 * np.pi, 2 * np.pi, (n, 6))
    q0[140:180] = 0.0
    got = K.ik_candidates_batch(q, ok, q0)
    counts = []
    for p in range(n):
        want = _candidates_by_definition(q[p], ok[p], q0[p])
        assert got[p].shape == (len(want), 6)
        if want:
            assert np.array_equal(got[p], np.stack(want))
        assert [c.tolist() for c in K.ik_candidates(q[p], ok[p], q0[p])] == [c.tolist() for c in want]
        counts.append(len(want))
    # the cases were exercised: repeats dropped, shifts added, unreachable poses empty
    distinct = np.array([len(K.distinct_solutions(q[p], ok[p])) for p in range(n)])
    assert (distinct[:40] < ok[:40].sum(1))[ok[:40, 0]].all()
    assert (np.array(counts)[:120] > distinct[:120]).all() and not any(counts[120:140])
