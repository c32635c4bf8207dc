"""Trajectory-optimisation expert: what the physics allows (issue 33).

For an episode's target, a direct-multiple-shooting optimal-control problem over the remaining
control steps, solved with IPOPT through CasADi:

* **states** x_k = (q, bus quaternion, angular momentum L about the system centre of mass), the
  state of the project's momentum model (``envs.space_manipulator.momentum``); **controls**
  u_k = (joint velocities, bus torque in the bus frame), held over each 0.1 s step, within the
  paper's bounds (+-2 rad/s, +-0.1 N m), the joint limits as state bounds;
* **dynamics**: the momentum backend's own step — one classical RK4 step of (quaternion, L)
  along the straight joint segment, with the model evaluated at the segment's start, midpoint
  and end — written symbolically here from the same equations (Umetani & Yoshida 1989:
  L = I(q) omega_bus + H(q) qdot, dL/dt = R tau). Chosen over Pinocchio's free-flyer model
  because the optimiser must plan on *the* model the training backend integrates (same link
  inertias, same mount, same integrator), and ``tests/test_trajopt.py`` checks the symbolic model
  and step against ``momentum_matrices`` and ``MomentumBackend`` to round-off;
* **success**: on the final ``hold`` steps (the paper's 10) the flange within ``margin`` times
  the position / orientation thresholds and the bus within ``margin`` times the attitude
  threshold, as constraints softened by slacks with an exact (L1) penalty, so that a solve from
  any state returns a plan and the penalty only bites where the thresholds cannot be met;
* **clearance**: every arm capsule as a chain of spheres; each sphere keeps ``clearance``
  metres from the bus cube and panels (a smoothed box distance) and from the spheres of the
  non-adjacent links and the UR5 base, at every node and at the midpoint of every step;
* **objective**: the slacks' penalty, the bus attitude over the whole path (a still bus is what
  the thresholds need and what a space engineer wants), the pose error in the final window, and
  small penalties on joint accelerations and torque.

The plan is judged by simulating it on the momentum backend (with contacts) and reading the
errors with the task's own functions — not by the optimiser's claim. ``TrajOptExpert`` executes
it open loop (``replan_every=0``) or re-solves from the measured state every ``replan_every``
steps over the remaining horizon (receding / shrinking horizon).

Needs the ``trajopt`` extra (``pip install sb3_dacmp[trajopt]``: CasADi, with IPOPT bundled).
"""

from __future__ import annotations

import inspect
import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import numpy as np

from envs.space_manipulator import model, task
from envs.space_manipulator.kinematics import quat_to_matrix

from ..checks import check_int
from .base import ExpertPolicy

CONTROL_DT = 0.1
EPISODE_STEPS = 50
VMAX = model.JOINT_VELOCITY_LIMIT
TAU_MAX = model.BUS_TORQUE_LIMIT
NX, NU = 13, 9  # state (q 6, quaternion 4, L 3), control (qdot 6, torque 3)


def _casadi():
    from sb3_dacmp.optional import require

    return require("casadi", "trajopt")


# ============================================================================================
# The momentum model, symbolically
# ============================================================================================
def _dh(ca, theta, i: int):
    ct, st = ca.cos(theta), ca.sin(theta)
    al, a, d = model.DH_ALPHA[i], model.DH_A[i], model.DH_D[i]
    c_al, s_al = math.cos(al), math.sin(al)
    return ca.vertcat(
        ca.horzcat(ct, -st * c_al, st * s_al, a * ct),
        ca.horzcat(st, ct * c_al, -ct * s_al, a * st),
        ca.horzcat(0, s_al, c_al, d),
        ca.horzcat(0, 0, 0, 1),
    )


def _frames(ca, q) -> List[Any]:
    """DH frames 0..6 (4x4) in the arm base frame."""
    out = [ca.SX.eye(4)]
    for i in range(6):
        out.append(ca.mtimes(out[-1], _dh(ca, q[i], i)))
    return out


def _skew_sq(ca, r):
    return ca.dot(r, r) * ca.SX.eye(3) - ca.mtimes(r, r.T)


def symbolic_momentum(ca, q, mass_scale=1.0):
    """I (3x3), H (3x6), centre of mass, flange position and rotation, all in the bus frame,
    for symbolic joint angles ``q`` — the equations of ``momentum.momentum_matrices``."""
    frames = _frames(ca, q)
    mount = ca.DM(model.MOUNT_POS)
    rots = [frames[i + 1][:3, :3] for i in range(6)]
    origins = [frames[j][:3, 3] + mount for j in range(7)]
    p = [ca.mtimes(rots[i], ca.DM(model.LINK_COMS[i])) + origins[i + 1] for i in range(6)]
    m_bus = model.BUS_MASS * mass_scale
    m_fixed = m_bus + model.UR5_BASE_MASS
    base_com = mount + ca.DM(model.UR5_BASE_COM)
    total = m_fixed + sum(model.LINK_MASSES)
    c = (model.UR5_BASE_MASS * base_com + sum(model.LINK_MASSES[i] * p[i] for i in range(6))) / total
    inertia = [ca.mtimes([rots[i], ca.diag(ca.DM(model.link_inertia_diagonal(i))), rots[i].T]) for i in range(6)]
    i_sys = (ca.diag(ca.DM(model.BUS_INERTIA)) * mass_scale + ca.diag(ca.DM(model.UR5_BASE_INERTIA))
             + m_bus * _skew_sq(ca, -c) + model.UR5_BASE_MASS * _skew_sq(ca, base_com - c))
    for i in range(6):
        i_sys = i_sys + inertia[i] + model.LINK_MASSES[i] * _skew_sq(ca, p[i] - c)
    cols = []
    for j in range(6):
        z, o = frames[j][:3, 2], origins[j]
        col = ca.SX.zeros(3)
        for i in range(j, 6):
            r = p[i] - c
            col = col + model.LINK_MASSES[i] * ca.cross(r, ca.cross(z, p[i] - o)) + ca.mtimes(inertia[i], z)
        cols.append(col)
    return i_sys, ca.horzcat(*cols), c, frames[6][:3, 3] + mount, frames[6][:3, :3]


