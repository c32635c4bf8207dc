"""Rotations and fixed-base UR5 kinematics (forward, Jacobian, inverse), batched with NumPy.

All functions accept leading batch dimensions. Quaternions are (x, y, z, w), as in PyBullet
and SciPy. Rotation matrices map vectors from the rotated frame to the reference frame.
The UR5 kinematics is expressed in the arm base frame A (see ``model.py``); the end effector
is the flange (DH frame 6, ``tool0``).
"""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

from . import model


# --------------------------------------------------------------------------------------------
# Rotations
# --------------------------------------------------------------------------------------------
def _compiled():
    """The env's compiled kernels (imported on first use: they import this module)."""
    from . import kernels

    return kernels


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of quaternions (..., 4) (x, y, z, w), normalised first: one
    compiled loop (``kernels.quat_to_matrix_batch``, bit for bit :func:`quat_to_matrix_numpy`,
    the reference; this runs several times per env step)."""
    q = np.asarray(q, dtype=float)
    if q.ndim == 0 or q.shape[-1] != 4:
        raise ValueError(f"quaternions must have 4 entries in their last axis (x, y, z, w), got shape {q.shape}")
    flat = np.ascontiguousarray(q.reshape(-1, 4))
    out = np.empty((len(flat), 3, 3))
    _compiled().quat_to_matrix_batch(flat, out)
    return out.reshape(q.shape[:-1] + (3, 3))


def quat_to_matrix_numpy(q: np.ndarray) -> np.ndarray:
    """:func:`quat_to_matrix` in NumPy (the reference the compiled loop is held to)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    # filled in place rather than stacked: the same numbers, a third of the NumPy calls
    r = np.empty(q.shape[:-1] + (3, 3))
    r[..., 0, 0], r[..., 0, 1], r[..., 0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)
    r[..., 1, 0], r[..., 1, 1], r[..., 1, 2] = 2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)
    r[..., 2, 0], r[..., 2, 1], r[..., 2, 2] = 2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)
    return r


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w) with w >= 0 of rotation matrices (..., 3, 3) (Shepperd's method):
    one compiled loop (``kernels.matrix_to_quat_batch``, bit for bit :func:`matrix_to_quat_numpy`)."""
    m = np.asarray(r, dtype=float)
    if m.ndim < 2 or m.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrices must be (..., 3, 3), got shape {m.shape}")
    flat = np.ascontiguousarray(m.reshape(-1, 3, 3))
    out = np.empty((len(flat), 4))
    _compiled().matrix_to_quat_batch(flat, out)
    return out.reshape(m.shape[:-2] + (4,))


def matrix_to_quat_numpy(r: np.ndarray) -> np.ndarray:
    """:func:`matrix_to_quat` in NumPy, vectorised (the reference the compiled loop is held to)."""
    m = np.asarray(r, dtype=float)
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    tr = m00 + m11 + m22
    s10, s20, s21 = m[..., 1, 0] + m[..., 0, 1], m[..., 2, 0] + m[..., 0, 2], m[..., 2, 1] + m[..., 1, 2]
    d21, d02, d10 = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
    # The four candidate formulas (rows), each well conditioned where its pivot is largest; the
    # row of the largest of m00, m11, m22, tr is taken.
    batch = m.shape[:-2]
    cands = np.empty(batch + (4, 4))
    cands[..., 0, 0], cands[..., 0, 1], cands[..., 0, 2], cands[..., 0, 3] = 1 + m00 - m11 - m22, s10, s20, d21
    cands[..., 1, 0], cands[..., 1, 1], cands[..., 1, 2], cands[..., 1, 3] = s10, 1 - m00 + m11 - m22, s21, d02
    cands[..., 2, 0], cands[..., 2, 1], cands[..., 2, 2], cands[..., 2, 3] = s20, s21, 1 - m00 - m11 + m22, d10
    cands[..., 3, 0], cands[..., 3, 1], cands[..., 3, 2], cands[..., 3, 3] = d21, d02, d10, 1 + tr
    pivots = np.empty(batch + (4,))
    pivots[..., 0], pivots[..., 1], pivots[..., 2], pivots[..., 3] = m00, m11, m22, tr
    flat = cands.reshape(-1, 4, 4)
    q = flat[np.arange(len(flat)), np.argmax(pivots, -1).reshape(-1)].reshape(batch + (4,))
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return q * np.where(q[..., 3:4] < 0, -1.0, 1.0)


def rotation_angle(r: np.ndarray) -> np.ndarray:
    """Rotation angle in [0, pi] of rotation matrices (accurate near 0 and near pi)."""
    r = np.asarray(r)
    skew = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    cos = 0.5 * (np.trace(r, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(0.5 * np.linalg.norm(skew, axis=-1), cos)


def rotation_log(r: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle) of rotation matrices."""
    r = np.asarray(r)
    angle = rotation_angle(r)
    skew = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    sin = np.sin(angle)
    small = sin < 1e-6
    scale = np.where(small, 0.5, angle / (2 * np.where(small, 1.0, sin)))
    vec = skew * scale[..., None]
    near_pi = small & (angle > 1.0)
    if np.any(near_pi):  # axis from the symmetric part: R = 2 n n^T - I
        for idx in zip(*np.nonzero(near_pi)) if near_pi.ndim else [()]:
            s = (r[idx] + np.eye(3)) / 2
            n = s[np.argmax(np.diag(s))]
            vec[idx] = np.pi * n / np.linalg.norm(n)
    return vec


def axis_angle_to_matrix(vec: np.ndarray) -> np.ndarray:
    """Rodrigues' formula for rotation vectors (axis * angle)."""
    vec = np.asarray(vec, dtype=float)
    angle = np.linalg.norm(vec, axis=-1, keepdims=True)
    axis = vec / np.where(angle > 0, angle, 1.0)
    x, y, z = np.moveaxis(axis, -1, 0)
    zero = np.zeros_like(x)
    k = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)
    a = angle[..., None]
    return np.eye(3) + np.sin(a) * k + (1 - np.cos(a)) * (k @ k)


