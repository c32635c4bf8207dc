"""Cross-check of the momentum backend against SPART, the field's free-floating dynamics toolkit
(its Python port SPARTpy, built from ``envs/assets/space_manipulator.urdf``).

SPART's own kinematics (link frames and centres of mass), its twist propagation (``velocities``:
every link's [omega; v] from the base twist u0 and the joint rates) and its link inertias in the
inertial frame (``i_i``) give the system's linear and angular momentum as a linear function of
(u0, qdot). Setting both to zero (a free-floating system at rest in momentum) gives the bus
angular velocity per unit joint rate, W = -A^-1 B; the backend's is -I^-1 H. They must agree to
a relative 1e-6 for any configuration.

Why not SPART's inverse dynamics: with SPARTpy 1.1.3, the base force for a unit base
acceleration (all else zero) is 120.806 N, the system mass less the last link's 0.1879 kg
(the model it loads holds all eight masses, 120.994 kg in total), so inertias derived through
``inverse_dynamics`` miss the wrist; the momentum route above uses SPART's kinematics only.
"""

import numpy as np
import pytest
import SPARTpy  # the test extra installs it (setup.cfg); a missing package must fail, not skip

from envs.space_manipulator import kernels
from envs.space_manipulator.momentum import momentum_matrices
from envs.space_manipulator.model import URDF_PATH


def _spart_bus_rate_matrix(sp, q):
    """W (3, 6): bus angular velocity per unit joint rate at zero linear and angular momentum."""
    rob = sp.robot
    n, nq = rob.n_links_joints, rob.n_q
    m0, masses = rob.base_link_mass, np.array([link.mass for link in rob.links])
    R0, r0 = np.eye(3), np.zeros(3)
    RJ, RL, rJ, rL, e, g = sp.kinematics(R0, r0, q)
    Bij, Bi0, P0, pm = sp.diff_kinematics(R0, r0, rL, e, g)
    I0, Im = sp.i_i(R0, RL)

    def momentum(u0, um):
        t0, tL = sp.velocities(Bij, Bi0, P0, pm, u0, um)
        lin = m0 * t0[3:] + (masses[None] * tL[3:]).sum(1)
        ang = I0 @ t0[:3] + m0 * np.cross(r0, t0[3:])
        for i in range(n):
            ang = ang + Im[i] @ tL[:3, i] + masses[i] * np.cross(rL[:, i], tL[3:, i])
        return np.r_[ang, lin]

    A = np.stack([momentum(np.eye(6)[k], np.zeros(nq)) for k in range(6)], 1)
    B = np.stack([momentum(np.zeros(6), np.eye(nq)[k]) for k in range(nq)], 1)
    return -np.linalg.solve(A, B)[:3]


def test_spart_loads_every_link_of_the_urdf():
    sp = SPARTpy.SPART(str(URDF_PATH))
    masses = [link.mass for link in sp.robot.links]
    assert sp.robot.n_q == 6 and sp.robot.base_link_mass == pytest.approx(100.0)
    assert sum(masses) + sp.robot.base_link_mass == pytest.approx(120.9939, abs=1e-4)  # bus + UR5 (4 + 3.7 + 8.393 + ...)


def test_bus_rate_of_the_momentum_backend_matches_spart():
    sp = SPARTpy.SPART(str(URDF_PATH))
    rng = np.random.default_rng(7)
    qs = rng.uniform(-np.pi, np.pi, (20, 6))
    i_sys, h, _ = momentum_matrices(qs, np.ones(len(qs)))
    ic, hc = np.empty((20, 3, 3)), np.empty((20, 3, 6))
    kernels.batch_momentum(qs, np.ones(20), ic, hc, np.empty((20, 3)), np.empty((20, 3)), np.empty((20, 3, 3)))
    for k, q in enumerate(qs):
        w_spart = _spart_bus_rate_matrix(sp, q)
        for ii, hh in ((i_sys[k], h[k]), (ic[k], hc[k])):  # NumPy reference and compiled kernel
            w_ours = -np.linalg.solve(ii, hh)
            np.testing.assert_allclose(w_ours, w_spart, rtol=1e-6, atol=1e-6 * np.abs(w_spart).max())
