"""The compiled momentum backend (numba, ``kernels.py``) against its NumPy reference.

Both engines run the same algorithm; they may differ by floating-point rounding only, so states
agree to 1e-9 and every discrete decision (contact flags, bent paths) is the same.
"""

import numpy as np
import pytest

from envs.space_manipulator import collision, kernels, model
from envs.space_manipulator.momentum import MomentumBackend, momentum_matrices


def _random_q(n, seed):
    rng = np.random.default_rng(seed)
    return model.HOME_JOINT_ANGLES + rng.normal(0.0, 1.0, (n, 6))


def test_kernel_geometry_and_model_match_numpy():
    q = _random_q(200, 1)
    out = np.empty((len(q), collision.N_PAIRS))
    kernels.batch_clearances(q, out)
    cap, box = collision.clearances(q)
    np.testing.assert_allclose(out, np.concatenate([cap, box], 1), rtol=0, atol=1e-12)
    assert (out <= 0).any() and (out > 0).any()  # the sample holds contacts and free pairs
    clear, grad = collision.clearance_jacobians(q)
    c_k, g_k = np.empty(collision.N_PAIRS), np.empty((collision.N_PAIRS, 6))
    for b in range(0, len(q), 17):
        kernels.clearance_jacobians(q[b], np.arange(collision.N_PAIRS), collision.N_PAIRS, c_k, g_k)
        np.testing.assert_allclose(c_k, clear[b], rtol=0, atol=1e-12)
        np.testing.assert_allclose(g_k, grad[b], rtol=0, atol=1e-10)
    scale = np.linspace(0.7, 1.3, len(q))
    outs = [np.empty((len(q), 3, 3)), np.empty((len(q), 3, 6)), np.empty((len(q), 3)), np.empty((len(q), 3)), np.empty((len(q), 3, 3))]
    kernels.batch_momentum(q, scale, *outs)
    i_sys, h, extra = momentum_matrices(q, scale)
    for got, want in zip(outs, (i_sys, h, extra["com"], extra["ee_pos"], extra["ee_rot"])):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)


@pytest.mark.parametrize("contacts", [True, False])
def test_compiled_backend_matches_numpy_backend(contacts):
    """Step by step from the same state. With contacts, each step is compared from the
    reference's state (copied into the compiled backend before the step): the contact logic
    branches on thresholds, so a 1e-15 difference carried over many steps can take the other
    branch at some boundary, the one place where the two runs may part; free motion is
    smooth, so there the two are compared over the whole episode without resynchronising."""
    n, steps = 12, 60
    rng = np.random.default_rng(5)
    ref = MomentumBackend(n, contacts=contacts, engine="numpy")
    fast = MomentumBackend(n, contacts=contacts, engine="numba")
    q0 = _random_q(n, 2) * 0.3 + model.HOME_JOINT_ANGLES * 0.7
    for be in (ref, fast):
        for i in range(n):
            be.set_bus_mass_scale(i, 0.8 + 0.04 * i)
            be.reset(i, q0[i])
    touched = 0
    for k in range(steps):
        v = rng.uniform(-2.0, 2.0, (n, 6))
        tau = rng.uniform(-0.1, 0.1, (n, 20, 3))  # a per-substep profile
        if k == 30:  # resets part-way: caches of the reset envs are rebuilt
            for be in (ref, fast):
                be.reset(3, model.HOME_JOINT_ANGLES)
                be.set_bus_mass_scale(5, 1.2)
        if contacts:
            fast.set_state(ref.get_state())
        ref.step(v, tau)
        fast.step(v, tau)
        a, b = ref.state(), fast.state()
        for key in a:
            np.testing.assert_allclose(b[key], a[key], rtol=0, atol=1e-9, err_msg=f"{key} at step {k}")
        np.testing.assert_allclose(fast.L, ref.L, rtol=0, atol=1e-9)
        assert ref.contacts() == fast.contacts(), k
        if contacts:
            touched += int(ref._touched.any(1).sum())
    if contacts:
        assert touched > 20  # the episode exercised contacts, not only free motion


