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
def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w) with w >= 0 of rotation matrices (Shepperd's method)."""
    r = np.asarray(r, dtype=float)
    batch = r.shape[:-2]
    m = r.reshape(-1, 3, 3)
    tr = np.trace(m, axis1=1, axis2=2)
    diag = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], -1)
    choice = np.argmax(np.concatenate([diag, tr[:, None]], -1), -1)
    out = np.empty((m.shape[0], 4))
    for k in range(m.shape[0]):
        a = m[k]
        c = choice[k]
        if c == 3:
            s = 2.0 * np.sqrt(1.0 + tr[k])
            out[k] = [(a[2, 1] - a[1, 2]) / s, (a[0, 2] - a[2, 0]) / s, (a[1, 0] - a[0, 1]) / s, s / 4]
        else:
            i, j, l = c, (c + 1) % 3, (c + 2) % 3
            s = 2.0 * np.sqrt(1.0 + a[i, i] - a[j, j] - a[l, l])
            v = np.empty(4)
            v[i] = s / 4
            v[j] = (a[j, i] + a[i, j]) / s
            v[l] = (a[l, i] + a[i, l]) / s
            v[3] = (a[l, j] - a[j, l]) / s
            out[k] = v
    out *= np.where(out[:, 3:4] < 0, -1.0, 1.0)
    return out.reshape(batch + (4,))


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
    out = np.empty(batch + (7, 4, 4))
    out[..., 0, :, :] = np.eye(4)
    ct, st = np.cos(q), np.sin(q)
    for i in range(6):
        t = np.zeros(batch + (4, 4))
        c, s = ct[..., i], st[..., i]
        t[..., 0, 0], t[..., 0, 1], t[..., 0, 2], t[..., 0, 3] = c, -s * _CA[i], s * _SA[i], _A[i] * c
        t[..., 1, 0], t[..., 1, 1], t[..., 1, 2], t[..., 1, 3] = s, c * _CA[i], -c * _SA[i], _A[i] * s
        t[..., 2, 1], t[..., 2, 2], t[..., 2, 3] = _SA[i], _CA[i], _D[i]
        t[..., 3, 3] = 1.0
        out[..., i + 1, :, :] = out[..., i, :, :] @ t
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


def inverse_kinematics(
    target_pos: np.ndarray,
    target_rot: np.ndarray,
    rng: np.random.Generator,
    n_seeds: int = 24,
    seeds: Optional[np.ndarray] = None,
    max_iters: int = 100,
    tol: float = 1e-6,
) -> np.ndarray:
    """Fixed-base UR5 inverse kinematics by damped least squares from several seeds.

    :param target_pos: flange position in the arm base frame (3,)
    :param target_rot: flange rotation in the arm base frame (3, 3)
    :param rng: random generator for the seeds
    :param n_seeds: number of random seeds (uniform in [-pi, pi)^6) besides ``seeds``
    :param seeds: optional extra seeds (k, 6), tried first
    :param max_iters: iterations per seed
    :param tol: accepted pose residual (m for position, rad for orientation)
    :return: distinct solutions (n, 6), wrapped to [-pi, pi), ordered by the seed that found
        them (``seeds`` first); empty (0, 6) if the pose is out of reach.
    """
    target_pos = np.asarray(target_pos, dtype=float)
    target_rot = np.asarray(target_rot, dtype=float)
    q = rng.uniform(-np.pi, np.pi, size=(n_seeds, 6))
    if seeds is not None:
        q = np.concatenate([np.atleast_2d(seeds).astype(float), q], 0)
    lam = np.full(len(q), 1e-2)
    eye = np.eye(6)

    def residual(qq):
        p, r = forward_kinematics(qq)
        e = np.concatenate([target_pos - p, rotation_log(target_rot @ np.swapaxes(r, -1, -2))], -1)
        return e

    err = residual(q)
    cost = np.einsum("ij,ij->i", err, err)
    for _ in range(max_iters):
        if np.all(np.abs(err).max(-1) < tol):
            break
        jac = jacobian(q)
        jt = np.swapaxes(jac, -1, -2)
        step = np.linalg.solve(jt @ jac + lam[:, None, None] * eye, (jt @ err[..., None]))[..., 0]
        q_new = q + step
        err_new = residual(q_new)
        cost_new = np.einsum("ij,ij->i", err_new, err_new)
        better = cost_new < cost
        q = np.where(better[:, None], q_new, q)
        err = np.where(better[:, None], err_new, err)
        cost = np.where(better, cost_new, cost)
        lam = np.clip(np.where(better, lam * 0.3, lam * 10.0), 1e-9, 1e6)
    ok = np.abs(err).max(-1) < tol
    sols = wrap_angle(q[ok])
    distinct: list = []
    for s in sols:
        if all(np.abs(wrap_angle(s - d)).max() > 1e-3 for d in distinct):
            distinct.append(s)
    return np.array(distinct).reshape(-1, 6)
