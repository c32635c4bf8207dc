"""The bus mass estimated online from what the first steps of an episode show.

A free-floating system's angular momentum about its centre of mass changes only by the torque on
the bus: L(t) = L(0) + integral of R tau dt, with L(0) = 0 at the env's reset (everything at rest).
It is also L = R (I(q, s) omega + H(q, s) qdot) (``momentum.momentum_matrices``: omega the bus
rate, bus frame; I and H depend on the bus mass and inertia, here a multiple ``s`` of nominal,
through the bus's own inertia and the system centre of mass). With the joint angles, joint rates,
bus attitude and rate measured each step and the torque the actuators delivered
(``info["bus_torque"]``: what wheel tachometers or thruster commands tell), the ``s`` that makes
the two agree best over the steps seen so far is the estimate (a least-squares fit over a
logarithmic grid, refined by a parabola through the three best points).

Where a torque that nothing measures acted (a disturbance impulse), no ``s`` fits: the *misfit*
(the fit's residual relative to the arm's momentum ``H qdot``) says so, and a caller should not
trust the estimate then. Checked against the true scale of PyBullet episodes in
``tests/test_bus_mass.py``.
"""

from __future__ import annotations

from typing import Any, List, Mapping, Tuple

import numpy as np

from ..checks import check_int

CONTROL_DT = 0.1
SCALES = np.geomspace(0.2, 5.0, 97)  # the fit's grid (a factor 25 ** (1 / 96) ~ 1.034 apart)


def fit_bus_mass(q: np.ndarray, qdot: np.ndarray, rot: np.ndarray, omega: np.ndarray, momentum: np.ndarray,
                 scales: np.ndarray = SCALES) -> Tuple[float, float]:
    """The bus mass scale (a multiple of nominal) that best explains K measured steps, and its misfit.

    :param q: joint angles (K, 6)
    :param qdot: joint rates (K, 6)
    :param rot: bus rotations (K, 3, 3), bus to inertial
    :param omega: bus angular velocities (K, 3), inertial frame (``info["base_ang_vel"]``)
    :param momentum: the angular momentum the delivered torques imply at each step (K, 3), inertial
    :return: (scale, misfit): the misfit is the rms residual at the fit over the rms of the arm's
        momentum term; inf where the arm has not moved (nothing to fit)
    """
    from envs.space_manipulator.momentum import momentum_matrices

    q, qdot, rot = np.asarray(q, float), np.asarray(qdot, float), np.asarray(rot, float)
    omega, momentum = np.asarray(omega, float), np.asarray(momentum, float)
    k, n = len(q), len(scales)
    i_sys, h, _ = momentum_matrices(np.repeat(q, n, 0), np.tile(scales, k))
    i_sys, h = i_sys.reshape(k, n, 3, 3), h.reshape(k, n, 3, 6)
    w_body = np.einsum("kji,kj->ki", rot, omega)
    l_body = np.einsum("kji,kj->ki", rot, momentum)
    arm = np.einsum("ksab,kb->ksa", h, qdot)
    res = np.einsum("ksab,kb->ksa", i_sys, w_body) + arm - l_body[:, None]
    cost = (res ** 2).sum((0, 2))
    j = int(np.argmin(cost))
    scale = float(scales[j])
    if 0 < j < n - 1:  # the parabola through the best three, in log s
        c0, c1, c2 = cost[j - 1], cost[j], cost[j + 1]
        curv = c0 - 2 * c1 + c2
        if curv > 0:
            step = np.log(scales[j + 1] / scales[j])
            scale = float(np.exp(np.log(scales[j]) + 0.5 * step * (c0 - c2) / curv))
    scale_arm = (arm[:, j] ** 2).sum()
    misfit = float(np.sqrt(cost[j] / scale_arm)) if scale_arm > 0 else float("inf")
    return scale, misfit


class BusMassEstimator:
    """Per env, the measured steps of the episode so far and the bus mass they imply.

    ``reset(i, info)`` at an episode's start (its reset info), ``observe(i, info)`` after each
    step, ``estimate(i)`` -> (scale, misfit) (:func:`fit_bus_mass` over the steps recorded)."""

    def __init__(self, n_envs: int = 1):
        self.n_envs = check_int("n_envs", n_envs, minimum=1)
        self._rows: List[list] = [[] for _ in range(self.n_envs)]
        self._momentum = np.zeros((self.n_envs, 3))
        self._rot = np.full((self.n_envs, 3, 3), np.nan)

    @staticmethod
    def _measured(info: Mapping[str, Any]):
        from envs.space_manipulator.kinematics import quat_to_matrix

        return (np.asarray(info["joint_angles"], float), np.asarray(info["joint_velocities"], float),
                quat_to_matrix(np.asarray(info["base_quat"], float)), np.asarray(info["base_ang_vel"], float))

    def reset(self, i: int, info: Mapping[str, Any]) -> None:
        q, qd, rot, w = self._measured(info)
        self._momentum[i] = 0.0  # the env starts at rest
        self._rot[i] = rot
        self._rows[i] = [(q, qd, rot, w, np.zeros(3))]

    def observe(self, i: int, info: Mapping[str, Any]) -> None:
        q, qd, rot, w = self._measured(info)
        # the step's torque (bus frame) turned into the inertial frame at the step's mean attitude
        self._momentum[i] += 0.5 * (self._rot[i] + rot) @ np.asarray(info["bus_torque"], float) * CONTROL_DT
        self._rot[i] = rot
        self._rows[i].append((q, qd, rot, w, self._momentum[i].copy()))

    def steps(self, i: int) -> int:
        """Steps recorded after the reset."""
        return len(self._rows[i]) - 1

    def estimate(self, i: int) -> Tuple[float, float]:
        if not self._rows[i]:
            raise ValueError(f"env {i} has no episode recorded (reset it first)")
        cols = list(zip(*self._rows[i]))
        return fit_bus_mass(*(np.array(c) for c in cols))