def euler_zyx(r: np.ndarray) -> np.ndarray:
    """Z-Y-X Euler angles (roll phi, pitch theta, yaw psi) with R = Rz(psi) Ry(theta) Rx(phi)."""
    r = np.asarray(r)
    roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    pitch = -np.arcsin(np.clip(r[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    return np.stack([roll, pitch, yaw], -1)


def euler_zyx_matrix(euler: np.ndarray) -> np.ndarray:
    """R = Rz(psi) Ry(theta) Rx(phi) from Z-Y-X Euler angles (roll phi, pitch theta, yaw psi),
    the inverse of :func:`euler_zyx` (for |pitch| < pi / 2)."""
    e = np.asarray(euler, dtype=float)
    cr, sr = np.cos(e[..., 0]), np.sin(e[..., 0])
    cp, sp = np.cos(e[..., 1]), np.sin(e[..., 1])
    cy, sy = np.cos(e[..., 2]), np.sin(e[..., 2])
    r = np.empty(e.shape[:-1] + (3, 3))
    r[..., 0, 0], r[..., 0, 1], r[..., 0, 2] = cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr
    r[..., 1, 0], r[..., 1, 1], r[..., 1, 2] = sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr
    r[..., 2, 0], r[..., 2, 1], r[..., 2, 2] = -sp, cp * sr, cp * cr
    return r


def rot6(r: np.ndarray) -> np.ndarray:
    """Continuous 6-D rotation representation: the first two columns of R, concatenated."""
    r = np.asarray(r)
    return np.concatenate([r[..., :, 0], r[..., :, 1]], -1)


def random_rotation(rng: np.random.Generator, size: Optional[int] = None) -> np.ndarray:
    """Rotation matrices uniform on SO(3) (normalised Gaussian quaternions)."""
    shape = (4,) if size is None else (size, 4)
    q = rng.normal(size=shape)
    return quat_to_matrix(q)


def random_unit_vector(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


# --------------------------------------------------------------------------------------------
# UR5 forward kinematics (standard DH), Jacobian and inverse kinematics, in the arm base frame
# --------------------------------------------------------------------------------------------
_D = np.array(model.DH_D)
_A = np.array(model.DH_A)
_CA, _SA = np.cos(model.DH_ALPHA), np.sin(model.DH_ALPHA)


def dh_frames(q: np.ndarray) -> np.ndarray:
    """Homogeneous transforms of DH frames 0..6 in the arm base frame, shape (..., 7, 4, 4)."""
    q = np.asarray(q, dtype=float)
    batch = q.shape[:-1]
    ct, st = np.cos(q), np.sin(q)
    t = np.zeros(batch + (6, 4, 4))  # the six joint transforms at once
    t[..., 0, 0], t[..., 0, 1], t[..., 0, 2], t[..., 0, 3] = ct, -st * _CA, st * _SA, _A * ct
    t[..., 1, 0], t[..., 1, 1], t[..., 1, 2], t[..., 1, 3] = st, ct * _CA, -ct * _SA, _A * st
    t[..., 2, 1], t[..., 2, 2], t[..., 2, 3], t[..., 3, 3] = _SA, _CA, _D, 1.0
    out = np.empty(batch + (7, 4, 4))
    out[..., 0, :, :] = np.eye(4)
    out[..., 1, :, :] = t[..., 0, :, :]
    for i in range(1, 6):
        out[..., i + 1, :, :] = out[..., i, :, :] @ t[..., i, :, :]
    return out


def forward_kinematics(q: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Flange position (..., 3) and rotation (..., 3, 3) in the arm base frame."""
    t = dh_frames(q)[..., 6, :, :]
    return t[..., :3, 3], t[..., :3, :3]


def jacobian(q: np.ndarray) -> np.ndarray:
    """Geometric Jacobian (..., 6, 6) of the flange: rows (v; omega) in the arm base frame."""
    frames = dh_frames(q)
    z = frames[..., :6, :3, 2]
    o = frames[..., :6, :3, 3]
    pe = frames[..., 6:7, :3, 3]
    jv = np.cross(z, pe - o)
    return np.concatenate([np.swapaxes(jv, -1, -2), np.swapaxes(z, -1, -2)], -2)


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def equivalent_configurations(q: np.ndarray, shift_joints: Tuple[int, ...] = (0, 1)) -> np.ndarray:
    """All configurations equal to ``q`` up to 2pi shifts of ``shift_joints`` within the ranges.

    Only the shoulder pan and lift (joints 1, 2) are shifted by default: the elbow (joint 3) has a
    +-2pi range too, but it cannot pass through +-pi, where the forearm folds onto the upper arm,
    so an elbow angle beyond +-pi is never reachable from one within (and the wrist joints are
    limited to +-pi anyway).
    """
    q = np.asarray(q, dtype=float)
    out = [q]
    for j in shift_joints:
        grown = []
        for c in out:
            for k in (-2 * np.pi, 2 * np.pi):
                v = c.copy()
                v[j] += k
                if abs(v[j]) <= model.JOINT_LIMITS[j]:
                    grown.append(v)
        out += grown
    return np.array(out)


def pose_error(pos: np.ndarray, rot: np.ndarray, target_pos: np.ndarray, target_rot: np.ndarray):
    """Position error norm (m) and orientation error angle (rad) between poses."""
    e_pos = np.linalg.norm(np.asarray(target_pos) - np.asarray(pos), axis=-1)
    e_ori = rotation_angle(np.swapaxes(rot, -1, -2) @ target_rot)
    return e_pos, e_ori


def analytic_ik(target_pos: np.ndarray, target_rot: np.ndarray, tol: float = 1e-6) -> Tuple[np.ndarray, np.ndarray]:
    """All (up to 8) closed-form UR5 inverse-kinematics solutions, batched over targets.

    Derived for the standard DH table (joints 2-4 parallel, a1 = a4 = a5 = a6 = 0), as in
    Hawkins, *Analytic Inverse Kinematics for the Universal Robots UR-5/UR-10 Arms* (2013):

    * theta1: the wrist centre p5 = p6 - d6 z6 lies at distance d4 from the base along
      z1 = (s1, -c1, 0): p5x s1 - p5y c1 = d4 (two solutions);
    * theta5: likewise p6 . z1 = d4 + d6 c5 (two solutions, +-acos);
    * theta6: z1 seen from the flange frame is (s5 c6, -s5 s6, c5);
    * theta2, theta3, theta4: the planar 3R chain in frame 1 to the frame-4 origin (two
      elbow solutions) and the remaining rotation about the parallel axes.

    :param target_pos: (P, 3) flange positions in the arm base frame
    :param target_rot: (P, 3, 3) flange rotations
    :param tol: accepted pose residual of a solution (checked by forward kinematics)
    :return: configurations (P, 8, 6) wrapped to [-pi, pi), and validity flags (P, 8)
    """
    p6 = np.asarray(target_pos, float)
    rot = np.asarray(target_rot, float)
    n = len(p6)
    d1, _, _, d4, d5, d6 = model.DH_D
    a2, a3 = model.DH_A[1], model.DH_A[2]
    x6, y6, z6 = rot[:, :, 0], rot[:, :, 1], rot[:, :, 2]
    p5 = p6 - d6 * z6
    rad = np.hypot(p5[:, 0], p5[:, 1])
    ok1 = rad >= d4
    psi = np.arctan2(p5[:, 1], p5[:, 0])
    phi = np.arcsin(np.clip(d4 / np.where(rad > 0, rad, 1.0), -1.0, 1.0))
    q = np.zeros((n, 2, 2, 2, 6))
    valid = np.broadcast_to(ok1[:, None, None, None], (n, 2, 2, 2)).copy()
    for a, t1 in enumerate((psi + phi, psi + np.pi - phi)):
        s1, c1 = np.sin(t1), np.cos(t1)
        c5 = (p6[:, 0] * s1 - p6[:, 1] * c1 - d4) / d6
        valid[:, a] &= (np.abs(c5) <= 1.0 + 1e-12)[:, None, None]
        t5_abs = np.arccos(np.clip(c5, -1.0, 1.0))
        for b, t5 in enumerate((t5_abs, -t5_abs)):
            s5 = np.sin(t5)
            singular = np.abs(s5) < 1e-9
            s5_safe = np.where(singular, 1.0, s5)
            t6 = np.where(
                singular,
                0.0,
                np.arctan2(-(y6[:, 0] * s1 - y6[:, 1] * c1) / s5_safe, (x6[:, 0] * s1 - x6[:, 1] * c1) / s5_safe),
            )
            # T14 = T01^-1 T06 (T45 T56)^-1, with the known theta1, theta5, theta6.
            t01 = _dh_single(t1, 0)
            t46 = _dh_single(t5, 4) @ _dh_single(t6, 5)
            t06 = np.zeros((n, 4, 4))
            t06[:, :3, :3], t06[:, :3, 3], t06[:, 3, 3] = rot, p6, 1.0
            t14 = np.linalg.inv(t01) @ t06 @ np.linalg.inv(t46)
            px, py = t14[:, 0, 3], t14[:, 1, 3]
            c3 = (px**2 + py**2 - a2**2 - a3**2) / (2 * a2 * a3)
            ok3 = np.abs(c3) <= 1.0 + 1e-12
            t3_abs = np.arccos(np.clip(c3, -1.0, 1.0))
            for c, t3 in enumerate((t3_abs, -t3_abs)):
                t2 = np.arctan2(py, px) - np.arctan2(a3 * np.sin(t3), a2 + a3 * np.cos(t3))
                t234 = np.arctan2(t14[:, 1, 0], t14[:, 0, 0])
                q[:, a, b, c] = np.stack([t1, t2, t3, t234 - t2 - t3, t5, t6], -1)
                valid[:, a, b, c] &= ok3
    q = wrap_angle(q.reshape(n, 8, 6))
    valid = valid.reshape(n, 8)
    pos, r = forward_kinematics(q)
    e_pos = np.abs(pos - p6[:, None]).max(-1)
    e_rot = np.abs(rotation_log(rot[:, None] @ np.swapaxes(r, -1, -2))).max(-1)
    return q, valid & (e_pos < tol) & (e_rot < tol)


def _dh_single(theta: np.ndarray, i: int) -> np.ndarray:
    """The DH transform of joint i (0-based) for a batch of angles."""
    c, s = np.cos(theta), np.sin(theta)
    t = np.zeros(np.shape(theta) + (4, 4))
    t[..., 0, 0], t[..., 0, 1], t[..., 0, 2], t[..., 0, 3] = c, -s * _CA[i], s * _SA[i], _A[i] * c
    t[..., 1, 0], t[..., 1, 1], t[..., 1, 2], t[..., 1, 3] = s, c * _CA[i], -c * _SA[i], _A[i] * s
    t[..., 2, 1], t[..., 2, 2], t[..., 2, 3], t[..., 3, 3] = _SA[i], _CA[i], _D[i], 1.0
    return t


def distinct_solutions(q: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """The distinct converged configurations (n, 6) of one target, in seed order."""
    distinct: list = []
    for s in q[ok]:
        if all(np.abs(wrap_angle(s - d)).max() > 1e-3 for d in distinct):
            distinct.append(s)
    return np.array(distinct).reshape(-1, 6)


def ik_candidates(q: np.ndarray, ok: np.ndarray, q0: np.ndarray) -> list:
    """Every configuration that reaches one target — its distinct IK solutions ``q[ok]`` and their
    2pi-shifted equivalents within the joint ranges — nearest to ``q0`` first (by the largest joint
    displacement; a stable sort, so ties keep the solvers' order)."""
    return list(ik_candidates_batch(np.asarray(q)[None], np.asarray(ok)[None], np.asarray(q0, dtype=float)[None])[0])


# The 2pi shifts of joints 1 and 2 in the order ``equivalent_configurations`` grows them: the
# solution itself, joint 1 -2pi / +2pi, then joint 2 -2pi / +2pi of each of those three.
_SHIFTS = np.zeros((9, 6))
_SHIFTS[[1, 5, 6], 0], _SHIFTS[[2, 7, 8], 0] = -2 * np.pi, 2 * np.pi
_SHIFTS[[3, 5, 7], 1], _SHIFTS[[4, 6, 8], 1] = -2 * np.pi, 2 * np.pi


def ik_candidates_batch(q: np.ndarray, ok: np.ndarray, q0: np.ndarray) -> list:
    """:func:`ik_candidates` of P targets at once, vectorised over the targets (the same
    configurations in the same order, bit for bit: an element of a shifted solution is the
    solution's own plus 0 or +-2pi, its key the same ``abs(c - q0).max()``, the sort as stable).

    :param q: (P, 8, 6) solver configurations, wrapped to [-pi, pi) (``analytic_ik``)
    :param ok: (P, 8) validity flags
    :param q0: (P, 6) the configuration each target's candidates are ordered from
    :return: a list of P arrays (n_p, 6), nearest first
    """
    q = np.asarray(q, dtype=float)
    ok = np.asarray(ok, dtype=bool)
    q0 = np.asarray(q0, dtype=float)
    n_targets, n_sol = ok.shape
    # distinct_solutions, in seed order: a valid solution is kept unless it is within 1e-3 rad
    # (wrapped, on every joint) of one kept before it
    near = np.abs(wrap_angle(q[:, :, None] - q[:, None, :])).max(-1) <= 1e-3  # (P, 8, 8)
    keep = np.zeros_like(ok)
    for k in range(n_sol):
        keep[:, k] = ok[:, k] & ~(near[:, k, :k] & keep[:, :k]).any(1)
    # equivalent_configurations of each kept solution (shifted joints within their ranges)
    cand = q[:, :, None, :] + _SHIFTS  # (P, 8, 9, 6)
    inside = ((_SHIFTS[:, :2] == 0) | (np.abs(cand[..., :2]) <= model.JOINT_LIMITS[:2])).all(-1) & keep[:, :, None]
    key = np.abs(cand - q0[:, None, None, :]).max(-1)
    out = []
    for p in range(n_targets):
        m = inside[p].ravel()
        c, k = cand[p].reshape(-1, 6)[m], key[p].ravel()[m]
        out.append(c[np.argsort(k, kind="stable")])
    return out


def inverse_kinematics(target_pos: np.ndarray, target_rot: np.ndarray) -> np.ndarray:
    """The distinct fixed-base UR5 inverse-kinematics solutions (n <= 8, 6) of one flange pose in
    the arm base frame, wrapped to [-pi, pi); empty (0, 6) if the pose is out of reach."""
    q, ok = analytic_ik(np.asarray(target_pos, float)[None], np.asarray(target_rot, float)[None])
    return distinct_solutions(q[0], ok[0])
