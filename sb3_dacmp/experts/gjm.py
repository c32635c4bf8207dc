"""A model-based coordinated baseline: resolved-rate control through the generalized Jacobian.

For a free-floating system with zero momentum the bus turns with omega_b = -I(q)^-1 H(q) qdot
(bus frame) while the system centre of mass stays put (Umetani & Yoshida 1989), so the flange
twist in the inertial frame is a linear function of the joint rates alone,

    [v_e; w_e] = J*(q, R) qdot,
    J* = diag(R, R) [ J_v - J_c - [r]x W ;  J_w + W ],   W = -I^-1 H,   r = p_e - c   (bus frame),

with J_v, J_w the fixed-base flange Jacobian, J_c the Jacobian of the system centre of mass
(both in the bus frame) and R the bus attitude: the *generalized Jacobian matrix* (GJM). The
expert servos the flange pose toward the target through it: the twist k e (position error and
rotation vector, capped) is mapped to joint rates by damped least squares, with the damping
rising as the smallest singular value of J* falls below ``sigma_min`` (dynamic singularities),
scaled down uniformly to the joint speed limit (the direction is kept), stopped at the joint
ranges, and projected so that no checked pair of the collision model closes below
``stop_distance`` within the step (each such pair's clearance gradient becomes a one-sided
constraint; the motion slides along it). The bus attitude is held by the attitude PID, as in
the paper's prior. The model is the nominal one (bus mass 100 kg), whatever the env's scenario.

Per env, ``status[i]`` counts the steps on which each limit acted — ``singular`` (damping on),
``joint_limit``, ``collision_avoid`` — which the evaluation command reports per episode, so
failures can be attributed to a cause.
"""

from __future__ import annotations

from typing import Any, Dict, Mapping, Sequence

import numpy as np

from envs.space_manipulator import model
from envs.space_manipulator.kinematics import jacobian, quat_to_matrix, rotation_log
from envs.space_manipulator import kernels
from envs.space_manipulator.momentum import momentum_matrices

from ..shield import clearance_filter
from .base import ExpertPolicy

CONTROL_DT = 0.1
VMAX = model.JOINT_VELOCITY_LIMIT
ENGINES = ("numba", "numpy")


def _skew(r: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])