def test_engine_is_validated_and_switchable():
    with pytest.raises(ValueError, match="engine must be one of"):
        MomentumBackend(1, engine="cuda")
    be = MomentumBackend(2, engine="numpy")
    be.step(np.full((2, 6), 0.5), np.zeros((2, 3)))
    be.engine = "numba"  # caches dropped: the compiled engine starts from the current state
    other = MomentumBackend(2, engine="numpy")
    other.step(np.full((2, 6), 0.5), np.zeros((2, 3)))
    be.step(np.full((2, 6), -0.3), np.zeros((2, 3)))
    other.step(np.full((2, 6), -0.3), np.zeros((2, 3)))
    np.testing.assert_allclose(be.state()["bus_quat"], other.state()["bus_quat"], rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="engine must be one of"):
        be.engine = "fast"


def test_state_round_trip_continues_exactly():
    a = MomentumBackend(3)
    rng = np.random.default_rng(0)
    for _ in range(5):
        a.step(rng.uniform(-1, 1, (3, 6)), rng.uniform(-0.1, 0.1, (3, 3)))
    b = MomentumBackend(3)
    b.set_state(a.get_state())
    v, tau = rng.uniform(-1, 1, (3, 6)), rng.uniform(-0.1, 0.1, (3, 3))
    a.step(v, tau)
    b.step(v, tau)
    for key, value in a.state().items():
        np.testing.assert_allclose(b.state()[key], value, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="missing"):
        b.set_state({"q": np.zeros((3, 6))})
    with pytest.raises(ValueError, match="shape"):
        b.set_state({**a.get_state(), "q": np.zeros((2, 6))})


def _rotation_cases(seed):
    """Random rotations, non-unit quaternions, and the cases Shepperd's method branches on:
    the identity (pivot ties), half turns about each axis (trace -1) and near them."""
    from envs.space_manipulator.kinematics import axis_angle_to_matrix

    rng = np.random.default_rng(seed)
    quats = rng.normal(size=(20000, 4)) * rng.uniform(0.01, 100.0, (20000, 1))
    axes = np.concatenate([np.eye(3), rng.normal(size=(50, 3))])
    angles = np.concatenate([np.zeros(1), np.full(1, np.pi), np.pi - 10.0 ** -rng.uniform(1, 12, 20), rng.uniform(0, np.pi, 20)])
    turns = np.stack([axis_angle_to_matrix(a / np.linalg.norm(a) * t) for a in axes for t in angles])
    return quats, turns


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compiled_quaternion_conversions_are_numpys_to_the_bit(seed):
    """The env's quaternion <-> matrix conversions run compiled; they must be the NumPy reference
    bit for bit (the same operations in the same order), for any batch shape, including the pivot
    ties and half turns where the matrix-to-quaternion formula switches rows."""
    from envs.space_manipulator.kinematics import matrix_to_quat, matrix_to_quat_numpy, quat_to_matrix, quat_to_matrix_numpy

    quats, turns = _rotation_cases(seed)
    mats = quat_to_matrix(quats)
    assert np.array_equal(mats, quat_to_matrix_numpy(quats))
    for m in (mats, turns):
        assert np.array_equal(matrix_to_quat(m), matrix_to_quat_numpy(m))
    q = matrix_to_quat(turns)
    assert (q[:, 3] >= 0).all() and np.allclose(quat_to_matrix(q), turns, atol=1e-12)  # and it is a conversion
    for shape in ((4,), (3, 5, 4), (0, 4)):
        x = np.random.default_rng(seed).normal(size=shape)
        assert quat_to_matrix(x).shape == shape[:-1] + (3, 3) and np.array_equal(quat_to_matrix(x), quat_to_matrix_numpy(x))
        r = quat_to_matrix(x)
        assert matrix_to_quat(r).shape == shape and np.array_equal(matrix_to_quat(r), matrix_to_quat_numpy(r))


def test_quaternion_conversions_refuse_wrong_shapes():
    from envs.space_manipulator.kinematics import matrix_to_quat, quat_to_matrix

    with pytest.raises(ValueError, match="4 entries in their last axis"):
        quat_to_matrix(np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"must be \(\.\.\., 3, 3\)"):
        matrix_to_quat(np.zeros((2, 4)))
