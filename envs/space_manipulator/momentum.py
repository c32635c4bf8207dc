"""Momentum of the free-floating system (Umetani & Yoshida 1989) and the batched backend built on it.

``system_momentum`` / ``system_inertia`` are independent of any simulator: they take each body's
centre-of-mass position, inertial-frame rotation and velocities, with masses and principal
inertias from ``model.link_inertials()``. ``MomentumBackend`` integrates the same model for a
batch of environments.
"""

from __future__ import annotations

from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from . import model
from .kinematics import quat_to_matrix


def system_momentum(com, rot, lin_vel, ang_vel, inertials: Sequence[model.Inertial] = None) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centre of mass c, linear momentum P and angular momentum L about c of the whole system.

    :param com: (n, 3) body centres of mass; ``rot``: (n, 3, 3) principal-axis rotations;
        ``lin_vel``/``ang_vel``: (n, 3) centre-of-mass and angular velocities (inertial frame)
    :param inertials: the bodies' inertials (default: bus, UR5 base, links 1-6 of the model)
    """
    inertials = model.link_inertials() if inertials is None else inertials
    m = np.array([i.mass for i in inertials])
    com, rot, v, w = (np.asarray(x, dtype=float) for x in (com, rot, lin_vel, ang_vel))
    c = (m[:, None] * com).sum(0) / m.sum()
    p = (m[:, None] * v).sum(0)
    diag = np.array([i.diag for i in inertials])
    # R diag(I) R^T w for every body
    spin = np.einsum("nij,nj,nkj,nk->ni", rot, diag, rot, w)
    l = (m[:, None] * np.cross(com - c, v)).sum(0) + spin.sum(0)
    return c, p, l


def system_inertia(com, rot, inertials: Sequence[model.Inertial] = None) -> np.ndarray:
    """Composite inertia (3, 3) of the system, as one rigid body, about its centre of mass."""
    inertials = model.link_inertials() if inertials is None else inertials
    m = np.array([i.mass for i in inertials])
    com, rot = np.asarray(com, float), np.asarray(rot, float)
    c = (m[:, None] * com).sum(0) / m.sum()
    total = np.zeros((3, 3))
    for k, inertial in enumerate(inertials):
        r = com[k] - c
        total += rot[k] @ np.diag(inertial.diag) @ rot[k].T + inertial.mass * (r @ r * np.eye(3) - np.outer(r, r))
    return total


# ============================================================================================
# Batched momentum-model backend
# ============================================================================================
# Constant model data, in the frames the kinematics uses: links 1..6 in their DH frames, the
# bus and the UR5 base in the bus frame.
_LINK_MASS = np.array(model.LINK_MASSES)
_LINK_COM = np.array(model.LINK_COMS)
_LINK_DIAG = np.array([model.link_inertia_diagonal(i) for i in range(6)])
_MOUNT = np.array(model.MOUNT_POS)


def _skew_sq(r: np.ndarray) -> np.ndarray:
    """|r|^2 E - r r^T (the parallel-axis term), batched over leading dimensions."""
    return np.einsum("...i,...i->...", r, r)[..., None, None] * np.eye(3) - r[..., :, None] * r[..., None, :]


def momentum_matrices(q: np.ndarray, bus_mass_scale: np.ndarray) -> Tuple[np.ndarray, np.ndarray, Dict[str, np.ndarray]]:
    """System inertia I (B, 3, 3) and coupling H (B, 3, 6) in the bus frame, about the system
    centre of mass, such that the angular momentum is L = I omega_bus + H qdot (with the linear
    momentum zero). Also returns kinematic by-products (flange pose, centre of mass).

    H_j = sum over links i >= j of [ m_i r_i x (z_j x (p_i - o_j)) + I_i z_j ], with r_i = p_i - c;
    the sums are accumulated from the tip (suffix sums) so no (link, joint) grid is formed.
    """
    from .kinematics import dh_frames

    frames = dh_frames(q)  # (B, 7, 4, 4) in the arm base frame
    rot = frames[:, 1:, :3, :3]  # link i = DH frame i
    origin = frames[:, :, :3, 3] + _MOUNT  # joint j+1 axis origin = DH frame j origin
    p = np.einsum("bnij,nj->bni", rot, _LINK_COM) + origin[:, 1:]  # link COMs (B, 6, 3)
    m_fixed = model.BUS_MASS * bus_mass_scale + model.UR5_BASE_MASS
    fixed_com = (model.UR5_BASE_MASS * (_MOUNT + np.array(model.UR5_BASE_COM)))[None] / m_fixed[:, None]
    total = m_fixed + _LINK_MASS.sum()
    c = (m_fixed[:, None] * fixed_com + np.einsum("n,bni->bi", _LINK_MASS, p)) / total[:, None]
    r = p - c[:, None]  # (B, 6, 3)
    inertia_links = np.einsum("bnij,nj,bnkj->bnik", rot, _LINK_DIAG, rot)  # (B, 6, 3, 3)
    # Fixed part: bus inertia (scaled) + UR5 base, moved to the system COM.
    bus_i = np.diag(model.BUS_INERTIA)[None] * bus_mass_scale[:, None, None] + np.diag(model.UR5_BASE_INERTIA)
    r_bus = -c
    r_base = _MOUNT + np.array(model.UR5_BASE_COM) - c
    i_sys = (
        bus_i
        + (model.BUS_MASS * bus_mass_scale)[:, None, None] * _skew_sq(r_bus)
        + model.UR5_BASE_MASS * _skew_sq(r_base)
        + (inertia_links + _LINK_MASS[None, :, None, None] * _skew_sq(r)).sum(1)
    )
    # Suffix sums over links i >= j.
    mr = _LINK_MASS[None, :, None] * r
    a_suf = np.cumsum((mr * r).sum(-1)[:, ::-1], 1)[:, ::-1]  # sum m |r|^2
    v_suf = np.cumsum(mr[:, ::-1], 1)[:, ::-1]  # sum m r
    q_suf = np.cumsum((mr[..., :, None] * r[..., None, :])[:, ::-1], 1)[:, ::-1]  # sum m r r^T
    i_suf = np.cumsum(inertia_links[:, ::-1], 1)[:, ::-1]  # sum I_i
    z = frames[:, :6, :3, 2]  # joint axes (B, 6, 3)
    s = origin[:, :6] - c[:, None]  # joint origins relative to the COM
    h = (
        z * a_suf[..., None]
        - z * np.einsum("bji,bji->bj", v_suf, s)[..., None]
        - np.einsum("bjik,bjk->bji", q_suf, z)
        + s * np.einsum("bji,bji->bj", v_suf, z)[..., None]
        + np.einsum("bjik,bjk->bji", i_suf, z)
    )  # (B, 6 joints, 3)
    flange = frames[:, 6]
    extra = {"com": c, "ee_pos": flange[:, :3, 3] + _MOUNT, "ee_rot": flange[:, :3, :3]}
    return i_sys, np.swapaxes(h, 1, 2), extra


def bus_coupling(q: np.ndarray, bus_mass_scale: Optional[np.ndarray] = None) -> np.ndarray:
    """The bus angular velocity each joint's unit rate induces, -I^-1 H (B, 3, 6), in the bus
    frame, for configurations ``q`` (B, 6): with the angular momentum zero, omega_bus = -I^-1 H
    qdot (the row-``a``, column-``j`` entry is rad/s of bus rate about bus axis ``a`` per rad/s of
    joint ``j``). ``bus_mass_scale`` (B,) defaults to the nominal bus (1)."""
    q = np.atleast_2d(np.asarray(q, float))
    scale = np.ones(len(q)) if bus_mass_scale is None else np.asarray(bus_mass_scale, float)
    i_sys, h, _ = momentum_matrices(q, scale)
    return -np.linalg.solve(i_sys, h)


def path_rotation(paths: np.ndarray) -> np.ndarray:
    """The bus rotation, as unit quaternions (x, y, z, w) in the bus frame, that each joint path of
    ``paths`` (B, T + 1, 6), or one path (T + 1, 6), leaves behind with zero angular momentum, no
    bus torque and the nominal bus mass (so the bus attitude after the path is R_before R(quat)).

    With L = 0 the bus turns by w = -I^-1 H dq (bus frame) per joint displacement dq, whatever the
    speed (the attitude a free-floating arm leaves is a property of the path, not of its timing):
    each segment q_k -> q_k+1 turns the bus by the rotation vector of w at its midpoint, the
    segments composed in order in the bus frame. A closed joint loop can leave the bus turned.
    """
    p = np.asarray(paths, float)
    single = p.ndim == 2
    p = p[None] if single else p
    if p.ndim != 3 or p.shape[2] != 6 or p.shape[1] < 2:
        raise ValueError(f"paths must be (B, T + 1, 6) or (T + 1, 6) joint angles with T >= 1, got shape {np.shape(paths)}")
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (len(p), 1))
    one = np.ones(len(p))
    for k in range(p.shape[1] - 1):
        dq = p[:, k + 1] - p[:, k]
        i_sys, h, _ = momentum_matrices(0.5 * (p[:, k] + p[:, k + 1]), one)
        w = -np.linalg.solve(i_sys, np.einsum("bij,bj->bi", h, dq)[..., None])[..., 0]
        ang = np.linalg.norm(w, axis=1, keepdims=True)
        axis = np.divide(w, ang, out=np.zeros_like(w), where=ang > 0)
        quat = _quat_mul(quat, np.concatenate([axis * np.sin(ang / 2), np.cos(ang / 2)], 1))
    quat = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    return quat[0] if single else quat


def path_attitude(paths: np.ndarray) -> np.ndarray:
    """The bus rotation angle (rad) of :func:`path_rotation`: what each joint path of ``paths``
    (B, T + 1, 6), or one path (T + 1, 6), leaves behind with zero momentum and no bus torque."""
    quat = np.atleast_2d(path_rotation(paths))
    out = 2 * np.arccos(np.clip(np.abs(quat[:, 3]), 0.0, 1.0))
    return out[0] if np.ndim(paths) == 2 else out


def straight_path_rotation(q0: np.ndarray, q1: np.ndarray, n: int = 10) -> np.ndarray:
    """Row by row, the bus rotation (unit quaternion, :func:`path_rotation`) of the straight
    joint path from ``q0[b]`` to ``q1[b]`` (both (B, 6)) cut into ``n`` equal segments;
    ``kernels.straight_path_rotations`` is its compiled twin (the env's attitude forecast)."""
    q0, q1 = np.atleast_2d(np.asarray(q0, float)), np.atleast_2d(np.asarray(q1, float))
    if q0.shape != q1.shape or q0.shape[1:] != (6,):
        raise ValueError(f"q0 and q1 must both be (B, 6) joint angles, got {q0.shape} and {q1.shape}")
    s = np.linspace(0.0, 1.0, n + 1)[None, :, None]
    return path_rotation(q0[:, None] + s * (q1 - q0)[:, None])


def straight_path_attitude(q0: np.ndarray, q1: np.ndarray, n: int = 10) -> np.ndarray:
    """The bus rotation angle (rad) a straight joint-space motion from ``q0`` (6,) to each row of
    ``q1`` (C, 6) leaves behind (``path_attitude`` of the straight path cut into ``n`` equal
    segments). ``kernels.straight_path_attitude`` is the compiled twin the env uses to pick an
    attitude-friendly goal configuration (``goal_choice="attitude"``).
    """
    q0 = np.asarray(q0, float)
    q1 = np.atleast_2d(np.asarray(q1, float))
    s = np.linspace(0.0, 1.0, n + 1)[None, :, None]
    return path_attitude(q0[None, None] + s * (q1 - q0[None])[:, None])


GOAL_CHOICES = ("nearest", "attitude", "attitude:T", "attitude:T:R")


def goal_rule(goal_choice) -> tuple:
    """``goal_choice`` as (kind, threshold, reach): ``"nearest"`` -> ("nearest", None, None),
    ``"attitude"`` -> ("attitude", 0.0, None), ``"attitude:T"`` (T in rad, >= 0) -> ("attitude", T,
    None): the nearest solution unless its straight path turns the bus by T or more, then the
    least-turning one; ``"attitude:T:R"`` (R in rad, > 0) -> ("attitude", T, R): the same among
    the solutions within reach — no joint farther than R from the start — where any is (the
    nearest always is then; a joint-space path of 6 rad or more cannot be walked at the 2 rad/s
    limit in 30 steps of 0.1 s, and a least-turning solution far out is one the arm never gets to)."""
    if goal_choice == "nearest":
        return "nearest", None, None
    if goal_choice == "attitude":
        return "attitude", 0.0, None
    if isinstance(goal_choice, str) and goal_choice.startswith("attitude:"):
        parts = goal_choice.split(":")[1:]
        try:
            values = [float(v) for v in parts]
        except ValueError:
            values = [float("nan")]
        if len(values) in (1, 2) and all(np.isfinite(values)) and values[0] >= 0 and (len(values) == 1 or values[1] > 0):
            return "attitude", values[0], values[1] if len(values) == 2 else None
    raise ValueError(f"goal_choice must be 'nearest', 'attitude' or 'attitude:T' with T >= 0 in rad (the nearest goal "
                     f"unless its straight path turns the bus by T or more), or 'attitude:T:R' with R > 0 in rad (the same "
                     f"among the goals no joint of which is farther than R from the start, where any is), got {goal_choice!r}")


def check_goal_choice(goal_choice) -> str:
    goal_rule(goal_choice)
    return goal_choice


def pick_goal(q0: np.ndarray, candidates: Sequence[np.ndarray], goal_choice: str = "nearest"):
    """The goal configuration among collision-free IK ``candidates`` (nearest first, as
    ``kinematics.ik_candidates`` orders them) of a start ``q0``, or None if there are none:
    ``"nearest"`` the first; ``"attitude"`` the one whose straight joint-space path from ``q0``
    turns the bus least (``straight_path_attitude``, compiled; ties to the nearer);
    ``"attitude:T"`` the first unless its path turns the bus by T rad or more, then as ``"attitude"``;
    ``"attitude:T:R"`` as ``"attitude:T"`` among the candidates within R rad of ``q0`` on every
    joint, where any is."""
    if not len(candidates):
        return None
    return candidates[int(goal_order(q0, candidates, goal_choice)[0])]


def goal_order(q0: np.ndarray, candidates, goal_choice: str = "nearest") -> np.ndarray:
    """The order in which a planner tries the ``candidates`` (indices; nearest first as given):
    the given order under ``"nearest"`` and under ``"attitude:T"`` when the nearest turns the bus
    by less than T, else by straight-path bus rotation (stable); under ``"attitude:T:R"`` the
    candidates within reach first, in that order among themselves, then the others as given. Its
    first index is ``pick_goal``'s."""
    kind, threshold, reach = goal_rule(goal_choice)
    n = len(candidates)
    if kind == "nearest" or n < 2:
        return np.arange(n)
    within = np.arange(n)
    if reach is not None:
        far = np.abs(np.atleast_2d(np.asarray(candidates, float)) - np.asarray(q0, float)).max(1) > reach
        if far.all():  # none within reach: the rule among all of them
            far[:] = False
        within = np.flatnonzero(~far)
    cost = attitude_costs(q0, np.atleast_2d(np.asarray(candidates, float))[within])
    first = within if cost[0] < threshold else within[np.argsort(cost, kind="stable")]
    return np.concatenate([first, np.setdiff1d(np.arange(n), within)]) if len(within) < n else first


def attitude_costs(q0: np.ndarray, candidates, mass_scale: float = 1.0) -> np.ndarray:
    """``straight_path_attitude(q0, candidates, n=10)``, compiled (``kernels.straight_path_attitude``);
    ``mass_scale``: the bus mass and inertia as a multiple of nominal (the compiled path only)."""
    from . import kernels

    cands = np.ascontiguousarray(np.atleast_2d(np.asarray(candidates, dtype=np.float64)))
    cost = np.empty(len(cands))
    kernels.straight_path_attitude(np.ascontiguousarray(q0, dtype=np.float64), cands, 10, cost, float(mass_scale))
    return cost


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack(
        [aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
         aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], -1)


class MomentumBackend:
    """Batched free-floating dynamics under kinematic joint-velocity control, exact in momentum.

    With the commanded joint velocities realised, the state of env b is (q, bus attitude, L):
    the linear momentum is zero, so the system centre of mass never moves (the bus position
    follows from it), and the angular momentum L about it changes only by the bus torque,
    dL/dt = R tau_body. The bus angular velocity (bus frame) solves I(q) omega = R^T L - H(q) qdot.
    A control step holds qdot, so q(t) = q0 + qdot t; (bus quaternion, L) are integrated with one
    classical RK4 step per straight joint segment (model evaluated at its start, midpoint and
    end; measured: one RK4 step per 0.1 s matched PyBullet at 1 kHz within
    6e-4 rad). Torque given per substep (impulses) enters through its mean over the step, which
    keeps the angular impulse exact.

    Contacts (``contacts=True``, default) are one-sided kinematic stops (``contact.py``): where
    the commanded motion would drive the arm into the bus, a panel or itself, the joint path
    is changed instead, substep by substep; the bus then follows that piecewise-straight path
    exactly as it follows a free one, so the total angular momentum still changes only by the
    bus torque. Contact pairs are those touched at any time in the step. ``contacts=False``
    lets links pass through obstacles (flagged at the end of the step only): the old model, for
    comparisons. The applied joint torques are not modelled (``joint_torques`` is NaN).
    """

    name = "momentum"
    vectorized = True

    ENGINES = ("numba", "numpy")

    def __init__(self, num_envs: int = 1, control_dt: float = 0.1, n_substeps: int = 100, contacts: bool = True,
                 engine: str = "numba"):
        if not isinstance(contacts, (bool, np.bool_)):
            raise ValueError(f"contacts must be True or False, got {contacts!r}")
        self.num_envs = num_envs
        self.control_dt = control_dt
        self.n_substeps = n_substeps  # resolution of per-substep torque profiles (impulses)
        self.contacts_enabled = bool(contacts)
        n = num_envs
        self.q = np.tile(model.HOME_JOINT_ANGLES, (n, 1))
        self.qdot = np.zeros((n, 6))
        self.quat = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
        self.L = np.zeros((n, 3))
        self.com0 = np.zeros((n, 3))  # inertial position of the system COM (fixed)
        self.mass_scale = np.ones(n)
        self._cache = None
        self._end = None  # (q, momentum_matrices(q)) at the end of the last step
        self._clear = None  # clearances at q (contacts): reused as the next step's start
        self._touched = None  # (B, N_PAIRS) pairs in contact during the last step
        from .collision import N_PAIRS

        # Compiled engine: the model at the current q (valid where _model_ok), clearances there.
        self._i0, self._h0 = np.zeros((n, 3, 3)), np.zeros((n, 3, 6))
        self._com, self._ee_pos, self._ee_rot = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3, 3))
        self._model_ok = np.zeros(n, bool)
        self._clear_c = np.zeros((n, N_PAIRS))
        self._clear_ok = np.zeros(n, bool)
        self._com0_due = np.zeros(n, bool)  # reset envs whose com0 the next refresh sets
        self.engine = engine

    @property
    def engine(self) -> str:
        """``"numba"``: the compiled kernels (``kernels.py``), one compiled loop over the batch
        per step; ``"numpy"``: the reference implementation they are tested against. May be
        switched between steps (the caches of both are dropped)."""
        return self._engine

    @engine.setter
    def engine(self, value: str) -> None:
        if value not in self.ENGINES:
            raise ValueError(f"engine must be one of {self.ENGINES}, got {value!r}")
        due = np.flatnonzero(self._com0_due)
        if len(due):  # reset envs whose com0 the compiled engine had not set yet
            self.com0[due] = momentum_matrices(self.q[due], self.mass_scale[due])[2]["com"]
            self._com0_due[due] = False
        self._engine = value
        self._model_ok[:] = self._clear_ok[:] = False
        self._cache = self._end = self._clear = None

    def reset(self, i: int, q0: np.ndarray) -> None:
        self.q[i] = q0
        self.qdot[i] = 0.0
        self.quat[i] = (0.0, 0.0, 0.0, 1.0)
        self.L[i] = 0.0
        if self.engine == "numpy":
            _, _, extra = momentum_matrices(self.q[i : i + 1], self.mass_scale[i : i + 1])
            self.com0[i] = extra["com"][0]
        else:  # the compiled engine takes com0 from its model refresh, for all reset envs at once
            self._com0_due[i] = True
        self._cache = None
        self._end = None
        self._clear = None
        self._touched = None
        self._model_ok[i] = self._clear_ok[i] = False

    def set_bus_mass_scale(self, i: int, scale: float) -> None:
        self.mass_scale[i] = scale
        self._cache = None
        self._end = None
        self._model_ok[i] = False

    STATE_KEYS = ("q", "qdot", "quat", "L", "com0", "mass_scale")

    def get_state(self) -> Dict[str, np.ndarray]:
        """Copies of the integrated state (enough to continue the simulation exactly)."""
        if self._com0_due.any():
            self._refresh_compiled(False)
        return {k: np.array(getattr(self, k), float) for k in self.STATE_KEYS}

    def set_state(self, state: Dict[str, np.ndarray]) -> None:
        """Restore a ``get_state`` dict (same batch size); every cache is dropped."""
        missing = sorted(set(self.STATE_KEYS) - set(state))
        if missing:
            raise ValueError(f"state is missing {missing}; expected the keys {self.STATE_KEYS}")
        for k in self.STATE_KEYS:
            value = np.array(state[k], float)
            if value.shape != np.shape(getattr(self, k)):
                raise ValueError(f"state[{k!r}] has shape {value.shape}, expected {np.shape(getattr(self, k))}")
            setattr(self, k, value)
        self._model_ok[:] = self._clear_ok[:] = self._com0_due[:] = False
        self._cache = self._end = self._clear = self._touched = None

    def _refresh_compiled(self, clearances: bool) -> None:
        """Recompute the compiled engine's model (and clearances) where a reset invalidated it."""
        from . import kernels

        bad = np.flatnonzero(~self._model_ok)
        if len(bad):
            out = [np.empty((len(bad),) + a.shape[1:]) for a in (self._i0, self._h0, self._com, self._ee_pos, self._ee_rot)]
            kernels.batch_momentum(np.ascontiguousarray(self.q[bad]), np.ascontiguousarray(self.mass_scale[bad]), *out)
            for dst, src in zip((self._i0, self._h0, self._com, self._ee_pos, self._ee_rot), out):
                dst[bad] = src
            self._model_ok[bad] = True
        due = np.flatnonzero(self._com0_due)
        if len(due):  # envs reset since the last refresh: still at their reset configuration
            self.com0[due] = self._com[due]
            self._com0_due[due] = False
        bad = np.flatnonzero(~self._clear_ok) if clearances else []
        if len(bad):
            out = np.empty((len(bad), self._clear_c.shape[1]))
            kernels.batch_clearances(np.ascontiguousarray(self.q[bad]), out)
            self._clear_c[bad] = out
            self._clear_ok[bad] = True

    def _step_compiled(self, qdot: np.ndarray, tau: np.ndarray) -> None:
        from . import contact, kernels

        self._refresh_compiled(self.contacts_enabled)
        n = self.num_envs
        self.q = np.ascontiguousarray(self.q, dtype=float)
        self.quat = np.ascontiguousarray(self.quat, dtype=float)
        self.L = np.ascontiguousarray(self.L, dtype=float)
        qdot_out = np.empty((n, 6))
        touched = np.zeros((n, self._clear_c.shape[1]), bool)
        bent = np.zeros(n, bool)
        kernels.step_batch(self.q, np.ascontiguousarray(qdot), self.quat, self.L, np.ascontiguousarray(tau),
                           np.ascontiguousarray(self.mass_scale, dtype=float), float(self.control_dt), contact.N_SUB,
                           self.contacts_enabled, self._clear_c, self._i0, self._h0, qdot_out, touched, bent,
                           self._com, self._ee_pos, self._ee_rot)
        self.qdot = qdot_out
        self._touched = touched if self.contacts_enabled else None
        self._cache = None
        self._end = None

    def in_collision(self, env_indices: np.ndarray, q: np.ndarray) -> np.ndarray:
        q = np.ascontiguousarray(np.asarray(q, float).reshape(-1, 6))
        if self.engine == "numba":
            from . import kernels
            from .collision import N_PAIRS

            out = np.empty((len(q), N_PAIRS))
            kernels.batch_clearances(q, out)
            return (out <= 0).any(1)
        from .collision import in_collision

        return in_collision(q)

    def _omega_body(self, i_sys, h, quat, L, qdot):
        rot = quat_to_matrix(quat)
        rhs = np.einsum("bji,bj->bi", rot, L) - np.einsum("bij,bj->bi", h, qdot)
        return np.linalg.solve(i_sys, rhs[..., None])[..., 0]

    def _segment(self, quat, L, q0, qdot, dt, tau, scale, start=None):
        """One RK4 step of (bus quaternion, L) along the straight joint segment q0 + qdot t,
        t in [0, dt] (dt a scalar or one duration per env). Returns the new quaternion and L
        and the model at the segment's end."""
        dtc = np.asarray(dt, float).reshape(-1, 1) if np.ndim(dt) else dt
        if start is None:
            start = momentum_matrices(q0, scale)[:2]
        end = momentum_matrices(q0 + qdot * dtc, scale)
        mats = [start, momentum_matrices(q0 + qdot * 0.5 * dtc, scale)[:2], end[:2]]

        def f(k, quat, L):
            i_sys, h = mats[k]
            w = self._omega_body(i_sys, h, quat, L, qdot)
            dquat = 0.5 * _quat_mul(quat, np.concatenate([w, np.zeros((len(w), 1))], -1))
            dL = np.einsum("bij,bj->bi", quat_to_matrix(quat), tau)
            return dquat, dL

        k1 = f(0, quat, L)
        k2 = f(1, quat + 0.5 * dtc * k1[0], L + 0.5 * dtc * k1[1])
        k3 = f(1, quat + 0.5 * dtc * k2[0], L + 0.5 * dtc * k2[1])
        k4 = f(2, quat + dtc * k3[0], L + dtc * k3[1])
        quat = quat + dtc / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        quat = quat / np.linalg.norm(quat, axis=-1, keepdims=True)
        L = L + dtc / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        return quat, L, end

    def step(self, qdot: np.ndarray, torques: np.ndarray) -> np.ndarray:
        dt = self.control_dt
        tau = np.asarray(torques, float)
        if tau.ndim == 3:
            tau = tau.mean(1)
        qdot = np.array(qdot, dtype=float)
        if self.engine == "numba":
            self._step_compiled(qdot, tau)
            return np.full((self.num_envs, 6), np.nan)
        q0 = self.q
        if self._end is not None and np.array_equal(self._end[0], q0):
            start = self._end[1][:2]  # the previous step's end-point evaluation
        else:
            start = momentum_matrices(q0, self.mass_scale)[:2]
        bent = np.zeros(self.num_envs, bool)
        if self.contacts_enabled:
            from . import contact

            path = contact.sweep(q0, qdot, dt, self._clear)
            self._clear, self._touched = path["clearance"], path["touched"]
            bent = path["constrained"]
        if not bent.any():
            quat, L, end = self._segment(self.quat, self.L, q0, qdot, dt, tau, self.mass_scale, start)
            q_end = q0 + qdot * dt
        else:
            quat, L = self.quat.copy(), self.L.copy()
            q_end = path["q"]  # the sweep's end; the runs below retrace the same path
            straight = np.flatnonzero(~bent)
            i_end = np.empty((self.num_envs, 3, 3))
            h_end = np.empty((self.num_envs, 3, 6))
            extra = {"com": np.empty((self.num_envs, 3)), "ee_pos": np.empty((self.num_envs, 3)), "ee_rot": np.empty((self.num_envs, 3, 3))}

            def store(rows, e):
                i_end[rows], h_end[rows] = e[0], e[1]
                for k in extra:
                    extra[k][rows] = e[2][k]

            if len(straight):
                st = (start[0][straight], start[1][straight])
                quat[straight], L[straight], e = self._segment(
                    quat[straight], L[straight], q0[straight], qdot[straight], dt, tau[straight], self.mass_scale[straight], st)
                store(straight, e)
            # Constrained envs: runs of equal substep velocity, integrated run by run.
            bent_idx = np.flatnonzero(bent)
            vel = path["velocities"]
            h = dt / vel.shape[1]
            runs = []
            for b in bent_idx:
                change = np.flatnonzero(np.abs(np.diff(vel[b], axis=0)).max(1) > 0) + 1
                edges = np.concatenate([[0], change, [vel.shape[1]]])
                runs.append([(vel[b, lo], (hi - lo) * h) for lo, hi in zip(edges[:-1], edges[1:])])
            qb = q0[bent_idx].copy()
            pos = np.zeros(len(bent_idx), int)
            mats = (start[0][bent_idx], start[1][bent_idx])
            while True:
                sel = np.flatnonzero([p < len(r) for p, r in zip(pos, runs)])
                if not len(sel):
                    break
                rows = bent_idx[sel]
                v_r = np.stack([runs[k][pos[k]][0] for k in sel])
                d_r = np.array([runs[k][pos[k]][1] for k in sel])
                quat[rows], L[rows], e = self._segment(
                    quat[rows], L[rows], qb[sel], v_r, d_r, tau[rows], self.mass_scale[rows], (mats[0][sel], mats[1][sel]))
                qb[sel] = qb[sel] + v_r * d_r[:, None]
                mats[0][sel], mats[1][sel] = e[0], e[1]
                last = np.array([pos[k] + 1 == len(runs[k]) for k in sel])
                if last.any():
                    store(rows[last], (e[0][last], e[1][last], {k: v[last] for k, v in e[2].items()}))
                pos[sel] += 1
            end = (i_end, h_end, extra)
        self.quat, self.L = quat, L
        self.q = q_end
        # The joint velocity at the end of the step (the last substep's, where a contact bent it).
        self.qdot = path["velocities"][:, -1].copy() if bent.any() else qdot
        self._cache = None
        self._end = (self.q.copy(), end)
        return np.full((self.num_envs, 6), np.nan)

    def state(self) -> Dict[str, np.ndarray]:
        if self._cache is None:
            if self.engine == "numba":
                self._refresh_compiled(False)
                i_sys, h = self._i0, self._h0
                extra = {"com": self._com, "ee_pos": self._ee_pos, "ee_rot": self._ee_rot}
            elif self._end is not None and np.array_equal(self._end[0], self.q):
                i_sys, h, extra = self._end[1]
            else:
                i_sys, h, extra = momentum_matrices(self.q, self.mass_scale)
            rot = quat_to_matrix(self.quat)
            w_body = self._omega_body(i_sys, h, self.quat, self.L, self.qdot)
            bus_pos = self.com0 - np.einsum("bij,bj->bi", rot, extra["com"])
            self._cache = {
                "q": self.q.copy(),
                "qdot": self.qdot.copy(),
                "bus_pos": bus_pos,
                "bus_quat": self.quat.copy(),
                "bus_ang_vel": np.einsum("bij,bj->bi", rot, w_body),
                "ee_pos": bus_pos + np.einsum("bij,bj->bi", rot, extra["ee_pos"]),
                "ee_rot": rot @ extra["ee_rot"],
            }
        return self._cache

    def contacts(self) -> List[List[Tuple[str, str]]]:
        """Contact pairs per env: touched at any time in the last step (with contacts), or at
        its end (without)."""
        from .collision import contact_pairs, pair_names

        if self.contacts_enabled and self._touched is not None:
            hit = self._touched.any(1).tolist()  # one call for the batch, not one per env
            return [pair_names(t) if h else [] for t, h in zip(self._touched, hit)]
        if self.engine == "numba":  # the end-of-step pairs from the compiled clearances
            from . import kernels
            from .collision import N_PAIRS

            clear = np.empty((self.num_envs, N_PAIRS))
            kernels.batch_clearances(np.ascontiguousarray(self.q, dtype=float), clear)
            return [pair_names(c <= 0) if (c <= 0).any() else [] for c in clear]
        return contact_pairs(self.q)

    def close(self) -> None:
        pass