def generalized_jacobian(q: np.ndarray, bus_rot: np.ndarray, fd_step: float = 1e-6, engine: str = "numba") -> np.ndarray:
    """J* (..., 6, 6) of the flange twist [v; w] (inertial frame) with respect to qdot, at zero
    momentum, from the momentum model (module docstring), for one configuration ``q`` (6,) and
    bus attitude (3, 3) or a batch (n, 6), (n, 3, 3). The centre-of-mass Jacobian is taken by
    central differences of the model's centre of mass. ``engine``: ``"numba"`` (the compiled
    momentum kernel) or ``"numpy"`` (the reference ``momentum.momentum_matrices``)."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    q = np.asarray(q, float)
    bus_rot = np.asarray(bus_rot, float)
    single = q.ndim == 1
    q, bus_rot = np.atleast_2d(q), bus_rot.reshape(-1, 3, 3)
    n = len(q)
    steps = fd_step * np.concatenate([np.zeros((1, 6)), np.eye(6), -np.eye(6)])  # (13, 6)
    probes = (q[:, None, :] + steps[None]).reshape(-1, 6)
    m = len(probes)
    if engine == "numba":
        i_sys, h, com, ee_pos, ee_rot = np.empty((m, 3, 3)), np.empty((m, 3, 6)), np.empty((m, 3)), np.empty((m, 3)), np.empty((m, 3, 3))
        kernels.batch_momentum(probes, np.ones(m), i_sys, h, com, ee_pos, ee_rot)
    else:
        i_sys, h, extra = momentum_matrices(probes, np.ones(m))
        com, ee_pos = extra["com"], extra["ee_pos"]
    extra = {"ee_pos": ee_pos}
    com = com.reshape(n, 13, 3)
    j_c = np.swapaxes(com[:, 1:7] - com[:, 7:13], -1, -2) / (2 * fd_step)  # (n, 3, 6)
    w = -np.linalg.solve(i_sys.reshape(n, 13, 3, 3)[:, 0], h.reshape(n, 13, 3, 6)[:, 0])  # bus rate per joint rate
    j = jacobian(q)  # fixed-base flange Jacobian (arm base frame = bus axes)
    r = extra["ee_pos"].reshape(n, 13, 3)[:, 0] - com[:, 0]
    lin = j[:, :3] - j_c - np.cross(r[:, :, None], w, axisa=1, axisb=1, axisc=1)
    ang = j[:, 3:] + w
    out = np.concatenate([bus_rot @ lin, bus_rot @ ang], axis=1)
    return out[0] if single else out


class GeneralizedJacobianArmExpert(ExpertPolicy):
    """Resolved-rate pose servo through the generalized Jacobian (module docstring).

    :param gain: error-to-twist gain k (1/s) for position and orientation
    :param max_linear: cap of the commanded flange speed (m/s); :param max_angular: (rad/s)
    :param sigma_min: smallest singular value of J* below which damping starts
    :param damping: the largest damping factor lambda (reached at a singular J*)
    :param stop_distance: clearance (m) that no checked pair may close below within a step
    :param watch_distance: pairs closer than this (m) are checked each step
    """

    agents = ("manipulator",)
    state_attrs = ("counts",)

    def __init__(self, n_envs: int = 1, gain: float = 4.0, max_linear: float = 0.5, max_angular: float = 2.0,
                 sigma_min: float = 0.05, damping: float = 0.05, stop_distance: float = 0.01, watch_distance: float = 0.08):
        super().__init__(n_envs, gain=gain, max_linear=max_linear, max_angular=max_angular, sigma_min=sigma_min,
                         damping=damping, stop_distance=stop_distance, watch_distance=watch_distance)
        for name, v in (("gain", gain), ("max_linear", max_linear), ("max_angular", max_angular), ("sigma_min", sigma_min),
                        ("damping", damping), ("stop_distance", stop_distance), ("watch_distance", watch_distance)):
            if not np.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if watch_distance <= stop_distance:
            raise ValueError(f"watch_distance ({watch_distance}) must exceed stop_distance ({stop_distance})")
        self.gain, self.max_linear, self.max_angular = float(gain), float(max_linear), float(max_angular)
        self.sigma_min, self.damping = float(sigma_min), float(damping)
        self.stop_distance, self.watch_distance = float(stop_distance), float(watch_distance)
        self.counts = [self._zero_counts() for _ in range(self.n_envs)]

    @staticmethod
    def _zero_counts() -> Dict[str, int]:
        return {"singular": 0, "joint_limit": 0, "collision_avoid": 0, "steps": 0}

    def _reset(self, env_index: int, info: Mapping[str, Any]) -> None:
        self.counts[env_index] = self._zero_counts()
        self.status[env_index] = {"status": "servo", "planning_time": 0.0, **self.counts[env_index]}

    # ---------------------------------------------------------------------------------------
    def joint_rates(self, info: Mapping[str, Any]) -> tuple:
        """Joint velocities (6,) for one env and the limits that acted ({name: bool})."""
        qdot, acted = self.joint_rates_batch([info])
        return qdot[0], {k: bool(v[0]) for k, v in acted.items()}

    def joint_rates_batch(self, infos: Sequence[Mapping[str, Any]], engine: str = "numba") -> tuple:
        """Joint velocities (n, 6) for a batch of envs and the limits that acted ({name: (n,) bool}).
        ``engine``: ``"numba"`` (compiled momentum and clearance kernels; the expert's) or
        ``"numpy"`` (the reference geometry and momentum model, every pair exact)."""
        get = lambda key: np.array([np.asarray(i[key], float) for i in infos])  # noqa: E731
        q = get("joint_angles")
        # the target as the agents observe it (the true one unless target observation errors offset it)
        bus_rot, ee_rot, target_rot = (quat_to_matrix(get(k)) for k in ("base_quat", "ee_quat", "observed_target_quat"))
        e_pos = get("observed_target_pos") - get("ee_pos")
        e_rot = rotation_log(target_rot @ np.swapaxes(ee_rot, -1, -2))  # inertial-frame rotation vectors to the target
        v, w = self.gain * e_pos, self.gain * e_rot
        v *= np.minimum(1.0, self.max_linear / np.maximum(np.linalg.norm(v, axis=1), 1e-12))[:, None]
        w *= np.minimum(1.0, self.max_angular / np.maximum(np.linalg.norm(w, axis=1), 1e-12))[:, None]
        u, s, vt = np.linalg.svd(generalized_jacobian(q, bus_rot, engine=engine))
        singular = s[:, -1] < self.sigma_min
        lam2 = np.where(singular, self.damping**2 * (1.0 - (s[:, -1] / self.sigma_min) ** 2), 0.0)
        twist = np.concatenate([v, w], axis=1)
        coef = (s / (s**2 + lam2[:, None])) * np.einsum("nji,nj->ni", u, twist)
        qdot = np.einsum("nji,nj->ni", vt, coef)  # damped least squares, vt^T @ coef
        finite = np.isfinite(qdot).all(1)
        qdot[~finite] = 0.0
        peak = np.abs(qdot).max(1)
        fast = peak > VMAX
        qdot[fast] *= (VMAX / peak[fast])[:, None]  # the same direction, at the speed limit
        # joint ranges: a joint that would pass its stop within the step stops at it
        q_next = q + qdot * CONTROL_DT
        over = (np.abs(q_next) > model.JOINT_LIMITS) & finite[:, None]
        qdot = np.where(over, (np.sign(q_next) * model.JOINT_LIMITS - q) / CONTROL_DT, qdot)
        filtered, avoid = clearance_filter(q, qdot, self.stop_distance, self.watch_distance, engine=engine)
        qdot = np.where(finite[:, None], filtered, qdot)
        avoid &= finite
        return qdot, {"singular": singular & finite, "joint_limit": over.any(1), "collision_avoid": avoid}

    def _act(self, infos: Sequence[Mapping[str, Any]]) -> Dict[str, np.ndarray]:
        qdot, acted = self.joint_rates_batch(infos)
        for i in range(self.n_envs):
            c = self.counts[i]
            c["steps"] += 1
            for k, v in acted.items():
                c[k] += int(v[i])
            self.status[i] = {"status": "servo", "planning_time": 0.0, **c}
        return {"manipulator": qdot / VMAX}


def gjm_prior(n_envs: int = 1, **gjm_kwargs: Any):
    """The generalized-Jacobian arm servo with the attitude PID on the bus (a pluggable expert
    like ``paper_prior``: ``expert={"class": "sb3_dacmp.experts.gjm_prior"}``)."""
    from .composite import CompositeExpert
    from .pid import PIDExpert

    return CompositeExpert(n_envs, experts={"manipulator": GeneralizedJacobianArmExpert(n_envs, **gjm_kwargs), "base": PIDExpert(n_envs)})
