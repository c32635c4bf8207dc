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

from envs.space_manipulator import collision, model
from envs.space_manipulator.kinematics import jacobian, quat_to_matrix, rotation_log
from envs.space_manipulator.momentum import momentum_matrices

from .base import ExpertPolicy

CONTROL_DT = 0.1
VMAX = model.JOINT_VELOCITY_LIMIT


def _skew(r: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])


def generalized_jacobian(q: np.ndarray, bus_rot: np.ndarray, fd_step: float = 1e-6) -> np.ndarray:
    """J* (6, 6) of the flange twist [v; w] (inertial frame) with respect to qdot, at zero
    momentum, from the momentum model (module docstring). The centre-of-mass Jacobian is taken
    by central differences of the model's centre of mass."""
    q = np.asarray(q, float)
    probes = np.concatenate([q[None], q + fd_step * np.eye(6), q - fd_step * np.eye(6)])
    i_sys, h, extra = momentum_matrices(probes, np.ones(len(probes)))
    com = extra["com"]
    j_c = (com[1:7] - com[7:13]).T / (2 * fd_step)  # (3, 6)
    w = -np.linalg.solve(i_sys[0], h[0])  # bus angular velocity per unit joint rate (bus frame)
    j = jacobian(q)  # fixed-base flange Jacobian (arm base frame = bus axes)
    r = extra["ee_pos"][0] - com[0]
    lin = j[:3] - j_c - _skew(r) @ w
    ang = j[3:] + w
    return np.concatenate([bus_rot @ lin, bus_rot @ ang])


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
        q = np.asarray(info["joint_angles"], float)
        bus_rot = quat_to_matrix(np.asarray(info["base_quat"], float))
        ee_rot = quat_to_matrix(np.asarray(info["ee_quat"], float))
        target_rot = quat_to_matrix(np.asarray(info["target_quat"], float))
        e_pos = np.asarray(info["target_pos"], float) - np.asarray(info["ee_pos"], float)
        e_rot = rotation_log(target_rot @ ee_rot.T)  # inertial-frame rotation vector to the target
        v = self.gain * e_pos
        w = self.gain * e_rot
        v *= min(1.0, self.max_linear / max(np.linalg.norm(v), 1e-12))
        w *= min(1.0, self.max_angular / max(np.linalg.norm(w), 1e-12))
        j = generalized_jacobian(q, bus_rot)
        u, s, vt = np.linalg.svd(j)
        acted = {"singular": bool(s[-1] < self.sigma_min), "joint_limit": False, "collision_avoid": False}
        lam2 = self.damping**2 * (1.0 - (s[-1] / self.sigma_min) ** 2) if acted["singular"] else 0.0
        qdot = vt.T @ ((s / (s**2 + lam2)) * (u.T @ np.concatenate([v, w])))  # damped least squares
        if not np.all(np.isfinite(qdot)):
            return np.zeros(6), acted
        peak = np.abs(qdot).max()
        if peak > VMAX:
            qdot *= VMAX / peak  # the same direction, at the speed limit
        # joint ranges: a joint that would pass its stop within the step stops at it
        q_next = q + qdot * CONTROL_DT
        over = np.abs(q_next) > model.JOINT_LIMITS
        if over.any():
            acted["joint_limit"] = True
            qdot[over] = (np.sign(q_next[over]) * model.JOINT_LIMITS[over] - q[over]) / CONTROL_DT
        qdot, acted["collision_avoid"] = self._avoid_collisions(q, qdot)
        return np.clip(qdot, -VMAX, VMAX), acted

    def _avoid_collisions(self, q: np.ndarray, qdot: np.ndarray) -> tuple:
        """Project qdot so that no watched pair's linearised clearance falls below stop_distance
        within the step (Gauss-Seidel over the pairs, Euclidean projection per pair)."""
        clear, grad = collision.clearance_jacobians(q[None])
        clear, grad = clear[0], grad[0]
        near = np.flatnonzero(clear < self.watch_distance)
        if not len(near):
            return qdot, False
        acted = False
        for _ in range(10):
            worst = 0.0
            for p in near[np.argsort(clear[near])]:
                g = grad[p]
                gg = g @ g
                if gg < 1e-12:
                    continue
                bound = (self.stop_distance - clear[p]) / CONTROL_DT  # d clearance / dt must be >= this
                deficit = bound - g @ qdot
                if deficit > 0:
                    qdot = qdot + deficit * g / gg
                    worst = max(worst, deficit)
                    acted = True
            if worst < 1e-9:
                break
        return qdot, acted

    def _act(self, infos: Sequence[Mapping[str, Any]]) -> Dict[str, np.ndarray]:
        out = np.zeros((self.n_envs, 6))
        for i, info in enumerate(infos):
            qdot, acted = self.joint_rates(info)
            out[i] = qdot / VMAX
            c = self.counts[i]
            c["steps"] += 1
            for k, v in acted.items():
                c[k] += int(v)
            self.status[i] = {"status": "servo", "planning_time": 0.0, **c}
        return {"manipulator": out}


def gjm_prior(n_envs: int = 1, **gjm_kwargs: Any):
    """The generalized-Jacobian arm servo with the attitude PID on the bus (a pluggable expert
    like ``paper_prior``: ``expert={"class": "sb3_dacmp.experts.gjm_prior"}``)."""
    from .composite import CompositeExpert
    from .pid import PIDExpert

    return CompositeExpert(n_envs, experts={"manipulator": GeneralizedJacobianArmExpert(n_envs, **gjm_kwargs), "base": PIDExpert(n_envs)})