def _inv3(ca, a):
    """Inverse of a 3x3 matrix by its adjugate (a smaller expression than a symbolic solve)."""
    cof = [[a[(i + 1) % 3, (j + 1) % 3] * a[(i + 2) % 3, (j + 2) % 3] - a[(i + 1) % 3, (j + 2) % 3] * a[(i + 2) % 3, (j + 1) % 3]
            for j in range(3)] for i in range(3)]
    det = a[0, 0] * cof[0][0] + a[0, 1] * cof[0][1] + a[0, 2] * cof[0][2]
    return ca.vertcat(*[ca.horzcat(*[cof[j][i] for j in range(3)]) for i in range(3)]) / det


def _quat_matrix(ca, quat):
    x, y, z, w = (quat[i] / ca.norm_2(quat) for i in range(4))
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
        ca.horzcat(2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
        ca.horzcat(2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)),
    )


def _quat_times_omega(ca, quat, w):
    """quat (x) (w, 0), the quaternion product the backend integrates."""
    ax, ay, az, aw = (quat[i] for i in range(4))
    bx, by, bz = (w[i] for i in range(3))
    return ca.vertcat(aw * bx + ay * bz - az * by, aw * by - ax * bz + az * bx,
                      aw * bz + ax * by - ay * bx, -ax * bx - ay * by - az * bz)


@dataclass
class SymbolicModel:
    """CasADi functions of the momentum model (built once per process and mass scale).

    ``momentum(q) -> (I, H, com, ee_pos, ee_rot)``; ``step(x, u) -> x_next`` (the backend's RK4
    step); ``pose(x, com0) -> (flange position, flange rotation, bus rotation)`` in the inertial
    frame; ``spheres(q) -> (n_spheres, 3)`` centres in the bus frame.
    """

    mass_scale: float = 1.0
    momentum: Any = None
    step: Any = None
    pose: Any = None
    spheres: Any = None
    sphere_radius: np.ndarray = None
    sphere_body: np.ndarray = None

    def __post_init__(self):
        ca = _casadi()
        q = ca.SX.sym("q", 6)
        i_sys, h, c, ee_p, ee_r = symbolic_momentum(ca, q, self.mass_scale)
        self.momentum = ca.Function("momentum", [q], [i_sys, h, c, ee_p, ee_r])
        x, u = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
        self.step = ca.Function("step", [x, u], [self._rk4(ca, x, u)])
        com0 = ca.SX.sym("com0", 3)
        rot = _quat_matrix(ca, x[6:10])
        _, _, c_x, p_x, r_x = self.momentum(x[:6])
        self.pose = ca.Function("pose", [x, com0], [com0 + ca.mtimes(rot, p_x - c_x), ca.mtimes(rot, r_x), rot])
        centres, radius, body = _sphere_model(ca, q)
        self.spheres = ca.Function("spheres", [q], [centres])
        self.sphere_radius, self.sphere_body = radius, body

    def _rk4(self, ca, x, u):
        q0, quat, L = x[:6], x[6:10], x[10:13]
        qd, tau = u[:6], u[6:9]
        dt = CONTROL_DT
        mats = [self.momentum(q0 + qd * s * dt)[:2] for s in (0.0, 0.5, 1.0)]

        def f(k, quat, L):
            i_sys, h = mats[k]
            rot = _quat_matrix(ca, quat)
            w = ca.mtimes(_inv3(ca, i_sys), ca.mtimes(rot.T, L) - ca.mtimes(h, qd))
            return 0.5 * _quat_times_omega(ca, quat, w), ca.mtimes(rot, tau)

        k1 = f(0, quat, L)
        k2 = f(1, quat + 0.5 * dt * k1[0], L + 0.5 * dt * k1[1])
        k3 = f(1, quat + 0.5 * dt * k2[0], L + 0.5 * dt * k2[1])
        k4 = f(2, quat + dt * k3[0], L + dt * k3[1])
        quat_n = quat + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0])
        L_n = L + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1])
        return ca.vertcat(q0 + qd * dt, quat_n / ca.norm_2(quat_n), L_n)


def _sphere_model(ca, q):
    """Sphere centres (bus frame) covering every arm capsule: spheres of the capsule's radius,
    spaced at most one radius apart along its segment. Body indices as ``collision.BODY_NAMES``
    (2..7: links 1..6)."""
    frames = _frames(ca, q)
    mount = ca.DM(model.MOUNT_POS)
    centres, radius, body = [], [], []
    for i, shapes in enumerate(model.LINK_SHAPES):
        rot, org = frames[i + 1][:3, :3], frames[i + 1][:3, 3] + mount
        for cap in shapes:
            a, b = cap.segment()
            n = max(1, int(math.ceil(np.linalg.norm(b - a) / cap.radius)))
            for s in np.linspace(0.0, 1.0, n + 1):
                centres.append(ca.mtimes(rot, ca.DM(a + s * (b - a))) + org)
                radius.append(cap.radius)
                body.append(i + 2)
    return ca.horzcat(*centres).T, np.array(radius), np.array(body)


def _fixed_spheres() -> Tuple[np.ndarray, np.ndarray]:
    """Spheres covering the UR5 base capsule (body 1), bus frame."""
    a, b = (np.array(p) + np.array(model.MOUNT_POS) for p in model.UR5_BASE_SHAPE.segment())
    r = model.UR5_BASE_SHAPE.radius
    n = max(1, int(math.ceil(np.linalg.norm(b - a) / r)))
    return np.array([a + s * (b - a) for s in np.linspace(0, 1, n + 1)]), np.full(n + 1, r)


def _boxes() -> Tuple[np.ndarray, np.ndarray]:
    """Centres and half sizes of the bus cube and the panels; each boom as the box around it."""
    centres, halves = [], []
    for shape in model.bus_shapes():
        if isinstance(shape, model.Box):
            centres.append(np.array(shape.center, float))
            halves.append(np.array(shape.size, float) / 2)
        else:
            a, b = (np.array(p, float) for p in (shape.start, shape.end))
            centres.append((a + b) / 2)
            halves.append(np.abs(b - a) / 2 + shape.radius)
    return np.array(centres), np.array(halves)


SMOOTH = 200.0  # 1/m: sharpness of the smoothed box distance (softplus); overestimates by <= log(2)/SMOOTH = 3.5 mm


def _box_distance(ca, p, centre, half):
    """Smoothed distance from point ``p`` to an axis-aligned box (0 inside; >= the true distance,
    by at most sqrt(3) log(2) / SMOOTH)."""
    d = p - ca.DM(centre)
    out = [ca.log1p(ca.exp(SMOOTH * (ca.sqrt(d[i] ** 2 + 1e-8) - half[i]))) / SMOOTH for i in range(3)]
    return ca.sqrt(out[0] ** 2 + out[1] ** 2 + out[2] ** 2 + 1e-10)


PRUNE_SAMPLES = 20000  # random joint configurations that decide which sphere pairs can come close
PRUNE_DISTANCE = 0.05  # m: a pair is kept if some sample brings it this close


def _clearance_terms(ca, m: "SymbolicModel", q) -> list:
    """Clearances (m, radii subtracted) of every arm sphere to every bus shape (smoothed box
    distance), to the spheres of every non-adjacent link and to the UR5 base (links 2-6)."""
    c = m.spheres(q)
    body, rad = m.sphere_body, m.sphere_radius
    box_c, box_h = _boxes()
    fixed_c, fixed_r = _fixed_spheres()
    terms = [_box_distance(ca, c[a, :].T, bc, bh) - rad[a] for a in range(len(body)) for bc, bh in zip(box_c, box_h)]
    for a in range(len(body)):
        terms += [ca.norm_2(c[a, :] - c[b, :]) - rad[a] - rad[b] for b in range(a + 1, len(body)) if abs(body[a] - body[b]) >= 2]
        if body[a] >= 3:  # link 1 is the base's neighbour
            terms += [ca.norm_2(c[a, :].T - ca.DM(fixed_c[f])) - rad[a] - fixed_r[f] for f in range(len(fixed_r))]
    return terms


def _clearance_function(ca, m: "SymbolicModel"):
    """``clear(q)``: the clearance terms that random configurations within the joint limits can
    bring within ``PRUNE_DISTANCE`` (the others cannot matter; the plan's exact capsule check,
    ``check_plan``, would report a contact they missed)."""
    q = ca.SX.sym("q", 6)
    terms = _clearance_terms(ca, m, q)
    full = ca.Function("clear_all", [q], [ca.vertcat(*terms)])
    rng = np.random.default_rng(0)
    samples = rng.uniform(-1, 1, (PRUNE_SAMPLES, 6)) * np.asarray(model.JOINT_LIMITS)
    values = np.asarray(full.map(PRUNE_SAMPLES)(samples.T))  # (terms, samples)
    keep = np.flatnonzero(values.min(1) < PRUNE_DISTANCE).tolist()
    return ca.Function("clear", [q], [ca.vertcat(*[terms[i] for i in keep])])


# ============================================================================================
# The optimal-control problem
# ============================================================================================
@dataclass
class Plan:
    """A solved plan: controls (n, 9) in physical units, the optimiser's states (n+1, 13), IPOPT's
    return status, seconds, and the model check (``model_success`` etc., see ``check_plan``)."""

    controls: np.ndarray
    states: np.ndarray
    solver_status: str
    seconds: float
    objective: float
    check: Dict[str, Any] = field(default_factory=dict)

    @property
    def model_success(self) -> bool:
        return bool(self.check.get("success", False))


class SolverCache:
    """The problems built in this process, by key; past ``limit`` the least recently used is dropped.

    An exact-Hessian problem holds ~0.5-1 GB and takes ~40 s to build: the reset's horizon and a few
    re-solve horizons fit, but a re-solve at every step of a drifting target built one problem per
    remaining horizon and took a worker to 13 GB (the research log, 2026-12-25). Bounded, a long
    evaluation trades rebuilds for memory instead."""

    def __init__(self, limit: int):
        self.limit = check_int("limit", limit, minimum=1)
        self._items: "OrderedDict[Tuple, Any]" = OrderedDict()

    def get(self, key: Tuple) -> Optional[Any]:
        if key not in self._items:
            return None
        self._items.move_to_end(key)
        return self._items[key]

    def put(self, key: Tuple, value: Any) -> None:
        self._items[key] = value
        self._items.move_to_end(key)
        while len(self._items) > self.limit:
            self._items.popitem(last=False)

    def keys(self) -> List[Tuple]:
        """Least recently used first."""
        return list(self._items)

    def __len__(self) -> int:
        return len(self._items)


SOLVER_CACHE_LIMIT = 6  # problems kept per process (a worker's share of the 24 GB machine)
_SOLVERS = SolverCache(SOLVER_CACHE_LIMIT)
_MODELS: Dict[float, Any] = {}  # the symbolic models, one per bus mass scale (small)


class TrajectoryOptimizer:
    """Builds (once per horizon length, cached in the process) and solves the problem above.

    :param margin: fraction of each threshold (position, orientation, attitude) the plan aims
        within in the final window, so that PyBullet's small deviations from the model keep it
        inside the true thresholds
    :param clearance: metres every arm sphere keeps from the bus, the panels and the other links
    :param max_iter: IPOPT's iteration limit
    :param hold: steps of the final window (the paper's 10)
    :param mass_scale: the bus mass scale the model assumes (1: nominal)
    :param cfg: the task's thresholds (``RewardConfig``'s ``eps_pos``, ``eps_ori``, ``eps_att``)
    :param midpoints: also keep the clearance at the midpoint of every step (twice the
        constraints; without, a link moving fast could cut a thin panel between two nodes)
    """

    def __init__(self, margin: float = 0.5, clearance: float = 0.03, max_iter: int = 300, hold: int = task.SUCCESS_HOLD_STEPS,
                 mass_scale: float = 1.0, cfg: task.RewardConfig = task.DEFAULT_REWARD, midpoints: bool = False):
        if not isinstance(midpoints, (bool, np.bool_)):
            raise ValueError(f"midpoints must be True or False, got {midpoints!r}")
        self.midpoints = bool(midpoints)
        if not 0 < margin <= 1:
            raise ValueError(f"margin must be in (0, 1], got {margin!r}")
        if not 0 <= clearance < 0.2:
            raise ValueError(f"clearance must be in [0, 0.2) m, got {clearance!r}")
        check_int("max_iter", max_iter, minimum=1)
        self.margin, self.clearance, self.max_iter, self.hold = float(margin), float(clearance), int(max_iter), int(hold)
        self.mass_scale, self.cfg = float(mass_scale), cfg
        self.model = _symbolic_model(self.mass_scale)

    # ---------------------------------------------------------------------------------------
    def _build(self, n: int):
        key = (n, self.margin, self.clearance, self.max_iter, self.hold, self.mass_scale, self.cfg, self.midpoints)
        cached = _SOLVERS.get(key)
        if cached is not None:
            return cached
        ca = _casadi()
        m, cfg = self.model, self.cfg
        X = ca.SX.sym("X", NX, n + 1)
        U = ca.SX.sym("U", NU, n)
        nw = min(self.hold, n)
        S = ca.SX.sym("S", 3, nw)
        # x0, com0, target position, the target rotation at each node of the final window (column-major)
        P = ca.SX.sym("P", NX + 3 + 3 + 9 * nw)
        x0, com0, t_pos = P[:NX], P[NX:NX + 3], P[NX + 3:NX + 6]
        t_rots = [ca.reshape(P[NX + 6 + 9 * w:NX + 15 + 9 * w], 3, 3) for w in range(nw)]
        g, lbg, ubg = [X[:, 0] - x0], [0.0] * NX, [0.0] * NX
        for k in range(n):
            g.append(X[:, k + 1] - m.step(X[:, k], U[:, k]))
        lbg += [0.0] * (NX * n)
        ubg += [0.0] * (NX * n)
        sin_att = math.sin(self.margin * cfg.eps_att / 2) ** 2
        pos_lim = (self.margin * cfg.eps_pos) ** 2
        tr_lim = 1 + 2 * math.cos(self.margin * cfg.eps_ori)
        obj = 0
        for w, k in enumerate(range(n + 1 - nw, n + 1)):
            p, r, _ = m.pose(X[:, k], com0)
            e_p = ca.sumsqr(p - t_pos) / pos_lim
            e_o = (3 - ca.trace(ca.mtimes(r.T, t_rots[w]))) / (3 - tr_lim)
            e_a = ca.sumsqr(X[6:9, k]) / sin_att
            g += [e_p - S[0, w], e_o - S[1, w], e_a - S[2, w]]
            lbg += [-ca.inf] * 3
            ubg += [1.0] * 3
            obj += 0.1 * (e_p + e_o)
        for k in range(1, n + 1):
            obj += 0.02 * ca.sumsqr(X[6:9, k]) / sin_att  # a still bus along the way
        obj += 1e3 * ca.sum1(ca.vec(S))
        dU = U[:6, 1:] - U[:6, :-1]
        obj += 1e-3 * ca.sumsqr(dU) + 1e-4 * ca.sumsqr(U[6:, :] / TAU_MAX)
        # Clearance constraints at the nodes (and the step midpoints, with ``midpoints``); their
        # bounds come per solve.
        clear_fn = _clearance_function(ca, m)
        qs = [X[:6, k] for k in range(1, n + 1)]
        if self.midpoints:
            qs += [X[:6, k] + 0.5 * CONTROL_DT * U[:6, k] for k in range(n)]
        g += [clear_fn(qk) for qk in qs]
        n_clear = clear_fn.size1_out(0) * len(qs)
        lbg += [0.0] * n_clear  # set per solve
        ubg += [ca.inf] * n_clear
        w = ca.veccat(X, U, S)
        nlp = {"x": w, "p": P, "f": obj, "g": ca.vertcat(*g)}
        opts = {"ipopt.print_level": 0, "print_time": False, "ipopt.max_iter": self.max_iter,
                # loose: a plan is judged by its model check, not by IPOPT's optimality measure
                "ipopt.tol": 1e-4, "ipopt.acceptable_tol": 1e-2, "ipopt.acceptable_iter": 3, "ipopt.mu_strategy": "adaptive",
                "ipopt.sb": "yes"}
        solver = ca.nlpsol("trajopt", "ipopt", nlp, opts)
        built = {"solver": solver, "lbg": np.array(lbg), "ubg": np.array(ubg), "n_clear": n_clear, "nw": nw,
                 "clear_fn": clear_fn, "n_pairs_per_q": n_clear // len(qs)}
        _SOLVERS.put(key, built)
        return built

    # ---------------------------------------------------------------------------------------
    def solve(self, x0: np.ndarray, com0: np.ndarray, target_pos: np.ndarray, target_rot: np.ndarray, n: int,
              warm_q: Optional[np.ndarray] = None, warm_u: Optional[np.ndarray] = None, arm_speed: float = 1.0) -> Plan:
        """Plan the remaining ``n`` steps from state ``x0`` (13,) (inertial COM position ``com0``)
        to the target (inertial frame): ``target_rot`` one rotation (3, 3), or one per node of the
        final window (``(min(hold, n), 3, 3)``, earliest first: a target that turns on a known
        course). ``warm_q``: (n+1, 6) joint references to start from, or ``warm_u``: (n, 9)
        controls (e.g. the previous plan's tail). ``arm_speed``: the share of a commanded joint rate
        the arm realises (an efficiency loss): the plan's joint rates (the realised ones, which the
        model integrates) are bounded by ``arm_speed`` x the limit. Never raises on a failed solve:
        the plan's ``solver_status`` says what IPOPT returned."""
        check_int("n", n, minimum=1, maximum=EPISODE_STEPS)
        if isinstance(arm_speed, bool) or not isinstance(arm_speed, (int, float, np.floating)) or not 0 < arm_speed <= 4:
            raise ValueError(f"arm_speed must be a number in (0, 4] (realised per commanded joint rate), got {arm_speed!r}")
        vmax = VMAX * float(arm_speed)
        built = self._build(int(n))
        rots = np.asarray(target_rot, float)
        if rots.shape == (3, 3):
            rots = np.broadcast_to(rots, (built["nw"], 3, 3))
        if rots.shape != (built["nw"], 3, 3):
            raise ValueError(f"target_rot must be (3, 3) or one rotation per final-window node ({built['nw']}, 3, 3), "
                             f"got shape {rots.shape}")
        t0 = time.perf_counter()
        x0 = np.asarray(x0, float)
        # Initial guess: controls from the joint references (or given), states by rolling out the model.
        if warm_u is not None:
            u = np.array(warm_u, float).reshape(n, NU)
        else:
            ref = np.tile(x0[:6], (n + 1, 1)) if warm_q is None else np.asarray(warm_q, float).reshape(n + 1, 6)
            u = np.zeros((n, NU))
            u[:, :6] = np.clip(np.diff(ref, axis=0) / CONTROL_DT, -vmax, vmax)
        xs = [x0]
        for k in range(n):
            xs.append(np.asarray(self.model.step(xs[-1], u[k])).ravel())
        xs = np.array(xs)
        s0 = np.ones((3, built["nw"])) * 10.0
        w0 = np.concatenate([xs.T.ravel(order="F"), u.T.ravel(order="F"), s0.ravel(order="F")])
        lbx, ubx = self._bounds(n, built["nw"], vmax)
        lbg, ubg = built["lbg"].copy(), built["ubg"].copy()
        # Clearance bounds: the margin, or what the start allows (a start closer than the margin
        # must not make the problem infeasible at its first node).
        start_clear = np.asarray(built["clear_fn"](x0[:6])).ravel()
        per_q = built["n_pairs_per_q"]
        lb = np.minimum(self.clearance, start_clear - 1e-4)
        lbg[-built["n_clear"]:] = np.tile(lb, built["n_clear"] // per_q)
        ubg[-built["n_clear"]:] = np.inf
        p = np.concatenate([x0, com0, target_pos, *[r.ravel(order="F") for r in rots]])
        try:
            sol = built["solver"](x0=w0, p=p, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
            status = built["solver"].stats()["return_status"]
            w = np.asarray(sol["x"]).ravel()
            objective = float(sol["f"])
        except RuntimeError as e:  # CasADi raises on an evaluation error: report, keep the guess
            status, w, objective = f"error: {e}", w0, float("nan")
        nxs = NX * (n + 1)
        states = w[:nxs].reshape(n + 1, NX)
        controls = w[nxs:nxs + NU * n].reshape(n, NU)
        if not np.all(np.isfinite(controls)):
            status, states, controls = status + " (non-finite: the guess is kept)", xs, u
        controls[:, :6] = np.clip(controls[:, :6], -vmax, vmax)  # IPOPT may overshoot a bound by its tolerance
        controls[:, 6:] = np.clip(controls[:, 6:], -TAU_MAX, TAU_MAX)
        return Plan(controls, states, status, time.perf_counter() - t0, objective)

    def _bounds(self, n: int, nw: int, vmax: float = VMAX):
        lim = np.asarray(model.JOINT_LIMITS, float)
        lx = np.concatenate([-lim, -np.ones(4) * 1.5, -np.full(3, np.inf)])
        ux = np.concatenate([lim, np.ones(4) * 1.5, np.full(3, np.inf)])
        lu = np.concatenate([-np.full(6, vmax), -np.full(3, TAU_MAX)])
        return (np.concatenate([np.tile(lx, n + 1), np.tile(lu, n), np.zeros(3 * nw)]),
                np.concatenate([np.tile(ux, n + 1), np.tile(-lu, n), np.full(3 * nw, np.inf)]))


def _symbolic_model(mass_scale: float) -> SymbolicModel:
    key = float(mass_scale)
    if key not in _MODELS:
        _MODELS[key] = SymbolicModel(key)
    return _MODELS[key]


# ============================================================================================
# The model check: the plan executed on the momentum backend, judged by the task's functions
# ============================================================================================
def check_plan(x0: np.ndarray, com0: np.ndarray, controls: np.ndarray, target_pos: np.ndarray, target_rot: np.ndarray,
               cfg: task.RewardConfig = task.DEFAULT_REWARD, mass_scale: float = 1.0) -> Dict[str, Any]:
    """Execute ``controls`` (n, 9), which run to the episode's end, from state ``x0`` on
    ``MomentumBackend`` (contacts on) and return the final errors, whether each of the last
    ``SUCCESS_HOLD_STEPS`` steps holds all three thresholds (``within``, the env's success
    criterion), whether any step touched the bus, a panel or the arm itself (``collision``), and
    ``success``: within and no contact."""
    from envs.space_manipulator.momentum import MomentumBackend

    be = MomentumBackend(1)
    be.set_state({"q": x0[None, :6], "qdot": np.zeros((1, 6)), "quat": x0[None, 6:10], "L": x0[None, 10:13],
                  "com0": np.asarray(com0, float)[None], "mass_scale": np.array([mass_scale])})
    e_pos, e_ori, e_att, touched = [], [], [], False
    for u in np.asarray(controls, float):
        be.step(u[None, :6], u[None, 6:])
        s = be.state()
        ep, eo = task.pose_errors(s["ee_pos"][0], s["ee_rot"][0], target_pos, target_rot)
        ea, _ = task.attitude_error(quat_to_matrix(s["bus_quat"][0]))
        e_pos.append(float(ep)), e_ori.append(float(eo)), e_att.append(float(ea))
        touched |= bool(be.contacts()[0])
    e_pos, e_ori, e_att = map(np.array, (e_pos, e_ori, e_att))
    hold = task.SUCCESS_HOLD_STEPS
    within = bool(task.within_thresholds(e_pos, e_ori, e_att, cfg)[-min(hold, len(e_pos)):].all())
    return {"success": within and not touched, "within": within, "collision": touched,
            "e_pos": float(e_pos[-1]), "e_ori": float(e_ori[-1]), "e_att": float(e_att[-1]),
            "max_e_att": float(e_att.max())}


# ============================================================================================
# The expert
# ============================================================================================
def state_from_info(info: Mapping[str, Any], mass_scale: float = 1.0) -> Tuple[np.ndarray, np.ndarray]:
    """The momentum model's state (q, quaternion, L) and the inertial centre of mass from an
    env info: L = R (I omega_body + H qdot) with the measured bus rate and joint velocities."""
    from envs.space_manipulator.momentum import momentum_matrices

    q = np.asarray(info["joint_angles"], float)
    qd = np.asarray(info["joint_velocities"], float)
    quat = np.asarray(info["base_quat"], float)
    rot = quat_to_matrix(quat)
    i_sys, h, extra = momentum_matrices(q[None], np.array([mass_scale]))
    w_body = rot.T @ np.asarray(info["base_ang_vel"], float)
    L = rot @ (i_sys[0] @ w_body + h[0] @ qd)
    com0 = np.asarray(info["base_pos"], float) + rot @ extra["com"][0]
    return np.concatenate([q, quat, L]), com0


class TrajOptExpert(ExpertPolicy):
    """The trajectory-optimisation plan as an expert for both agents (``manipulator``: joint
    velocities / 2 rad/s, ``base``: torques / 0.1 N m).

    :param n_envs: envs it plans for, one plan each
    :param replan_every: 0: the reset's plan executed open loop; k > 0: re-solved from the
        measured state every k steps over the remaining horizon, warm-started from the previous
        plan's tail, to the target as observed then (receding horizon)
    :param goals: IK goal configurations tried as warm starts at reset (nearest first); the first
        whose plan passes the model check is kept, else the one with the lowest objective
    :param margin: see :class:`TrajectoryOptimizer`
    :param clearance: see :class:`TrajectoryOptimizer`
    :param max_iter: see :class:`TrajectoryOptimizer`
    :param episode_steps: the env's episode length (the horizon of the reset's plan)
    :param plan_pool: path of a plan pool (:mod:`sb3_dacmp.experts.plan_pool`): at reset, a target the pool holds
        from the same start state takes the pool's plan instead of a solve (``status["source"]``
        says which: ``"pool"`` or ``"solved"``); with ``replan_every`` the re-solves still run.
        Its plans must have been made with this expert's settings (checked)
    :param track_joints: False (default): the plan's joint velocities executed as planned (open
        loop); True: each step's joint command is ``(q_plan[k + 1] - q) / dt`` (clipped to the
        limit), the planned joint path tracked from the measured angles as the RRT* prior tracks its
        path — the same command where the arm is on its plan (the joints realise their commands),
        and back towards it where other actions moved it (the TESG teacher form: the agents act
        on some steps of the expert's episodes). The bus torque stays the plan's
    """

    agents = ("manipulator", "base")
    state_attrs = ("plans", "steps", "q_refs")

    def __init__(self, n_envs: int = 1, replan_every: int = 0, goals: int = 2, margin: float = 0.5, clearance: float = 0.02,
                 max_iter: int = 300, episode_steps: int = EPISODE_STEPS, plan_pool: Optional[str] = None,
                 track_joints: bool = False):
        super().__init__(n_envs, replan_every=replan_every, goals=goals, margin=margin, clearance=clearance,
                         max_iter=max_iter, episode_steps=episode_steps,
                         **({} if plan_pool is None else {"plan_pool": str(plan_pool)}),
                         **({"track_joints": True} if track_joints else {}))
        if not isinstance(track_joints, (bool, np.bool_)):
            raise ValueError(f"track_joints must be True or False, got {track_joints!r}")
        self.track_joints = bool(track_joints)
        for name, v, lo in (("replan_every", replan_every, 0), ("goals", goals, 1), ("episode_steps", episode_steps, 1)):
            check_int(name, v, minimum=lo)
        if episode_steps > EPISODE_STEPS:
            raise ValueError(f"episode_steps must be <= {EPISODE_STEPS}, got {episode_steps!r}")
        self.replan_every, self.goals, self.episode_steps = int(replan_every), int(goals), int(episode_steps)
        self.optimizer = TrajectoryOptimizer(margin=margin, clearance=clearance, max_iter=max_iter)
        self._optimizers: Dict[float, TrajectoryOptimizer] = {}  # other bus masses (optimizer_for)
        from .rrt import RRTStarArmExpert

        self._rrt = RRTStarArmExpert(1, checker="geometry")
        self.plans: List[Optional[np.ndarray]] = [None] * self.n_envs
        self.steps = [0] * self.n_envs
        self.q_refs: List[Optional[np.ndarray]] = [None] * self.n_envs  # planned joint path (n + 1, 6), track_joints
        self.pool = None
        if plan_pool is not None:
            from .plan_store import PlanPool

            self.pool = PlanPool.load(plan_pool)
            mine = {"goals": goals, "margin": margin, "clearance": clearance, "max_iter": max_iter, "episode_steps": episode_steps}
            sig = inspect.signature(TrajOptExpert.__init__).parameters  # a pool file names only what it changed
            defaults = {k: sig[k].default for k in mine}
            theirs = {**defaults, **self.pool.expert_kwargs}
            differ = {k: (theirs[k], mine[k]) for k in mine if theirs[k] != mine[k]}
            if differ:
                raise ValueError(f"plan_pool {str(plan_pool)!r} was solved with other settings than this expert's "
                                 f"(pool, expert): {differ}")

    def optimizer_for(self, mass_scale: float = 1.0) -> TrajectoryOptimizer:
        """The optimiser with this expert's settings for a bus of ``mass_scale`` times the nominal
        mass and inertia (built once per scale; ``optimizer`` is the nominal one)."""
        if not (isinstance(mass_scale, (int, float, np.floating)) and np.isfinite(mass_scale) and mass_scale > 0):
            raise ValueError(f"mass_scale must be a finite number > 0 (the bus mass as a multiple of nominal), got {mass_scale!r}")
        if float(mass_scale) == 1.0:
            return self.optimizer
        key = float(mass_scale)
        if key not in self._optimizers:
            o = self.optimizer
            self._optimizers[key] = TrajectoryOptimizer(margin=o.margin, clearance=o.clearance, max_iter=o.max_iter, mass_scale=key)
        return self._optimizers[key]

    def _warm_starts(self, info: Mapping[str, Any], q0: np.ndarray, n: Optional[int] = None) -> List[np.ndarray]:
        from .rrt import time_parameterise

        n = self.episode_steps if n is None else n
        out = []
        for goal in self._rrt.goal_candidates(info, q0)[: self.goals]:
            path, _, _ = self._rrt.plan(q0, goal)
            out.append(time_parameterise(path, n))
        return out or [np.tile(q0, (n + 1, 1))]

    def _reset(self, env_index: int, info: Mapping[str, Any]) -> None:
        x0, com0 = state_from_info(info)
        t_pos = np.asarray(info["observed_target_pos"], float)
        t_rot = quat_to_matrix(np.asarray(info["observed_target_quat"], float))
        row = None if self.pool is None else self.pool.lookup(t_pos, t_rot, x0, com0)
        if row is not None:
            self.plans[env_index] = self.pool.controls[row].copy()
            self.steps[env_index] = 0
            self.q_refs[env_index] = _joint_path(x0[:6], self.plans[env_index])
            self.status[env_index] = {"status": "feasible" if self.pool.feasible[row] else "infeasible", "source": "pool",
                                      "pool_row": row, "solver": "pool", "planning_time": 0.0, "solves": 0, "replans": 0,
                                      "model_check": {"success": bool(self.pool.feasible[row])}}
            return
        self.plan_from(env_index, info, 0)

    def _solve_best(self, info: Mapping[str, Any], x0: np.ndarray, com0: np.ndarray, t_pos: np.ndarray, t_rot: np.ndarray,
                    n: int, mass_scale: float = 1.0, arm_speed: float = 1.0):
        """Solve ``n`` steps from ``x0`` warm-started from each goal's RRT* path in turn; the first plan
        that passes the model check (at ``mass_scale``), else the one with the lowest objective.
        Returns (plan, solves tried, seconds)."""
        optimizer = self.optimizer_for(mass_scale)
        best, tried, seconds = None, 0, 0.0
        for ref in self._warm_starts(info, x0[:6], n):
            plan = optimizer.solve(x0, com0, t_pos, t_rot, n, warm_q=ref, arm_speed=arm_speed)
            plan.check = check_plan(x0, com0, plan.controls, t_pos, t_rot, mass_scale=mass_scale)
            tried += 1
            seconds += plan.seconds
            if best is None or plan.model_success or plan.objective < best.objective:  # none succeeded before
                best = plan
            if plan.model_success:
                break
        return best, tried, seconds

    def plan_from(self, i: int, info: Mapping[str, Any], k: int, mass_scale: float = 1.0, arm_speed: float = 1.0) -> None:
        """Plan env ``i``'s remaining ``episode_steps - k`` steps from step ``k``'s
        measured state (read with a bus of ``mass_scale`` times nominal, and planned for it; an arm
        that realises ``arm_speed`` of its commanded rates, which the expert's commands then divide by)
        to the target as observed then, as the reset's plan is made (each goal's RRT* path a warm
        start); ``k = 0``: the reset's plan; ``k > 0``: a late hand-over. The plan's rows before ``k``
        are zeros (never executed); the expert acts from step ``k``."""
        check_int("k", k, minimum=0, maximum=self.episode_steps - 1)
        n = self.episode_steps - int(k)
        x0, com0 = state_from_info(info, mass_scale)
        t_pos = np.asarray(info["observed_target_pos"], float)
        t_rot = quat_to_matrix(np.asarray(info["observed_target_quat"], float))
        best, tried, seconds = self._solve_best(info, x0, com0, t_pos, t_rot, n, mass_scale, arm_speed)
        self.plans[i] = np.concatenate([np.zeros((k, NU)), best.controls])
        self.steps[i] = int(k)
        self.q_refs[i] = np.concatenate([np.tile(x0[:6], (k, 1)), _joint_path(x0[:6], best.controls)])
        # the reset's plan (step 0, the nominal world) keeps its record as it always was
        late = {} if (k, mass_scale, arm_speed) == (0, 1.0, 1.0) else {"from_step": int(k), "mass_scale": float(mass_scale),
                                                                       "arm_speed": float(arm_speed)}
        self.status[i] = {"status": "feasible" if best.model_success else "infeasible", "source": "solved", **late,
                          "solver": best.solver_status, "planning_time": seconds, "solves": tried, "replans": 0,
                          "model_check": dict(best.check)}

    def _act(self, infos: Sequence[Mapping[str, Any]]) -> Dict[str, np.ndarray]:
        arm, bus = np.zeros((self.n_envs, 6)), np.zeros((self.n_envs, 3))
        for i, info in enumerate(infos):
            plan = self.plans[i]
            if plan is None:
                continue
            k = self.steps[i]
            if self.replan_every and k > 0 and k % self.replan_every == 0 and k < len(plan):
                self._replan(i, info, k)
                plan = self.plans[i]
            if k < len(plan):
                # the plan's rates are the realised ones: an arm that realises a share of its commands is sent them divided by it
                speed = self.status[i].get("arm_speed", 1.0)
                arm[i], bus[i] = plan[k, :6] / (VMAX * speed), plan[k, 6:] / TAU_MAX
                if self.track_joints:
                    q = np.asarray(info["joint_angles"], float)
                    arm[i] = np.clip((self.q_refs[i][k + 1] - q) / CONTROL_DT / speed, -VMAX, VMAX) / VMAX
            self.steps[i] += 1
        return {"manipulator": arm, "base": bus}

    def _replan(self, i: int, info: Mapping[str, Any], k: int, spin: Optional[np.ndarray] = None,
                mass_scale: Optional[float] = None, arm_speed: Optional[float] = None) -> None:
        """Re-solve env ``i``'s remaining steps from step ``k``'s measured state to the target as observed
        then; ``spin`` (3,) rad/s (inertial frame): the target is taken to keep turning at that rate, the
        final window aiming at where it will be at each node; ``mass_scale``, ``arm_speed``: the bus mass
        (a multiple of nominal) the state is read with and the plan made for, and the share of its
        commanded rates the arm realises (as for :meth:`plan_from`); None: the episode's, as its plan
        was last made (``status``), nominal at first."""
        st = self.status[i]
        mass_scale = st.get("mass_scale", 1.0) if mass_scale is None else float(mass_scale)
        arm_speed = st.get("arm_speed", 1.0) if arm_speed is None else float(arm_speed)
        x0, com0 = state_from_info(info, mass_scale)
        # the target as observed now (it may move: a spinning target, a fading observation error)
        t_pos = np.asarray(info["observed_target_pos"], float)
        t_rot = quat_to_matrix(np.asarray(info["observed_target_quat"], float))
        n = len(self.plans[i]) - k
        if spin is not None:
            t_rot = turned_course(t_rot, spin, n, min(self.optimizer.hold, n))
        plan = self.optimizer_for(mass_scale).solve(x0, com0, t_pos, t_rot, n, warm_u=self.plans[i][k:], arm_speed=arm_speed)
        st["planning_time"] += plan.seconds
        st["replans"] += 1
        if plan.solver_status.startswith("error") or not np.all(np.isfinite(plan.controls)):
            st["replan_failures"] = st.get("replan_failures", 0) + 1
            return  # keep the previous plan's tail (made for the bus and arm it was made for)
        if (mass_scale, arm_speed) != (st.get("mass_scale", 1.0), st.get("arm_speed", 1.0)):
            st.update(mass_scale=mass_scale, arm_speed=arm_speed)
        self.plans[i] = np.concatenate([self.plans[i][:k], plan.controls])
        self.q_refs[i] = np.concatenate([self.q_refs[i][:k], _joint_path(x0[:6], plan.controls)])


def turned_course(rot: np.ndarray, spin: np.ndarray, n: int, nw: int) -> np.ndarray:
    """(nw, 3, 3): a rotation ``rot`` (inertial frame) turning at ``spin`` (3,) rad/s about a fixed inertial axis,
    at the nodes ``n + 1 - nw .. n`` control steps from now (the final window of an n-step plan)."""
    from envs.space_manipulator.kinematics import axis_angle_to_matrix

    steps = np.arange(n + 1 - nw, n + 1, dtype=float)
    return axis_angle_to_matrix(np.asarray(spin, float)[None] * (steps * CONTROL_DT)[:, None]) @ np.asarray(rot, float)


def _joint_path(q0: np.ndarray, controls: np.ndarray) -> np.ndarray:
    """The joint angles a plan passes through, (n + 1, 6): the joints realise their commanded
    velocities over each control step (the env's kinematic actuation)."""
    return np.concatenate([np.asarray(q0, float)[None], q0 + CONTROL_DT * np.cumsum(controls[:, :6], axis=0)])


def trajopt_prior(n_envs: int = 1, **kwargs) -> TrajOptExpert:
    """The trajectory-optimisation expert (open loop unless ``replan_every`` is given)."""
    return TrajOptExpert(n_envs, **kwargs)
