"""Compiled (numba) kernels of the momentum backend: one whole control step per env.

The NumPy implementation (``momentum.py``, ``contact.py``, ``collision.py``) is the reference;
this module runs the same algorithm, operation for operation, as one compiled loop over the
batch (``step_batch``), so that no NumPy call overhead is paid per substep, pair or run. Why
numba: the work is small fixed-size loops (6 joints, 83 pairs, 10 substeps) with data-dependent
branches (certification, contact rows), which vectorised NumPy pays for in call overhead and
masking and which a compiled loop does at the cost of its arithmetic; numba compiles plain
Python loops over NumPy arrays with no build step, caches the machine code on disk
(``cache=True``: compiled once per installation, not per process or test) and runs the batch
over the cores with ``prange``. ``tests/test_kernels.py`` holds this path to the NumPy one.

Every function below mirrors a NumPy function named in its docstring; constants are taken from
the same modules, so the model has one definition.
"""

from __future__ import annotations

import os

import numba
import numpy as np
from numba import njit, prange

# Threads: ``step_batch`` runs the envs of a batch on numba's threads (1.5x at batch 64 on two
# cores, measured). numba's default choice here is GNU OpenMP, which aborts any child forked
# after it started ("fork() called from a process already using GNU OpenMP"), e.g. SB3's
# SubprocVecEnv with start_method="fork"; the built-in workqueue layer is fork-safe (it is not
# safe for calls from several Python threads at once: set NUMBA_THREADING_LAYER=tbb for that,
# or numba.set_num_threads(1)). A layer the user chose through the environment is kept.
if "NUMBA_THREADING_LAYER" not in os.environ:
    numba.config.THREADING_LAYER = "workqueue"

from . import collision, contact, model
from .kinematics import _A, _CA, _D, _SA

# Model data as plain arrays (numba freezes global arrays as constants at compile time).
DH_A, DH_D, DH_CA, DH_SA = (np.ascontiguousarray(x, dtype=np.float64) for x in (_A, _D, _CA, _SA))
MOUNT = np.array(model.MOUNT_POS, float)
LINK_MASS = np.array(model.LINK_MASSES, float)
LINK_COM = np.array(model.LINK_COMS, float)
LINK_DIAG = np.array([model.link_inertia_diagonal(i) for i in range(6)], float)
BUS_MASS = float(model.BUS_MASS)
BUS_DIAG = np.array(model.BUS_INERTIA, float)
BASE_MASS = float(model.UR5_BASE_MASS)
BASE_DIAG = np.array(model.UR5_BASE_INERTIA, float)
BASE_COM = np.array(model.UR5_BASE_COM, float) + MOUNT  # in the bus frame
EFFORT = np.array(model.UR5_EFFORT_LIMITS, float)

N_ARM = len(collision._ARM_BODY)
CAP_LINK = (collision._ARM_BODY - 1).astype(np.int64)  # DH frame carrying arm capsule c
ARM_A = np.ascontiguousarray(collision._ARM_A, float)
ARM_B = np.ascontiguousarray(collision._ARM_B, float)
FIXED_A = np.ascontiguousarray(np.concatenate([[collision._BASE_A], [c[0] for c in collision._BUS_CAPS]]), float)
FIXED_B = np.ascontiguousarray(np.concatenate([[collision._BASE_B], [c[1] for c in collision._BUS_CAPS]]), float)
N_CAPS = N_ARM + len(FIXED_A)
CAP_R = np.ascontiguousarray(collision._CAP_R, float)
CAP_PAIRS = np.ascontiguousarray(collision._CAP_PAIRS, np.int64)
BOX_PAIRS = np.ascontiguousarray(collision._BOX_PAIRS, np.int64)
BOX_C = np.ascontiguousarray(collision._BOX_C, float)
BOX_H = np.ascontiguousarray(collision._BOX_H, float)
N_CAP_PAIRS = len(CAP_PAIRS)
N_PAIRS = collision.N_PAIRS
PAIR_BODIES = np.ascontiguousarray(collision.PAIR_BODIES, np.int64)
PAIR_REACH = np.ascontiguousarray(collision.PAIR_REACH, float)
EXACT_BELOW = collision.EXACT_BELOW
TOUCH, MARGIN, PGS_ITERS, MAX_ROWS = contact.TOUCH, contact.MARGIN, contact.PGS_ITERS, contact.MAX_ROWS

_JIT = dict(cache=True, nogil=True, error_model="numpy")


# ----------------------------------------------------------------------------- kinematics
@njit(**_JIT)
def dh_frames(q, out):
    """``kinematics.dh_frames`` for one configuration: out (7, 4, 4)."""
    out[0] = np.eye(4)
    t = np.zeros((4, 4))
    for i in range(6):
        c, s = np.cos(q[i]), np.sin(q[i])
        t[0, 0], t[0, 1], t[0, 2], t[0, 3] = c, -s * DH_CA[i], s * DH_SA[i], DH_A[i] * c
        t[1, 0], t[1, 1], t[1, 2], t[1, 3] = s, c * DH_CA[i], -c * DH_SA[i], DH_A[i] * s
        t[2, 0], t[2, 1], t[2, 2], t[2, 3] = 0.0, DH_SA[i], DH_CA[i], DH_D[i]
        t[3, 0], t[3, 1], t[3, 2], t[3, 3] = 0.0, 0.0, 0.0, 1.0
        for r in range(4):
            for k in range(4):
                acc = 0.0
                for m in range(4):
                    acc += out[i, r, m] * t[m, k]
                out[i + 1, r, k] = acc


@njit(**_JIT)
def _skew_sq_add(out, r, w):
    """out += w (|r|^2 E - r r^T)."""
    rr = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
    for i in range(3):
        for k in range(3):
            out[i, k] += w * ((rr if i == k else 0.0) - r[i] * r[k])


@njit(**_JIT)
def momentum_matrices(q, scale, i_sys, h, com, ee_pos, ee_rot):
    """``momentum.momentum_matrices`` for one configuration: I (3, 3), H (3, 6), the system
    centre of mass, flange position and rotation (bus frame), written into the outputs."""
    f = np.empty((7, 4, 4))
    dh_frames(q, f)
    p = np.empty((6, 3))
    il = np.zeros((6, 3, 3))
    for i in range(6):
        for a in range(3):
            acc = f[i + 1, a, 3] + MOUNT[a]
            for b in range(3):
                acc += f[i + 1, a, b] * LINK_COM[i, b]
            p[i, a] = acc
        for a in range(3):
            for b in range(3):
                acc = 0.0
                for k in range(3):
                    acc += f[i + 1, a, k] * LINK_DIAG[i, k] * f[i + 1, b, k]
                il[i, a, b] = acc
    m_bus = BUS_MASS * scale
    m_fixed = m_bus + BASE_MASS
    total = m_fixed + LINK_MASS.sum()
    for a in range(3):
        acc = m_fixed * (BASE_MASS * BASE_COM[a] / m_fixed)
        for i in range(6):
            acc += LINK_MASS[i] * p[i, a]
        com[a] = acc / total
    r = np.empty((6, 3))
    for i in range(6):
        for a in range(3):
            r[i, a] = p[i, a] - com[a]
    i_sys[:] = 0.0
    for a in range(3):
        i_sys[a, a] = BUS_DIAG[a] * scale + BASE_DIAG[a]
    _skew_sq_add(i_sys, -com, m_bus)
    _skew_sq_add(i_sys, BASE_COM - com, BASE_MASS)
    for i in range(6):
        for a in range(3):
            for b in range(3):
                i_sys[a, b] += il[i, a, b]
        _skew_sq_add(i_sys, r[i], LINK_MASS[i])
    # Suffix sums over links i >= j, accumulated from the tip.
    a_suf = 0.0
    v_suf = np.zeros(3)
    q_suf = np.zeros((3, 3))
    i_suf = np.zeros((3, 3))
    for j in range(5, -1, -1):
        m = LINK_MASS[j]
        a_suf += m * (r[j, 0] * r[j, 0] + r[j, 1] * r[j, 1] + r[j, 2] * r[j, 2])
        for a in range(3):
            v_suf[a] += m * r[j, a]
            for b in range(3):
                q_suf[a, b] += m * r[j, a] * r[j, b]
                i_suf[a, b] += il[j, a, b]
        z = f[j, :3, 2]
        s = np.empty(3)
        for a in range(3):
            s[a] = f[j, a, 3] + MOUNT[a] - com[a]
        vs = v_suf[0] * s[0] + v_suf[1] * s[1] + v_suf[2] * s[2]
        vz = v_suf[0] * z[0] + v_suf[1] * z[1] + v_suf[2] * z[2]
        for a in range(3):
            qz = q_suf[a, 0] * z[0] + q_suf[a, 1] * z[1] + q_suf[a, 2] * z[2]
            iz = i_suf[a, 0] * z[0] + i_suf[a, 1] * z[1] + i_suf[a, 2] * z[2]
            h[a, j] = z[a] * a_suf - z[a] * vs - qz + s[a] * vz + iz
    for a in range(3):
        ee_pos[a] = f[6, a, 3] + MOUNT[a]
        for b in range(3):
            ee_rot[a, b] = f[6, a, b]


@njit(**_JIT)
def _straight_path_quat(q0, q1, n, i_sys, h, com, ee_pos, ee_rot, q, dq, b, w, scale=1.0):
    """The bus rotation (quaternion x, y, z, w; bus frame) of the straight joint path q0 -> q1 cut
    into ``n`` segments, zero momentum, nominal mass (``momentum.path_rotation``; ``scale``: the
    bus mass and inertia as a multiple of nominal); the arrays after ``n`` are scratch space."""
    for j in range(6):
        dq[j] = q1[j] - q0[j]
    x, y, z, qw = 0.0, 0.0, 0.0, 1.0
    for k in range(n):
        s = (k + 0.5) / n
        for j in range(6):
            q[j] = q0[j] + s * dq[j]
        momentum_matrices(q, scale, i_sys, h, com, ee_pos, ee_rot)
        for a in range(3):
            acc = 0.0
            for j in range(6):
                acc += h[a, j] * dq[j]
            b[a] = -acc / n
        solve3(i_sys, b, w)
        ang = np.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
        if ang > 0.0:
            sh = np.sin(ang / 2) / ang
            bx, by, bz, bw = w[0] * sh, w[1] * sh, w[2] * sh, np.cos(ang / 2)
        else:
            bx, by, bz, bw = 0.0, 0.0, 0.0, 1.0
        # (x, y, z, qw) <- (x, y, z, qw) * (bx, by, bz, bw), the Hamilton product of momentum._quat_mul
        x, y, z, qw = (qw * bx + x * bw + y * bz - z * by, qw * by - x * bz + y * bw + z * bx,
                       qw * bz + x * by - y * bx + z * bw, qw * bw - x * bx - y * by - z * bz)
    norm = np.sqrt(x * x + y * y + z * z + qw * qw)
    return x / norm, y / norm, z / norm, qw / norm


@njit(**_JIT)
def straight_path_attitude(q0, q1, n, out, scale=1.0):
    """``momentum.straight_path_attitude`` for the rows of ``q1`` (C, 6), written into ``out`` (C,)
    (``scale``: the bus mass and inertia as a multiple of nominal)."""
    i_sys, h = np.empty((3, 3)), np.empty((3, 6))
    com, ee_pos, ee_rot = np.empty(3), np.empty(3), np.empty((3, 3))
    q, dq, b, w = np.empty(6), np.empty(6), np.empty(3), np.empty(3)
    for c in range(q1.shape[0]):
        qw = _straight_path_quat(q0, q1[c], n, i_sys, h, com, ee_pos, ee_rot, q, dq, b, w, scale)[3]
        out[c] = 2.0 * np.arccos(min(1.0, abs(qw)))


@njit(**_JIT)
def straight_path_rotations(q0, q1, n, out):
    """``momentum.straight_path_rotation`` row by row: the bus rotation of the straight path from
    ``q0[b]`` to ``q1[b]`` (both (B, 6)) as a unit quaternion (x, y, z, w), written into ``out`` (B, 4)."""
    i_sys, h = np.empty((3, 3)), np.empty((3, 6))
    com, ee_pos, ee_rot = np.empty(3), np.empty(3), np.empty((3, 3))
    q, dq, b, w = np.empty(6), np.empty(6), np.empty(3), np.empty(3)
    for r in range(q0.shape[0]):
        x, y, z, qw = _straight_path_quat(q0[r], q1[r], n, i_sys, h, com, ee_pos, ee_rot, q, dq, b, w)
        out[r, 0], out[r, 1], out[r, 2], out[r, 3] = x, y, z, qw


# ----------------------------------------------------------------------------- geometry
@njit(**_JIT)
def bus_coupling(q, out, scale=1.0):
    """``momentum.bus_coupling`` for the rows of ``q`` (B, 6), nominal bus mass (``scale``: a
    multiple of it), written into ``out`` (B, 3, 6)."""
    i_sys = np.empty((3, 3))
    h = np.empty((3, 6))
    com, ee_pos, ee_rot = np.empty(3), np.empty(3), np.empty((3, 3))
    b, w = np.empty(3), np.empty(3)
    for k in range(q.shape[0]):
        momentum_matrices(q[k], scale, i_sys, h, com, ee_pos, ee_rot)
        for j in range(6):
            for a in range(3):
                b[a] = -h[a, j]
            solve3(i_sys, b, w)
            for a in range(3):
                out[k, a, j] = w[a]


@njit(**_JIT)
def capsule_segments(f, a, b):
    """``collision.capsule_segments`` for one configuration from its DH frames f (7, 4, 4)."""
    for c in range(N_ARM):
        k = CAP_LINK[c]
        for i in range(3):
            ai = f[k, i, 3] + MOUNT[i]
            bi = ai
            for j in range(3):
                ai += f[k, i, j] * ARM_A[c, j]
                bi += f[k, i, j] * ARM_B[c, j]
            a[c, i], b[c, i] = ai, bi
    for c in range(len(FIXED_A)):
        for i in range(3):
            a[N_ARM + c, i], b[N_ARM + c, i] = FIXED_A[c, i], FIXED_B[c, i]


@njit(**_JIT)
def _clip01(x):
    return min(max(x, 0.0), 1.0)


@njit(**_JIT)
def _closest_params(a, e, f, c, b):
    """The segment parameters (s, t) of the closest points of two segments from the dot products
    a = d1.d1, e = d2.d2, f = d2.r, c = d1.r, b = d1.d2 (Ericson 5.1.9, as ``collision._segment_closest``)."""
    eps = 1e-12
    denom = a * e - b * b
    sa = a if a > eps else 1.0
    se = e if e > eps else 1.0
    s = _clip01((b * f - c * e) / denom) if denom > eps else 0.0
    t = (b * s + f) / se
    tc = _clip01(t)
    if t != tc:
        s = _clip01((b * tc - c) / sa)
    t = tc
    if e <= eps:
        s = _clip01(-c / sa)
        t = 0.0
    if a <= eps:
        t = _clip01(f / se)
        s = 0.0
    return s, t


@njit(**_JIT)
def segment_closest(p1, q1, p2, q2, c1, c2):
    """``collision._segment_closest`` for one pair: distance, closest points into c1, c2."""
    a = e = f = c = b = 0.0
    for i in range(3):
        d1, d2, r = q1[i] - p1[i], q2[i] - p2[i], p1[i] - p2[i]
        a += d1 * d1
        e += d2 * d2
        f += d2 * r
        c += d1 * r
        b += d1 * d2
    s, t = _closest_params(a, e, f, c, b)
    dist = 0.0
    for i in range(3):
        c1[i] = p1[i] + (q1[i] - p1[i]) * s
        c2[i] = p2[i] + (q2[i] - p2[i]) * t
        dist += (c1[i] - c2[i]) ** 2
    return np.sqrt(dist)


@njit(**_JIT)
def _cap_pair_distance(a, b, i, j):
    """``segment_closest`` for capsules i, j of the (n_caps, 3) end-point arrays, distance only
    (indices instead of row views: no per-pair array objects in the hot loop)."""
    aa = e = f = c = bb = 0.0
    for k in range(3):
        d1, d2, r = b[i, k] - a[i, k], b[j, k] - a[j, k], a[i, k] - a[j, k]
        aa += d1 * d1
        e += d2 * d2
        f += d2 * r
        c += d1 * r
        bb += d1 * d2
    s, t = _closest_params(aa, e, f, c, bb)
    dist = 0.0
    for k in range(3):
        x = (a[i, k] + (b[i, k] - a[i, k]) * s) - (a[j, k] + (b[j, k] - a[j, k]) * t)
        dist += x * x
    return np.sqrt(dist)


@njit(**_JIT)
def segment_box_closest(a, b, center, half, p, qb):
    """``collision.segment_box_closest`` for one segment and box: the exact distance, closest
    points into p (segment) and qb (box)."""
    w = np.empty(20)  # one scratch block: d, u0, the 8 knots, alpha, dd
    d, u0, knots, alpha, dd = w[0:3], w[3:6], w[6:14], w[14:17], w[17:20]
    for i in range(3):
        d[i] = b[i] - a[i]
        u0[i] = a[i] - center[i]
    knots[0], knots[7] = 0.0, 1.0
    for i in range(3):
        lo_b = (-half[i] - u0[i]) / d[i]
        hi_b = (half[i] - u0[i]) / d[i]
        knots[1 + i] = _clip01(lo_b) if np.isfinite(lo_b) else 0.0
        knots[4 + i] = _clip01(hi_b) if np.isfinite(hi_b) else 0.0
    for i in range(1, 8):  # insertion sort of the knots
        x = knots[i]
        j = i - 1
        while j >= 0 and knots[j] > x:
            knots[j + 1] = knots[j]
            j -= 1
        knots[j + 1] = x
    best_f, best_s = np.inf, 0.0
    for k in range(7):
        lo, hi = knots[k], knots[k + 1]
        mid = (lo + hi) / 2
        num = den = 0.0
        for i in range(3):
            um = u0[i] + mid * d[i]
            if um > half[i]:
                alpha[i], dd[i] = u0[i] - half[i], d[i]
            elif um < -half[i]:
                alpha[i], dd[i] = u0[i] + half[i], d[i]
            else:
                alpha[i], dd[i] = 0.0, 0.0
            num -= alpha[i] * dd[i]
            den += dd[i] * dd[i]
        s = num / den if den > 1e-15 else lo
        s = min(max(s, lo), hi)
        fv = 0.0
        for i in range(3):
            fv += (alpha[i] + s * dd[i]) ** 2
        if fv < best_f:
            best_f, best_s = fv, s
    dist = 0.0
    for i in range(3):
        p[i] = a[i] + d[i] * best_s
        qb[i] = min(max(p[i], center[i] - half[i]), center[i] + half[i])
        dist += (p[i] - qb[i]) ** 2
    return np.sqrt(dist)


@njit(**_JIT)
def clearances(q, out):
    """``contact.all_clearances`` (= ``collision.clearances``, capsule pairs then box pairs)
    for one configuration: exact below ``EXACT_BELOW``, the bounding-sphere lower bound above."""
    clearances_skip(q, _NO_SKIP, out)


_NO_SKIP = np.zeros(N_PAIRS, np.bool_)


@njit(**_JIT)
def clearances_skip(q, skip, out):
    """``clearances`` with the pairs marked in ``skip`` not computed: set to +inf (pairs the
    sweep has certified far for the rest of a straight step, ``contact.sweep``)."""
    f = np.empty((7, 4, 4))
    dh_frames(q, f)
    a = np.empty((N_CAPS, 3))
    b = np.empty((N_CAPS, 3))
    capsule_segments(f, a, b)
    c1, c2 = np.empty(3), np.empty(3)
    half = np.empty(N_CAPS)
    for c in range(N_CAPS):
        half[c] = np.sqrt((b[c, 0] - a[c, 0]) ** 2 + (b[c, 1] - a[c, 1]) ** 2 + (b[c, 2] - a[c, 2]) ** 2) / 2
    for k in range(N_CAP_PAIRS):
        if skip[k]:
            out[k] = np.inf
            continue
        i, j = CAP_PAIRS[k, 0], CAP_PAIRS[k, 1]
        sq = 0.0
        for m in range(3):
            g = (a[i, m] + b[i, m]) / 2 - (a[j, m] + b[j, m]) / 2
            sq += g * g
        val = np.sqrt(sq) - half[i] - half[j] - (CAP_R[i] + CAP_R[j])
        if val <= EXACT_BELOW:
            val = _cap_pair_distance(a, b, i, j) - (CAP_R[i] + CAP_R[j])
        out[k] = val
    for k in range(len(BOX_PAIRS)):
        if skip[N_CAP_PAIRS + k]:
            out[N_CAP_PAIRS + k] = np.inf
            continue
        ci, bx = BOX_PAIRS[k, 0], BOX_PAIRS[k, 1]
        sq = ln = 0.0
        for i in range(3):
            mid = (a[ci, i] + b[ci, i]) / 2
            ex = max(abs(mid - BOX_C[bx, i]) - BOX_H[bx, i], 0.0)
            sq += ex * ex
            ln += (b[ci, i] - a[ci, i]) ** 2
        val = np.sqrt(sq) - np.sqrt(ln) / 2 - CAP_R[ci]
        if val <= EXACT_BELOW:
            val = segment_box_closest(a[ci], b[ci], BOX_C[bx], BOX_H[bx], c1, c2) - CAP_R[ci]
        out[N_CAP_PAIRS + k] = val


@njit(**_JIT)
def clearance_jacobians(q, pairs, n, clear, grad):
    """``collision.clearance_jacobians`` for one configuration and the first n entries of the
    pair list ``pairs``: exact clearances (n,) and joint gradients (n, 6)."""
    f = np.empty((7, 4, 4))
    dh_frames(q, f)
    a = np.empty((N_CAPS, 3))
    b = np.empty((N_CAPS, 3))
    capsule_segments(f, a, b)
    pa, pb, nv = np.empty(3), np.empty(3), np.empty(3)
    for m in range(n):
        pr = pairs[m]
        if pr < N_CAP_PAIRS:
            i, j = CAP_PAIRS[pr, 0], CAP_PAIRS[pr, 1]
            clear[m] = segment_closest(a[i], b[i], a[j], b[j], pa, pb) - (CAP_R[i] + CAP_R[j])
        else:
            ci, bx = BOX_PAIRS[pr - N_CAP_PAIRS, 0], BOX_PAIRS[pr - N_CAP_PAIRS, 1]
            clear[m] = segment_box_closest(a[ci], b[ci], BOX_C[bx], BOX_H[bx], pa, pb) - CAP_R[ci]
        norm = np.sqrt((pa[0] - pb[0]) ** 2 + (pa[1] - pb[1]) ** 2 + (pa[2] - pb[2]) ** 2)
        for i in range(3):
            nv[i] = (pa[i] - pb[i]) / norm if norm > 1e-12 else 0.0
        body_a, body_b = PAIR_BODIES[pr, 0], PAIR_BODIES[pr, 1]
        for j in range(6):
            g = 0.0
            for side in range(2):
                body = body_a if side == 0 else body_b
                if body >= 2 and j <= body - 2:
                    pt = pa if side == 0 else pb
                    # z_j . ((p - o_j) x n)
                    rx, ry, rz = pt[0] - f[j, 0, 3] - MOUNT[0], pt[1] - f[j, 1, 3] - MOUNT[1], pt[2] - f[j, 2, 3] - MOUNT[2]
                    cx, cy, cz = ry * nv[2] - rz * nv[1], rz * nv[0] - rx * nv[2], rx * nv[1] - ry * nv[0]
                    val = f[j, 0, 2] * cx + f[j, 1, 2] * cy + f[j, 2, 2] * cz
                    g += val if side == 0 else -val
            grad[m, j] = g


# ----------------------------------------------------------------------------- contacts
@njit(**_JIT)
def project(v, grad, bound, k, out):
    """``contact.project`` for one env and its first k rows (all active)."""
    out[:] = v
    jstar = np.empty(k, np.int64)
    gj = np.empty(k)
    ok = np.empty(k, np.bool_)
    for r in range(k):
        best, arg = -1.0, 0
        for j in range(6):
            lever = abs(grad[r, j]) / EFFORT[j]
            if lever > best:
                best, arg = lever, j
        jstar[r], gj[r] = arg, grad[r, arg]
        ok[r] = abs(gj[r]) > 1e-9
    for _ in range(PGS_ITERS):
        worst = 0.0
        for r in range(k):
            dot = 0.0
            for j in range(6):
                dot += grad[r, j] * out[j]
            deficit = bound[r] - dot
            if ok[r] and deficit > 0:
                worst = max(worst, deficit)
                out[jstar[r]] += deficit / gj[r]
        if worst < 1e-10:
            break


@njit(**_JIT)
def _speed_bound(v, out):
    for p in range(N_PAIRS):
        acc = 0.0
        for j in range(6):
            acc += abs(v[j]) * PAIR_REACH[p, j]
        out[p] = acc


@njit(**_JIT)
def repair(q, v, c, reach, h, out):
    """``contact._repair`` for one env: the command v repaired for one substep."""
    rows = reach.copy()
    pairs = np.empty(N_PAIRS, np.int64)
    clear = np.empty(N_PAIRS)
    grad = np.empty((N_PAIRS, 6))
    rho = np.empty(N_PAIRS)
    for _ in range(3):
        n = 0
        for p in range(N_PAIRS):
            if rows[p]:
                pairs[n] = p
                n += 1
        clearance_jacobians(q, pairs, n, clear, grad)
        order = np.argsort(clear[:n], kind="mergesort")  # closest first, ties in pair order
        k = min(MAX_ROWS, n)
        g = np.empty((k, 6))
        bnd = np.empty(k)
        for r in range(k):
            g[r] = grad[order[r]]
            bnd[r] = -clear[order[r]] / h
        project(v, g, bnd, k, out)
        _speed_bound(out, rho)
        more = False
        for p in range(N_PAIRS):
            if not rows[p] and c[p] <= rho[p] * h + MARGIN:
                rows[p] = True
                more = True
        if not more:
            return


@njit(**_JIT)
def sweep(q0, v, dt, c_start, n_sub, q_out, vel, touched, c_out):
    """``contact.sweep`` for one env. Writes the end joint angles, the substep velocities
    (n_sub, 6), the pairs touched and the end clearances; returns whether the path bent."""
    h = dt / n_sub
    q_straight = q0 + v * dt
    c_end = np.empty(N_PAIRS)
    clearances(q_straight, c_end)
    rho = np.empty(N_PAIRS)
    _speed_bound(v, rho)
    certified = True
    any_touch = False
    far = np.empty(N_PAIRS, np.bool_)  # far for the whole straight step: not re-evaluated while straight
    for p in range(N_PAIRS):
        touched[p] = c_start[p] <= TOUCH or c_end[p] <= TOUCH
        any_touch |= c_start[p] <= TOUCH
        if not (c_start[p] + c_end[p] > rho[p] * dt):
            certified = False
        far[p] = c_start[p] + c_end[p] > rho[p] * (dt + 2 * h) + 2 * MARGIN
    for s in range(n_sub):
        vel[s] = v
    if certified and not any_touch:
        q_out[:] = q_straight
        c_out[:] = c_end
        return False
    q = q0.copy()
    c = c_start.copy()
    free = True
    reach = np.empty(N_PAIRS, np.bool_)
    vs = np.empty(6)
    for s in range(n_sub):
        remaining = dt - s * h
        if free:
            done = True
            for p in range(N_PAIRS):
                if not (c[p] + c_end[p] > rho[p] * remaining) or c[p] <= TOUCH:
                    done = False
                    break
            if done:
                break
        if s > 0:
            for p in range(N_PAIRS):
                touched[p] |= c[p] <= TOUCH
        need = False
        for p in range(N_PAIRS):
            reach[p] = c[p] <= rho[p] * h + MARGIN
            need |= reach[p]
        vs[:] = v
        if need:
            repair(q, v, c, reach, h, vs)
            for j in range(6):
                if abs(vs[j] - v[j]) > 1e-12:
                    free = False
        for j in range(6):
            q[j] += vs[j] * h
        vel[s] = vs
        if s + 1 < n_sub:
            if free:
                clearances_skip(q, far, c)
            else:
                clearances(q, c)
    if free:
        q_out[:] = q0 + v * dt
        c_out[:] = c_end
    else:
        q_out[:] = q
        clearances(q, c_out)
    for p in range(N_PAIRS):
        touched[p] |= c_out[p] <= TOUCH
    return not free


# ----------------------------------------------------------------------------- bus motion
@njit(**_JIT)
def _rot(quat, out):
    """``kinematics.quat_to_matrix`` (normalising) for one quaternion (x, y, z, w)."""
    n = np.sqrt(quat[0] ** 2 + quat[1] ** 2 + quat[2] ** 2 + quat[3] ** 2)
    x, y, z, w = quat[0] / n, quat[1] / n, quat[2] / n, quat[3] / n
    out[0, 0], out[0, 1], out[0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)
    out[1, 0], out[1, 1], out[1, 2] = 2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)
    out[2, 0], out[2, 1], out[2, 2] = 2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)


@njit(**_JIT)
def quat_to_matrix_batch(q, out):
    """``kinematics.quat_to_matrix`` of quaternions (n, 4) (x, y, z, w) into ``out`` (n, 3, 3),
    bit for bit NumPy's: the same operations in the same order, the norm's sum of squares
    accumulated left to right as NumPy's reduction of four elements does (``tests/test_kernels.py``)."""
    for b in range(q.shape[0]):
        x0, y0, z0, w0 = q[b, 0], q[b, 1], q[b, 2], q[b, 3]
        n = np.sqrt(((x0 * x0 + y0 * y0) + z0 * z0) + w0 * w0)
        x, y, z, w = x0 / n, y0 / n, z0 / n, w0 / n
        out[b, 0, 0], out[b, 0, 1], out[b, 0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)
        out[b, 1, 0], out[b, 1, 1], out[b, 1, 2] = 2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)
        out[b, 2, 0], out[b, 2, 1], out[b, 2, 2] = 2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)


@njit(**_JIT)
def matrix_to_quat_batch(m, out):
    """``kinematics.matrix_to_quat`` (Shepperd's method) of rotation matrices (n, 3, 3) into
    ``out`` (n, 4), bit for bit NumPy's: the same candidate row (the first largest pivot, as
    ``argmax``), normalised with the norm summed left to right, the sign made w >= 0."""
    for b in range(m.shape[0]):
        m00, m11, m22 = m[b, 0, 0], m[b, 1, 1], m[b, 2, 2]
        tr = m00 + m11 + m22
        s10, s20, s21 = m[b, 1, 0] + m[b, 0, 1], m[b, 2, 0] + m[b, 0, 2], m[b, 2, 1] + m[b, 1, 2]
        d21, d02, d10 = m[b, 2, 1] - m[b, 1, 2], m[b, 0, 2] - m[b, 2, 0], m[b, 1, 0] - m[b, 0, 1]
        k, best = 0, m00
        if m11 > best:
            k, best = 1, m11
        if m22 > best:
            k, best = 2, m22
        if tr > best:
            k, best = 3, tr
        if k == 0:
            a0, a1, a2, a3 = 1 + m00 - m11 - m22, s10, s20, d21
        elif k == 1:
            a0, a1, a2, a3 = s10, 1 - m00 + m11 - m22, s21, d02
        elif k == 2:
            a0, a1, a2, a3 = s20, s21, 1 - m00 - m11 + m22, d10
        else:
            a0, a1, a2, a3 = d21, d02, d10, 1 + tr
        n = np.sqrt(((a0 * a0 + a1 * a1) + a2 * a2) + a3 * a3)
        a0, a1, a2, a3 = a0 / n, a1 / n, a2 / n, a3 / n
        sign = -1.0 if a3 < 0 else 1.0
        out[b, 0], out[b, 1], out[b, 2], out[b, 3] = a0 * sign, a1 * sign, a2 * sign, a3 * sign


@njit(**_JIT)
def solve3(m, b, x):
    """x = m^-1 b for a 3x3 matrix (Cramer's rule; the system inertia is symmetric positive
    definite and well conditioned, so this agrees with LU to round-off)."""
    c00 = m[1, 1] * m[2, 2] - m[1, 2] * m[2, 1]
    c01 = m[1, 2] * m[2, 0] - m[1, 0] * m[2, 2]
    c02 = m[1, 0] * m[2, 1] - m[1, 1] * m[2, 0]
    det = m[0, 0] * c00 + m[0, 1] * c01 + m[0, 2] * c02
    x[0] = (b[0] * c00 + b[1] * (m[0, 2] * m[2, 1] - m[0, 1] * m[2, 2]) + b[2] * (m[0, 1] * m[1, 2] - m[0, 2] * m[1, 1])) / det
    x[1] = (b[0] * c01 + b[1] * (m[0, 0] * m[2, 2] - m[0, 2] * m[2, 0]) + b[2] * (m[0, 2] * m[1, 0] - m[0, 0] * m[1, 2])) / det
    x[2] = (b[0] * c02 + b[1] * (m[0, 1] * m[2, 0] - m[0, 0] * m[2, 1]) + b[2] * (m[0, 0] * m[1, 1] - m[0, 1] * m[1, 0])) / det


@njit(**_JIT)
def omega_body(i_sys, h, quat, L, qdot, w, r, rhs):
    """``MomentumBackend._omega_body`` for one env: solves I w = R^T L - H qdot (r, rhs:
    scratch (3, 3) and (3,); r holds the bus rotation on return)."""
    _rot(quat, r)
    for a in range(3):
        acc = r[0, a] * L[0] + r[1, a] * L[1] + r[2, a] * L[2]
        for j in range(6):
            acc -= h[a, j] * qdot[j]
        rhs[a] = acc
    solve3(i_sys, rhs, w)


@njit(**_JIT)
def _deriv(i_sys, h, quat, L, qdot, tau, dq, dl, scratch):
    """d(quat)/dt and dL/dt; scratch (5, 3): w, rhs and the rotation's three rows."""
    w, rhs, r = scratch[0], scratch[1], scratch[2:5]
    omega_body(i_sys, h, quat, L, qdot, w, r, rhs)
    ax, ay, az, aw = quat[0], quat[1], quat[2], quat[3]
    bx, by, bz = w[0], w[1], w[2]
    dq[0] = 0.5 * (aw * bx + ay * bz - az * by)
    dq[1] = 0.5 * (aw * by - ax * bz + az * bx)
    dq[2] = 0.5 * (aw * bz + ax * by - ay * bx)
    dq[3] = 0.5 * (-ax * bx - ay * by - az * bz)
    for a in range(3):
        dl[a] = r[a, 0] * tau[0] + r[a, 1] * tau[1] + r[a, 2] * tau[2]


@njit(**_JIT)
def segment(quat, L, q0, qdot, dt, tau, scale, i0, h0, i_end, h_end, com, ee_pos, ee_rot):
    """``MomentumBackend._segment`` for one env: one RK4 step of (quat, L) in place along
    q0 + qdot t, t in [0, dt]; the model at the segment's end into the outputs."""
    i_mid, h_mid = np.empty((3, 3)), np.empty((3, 6))
    c_, p_, r_ = np.empty(3), np.empty(3), np.empty((3, 3))
    qs = np.empty(6)
    for j in range(6):
        qs[j] = q0[j] + qdot[j] * (0.5 * dt)
    momentum_matrices(qs, scale, i_mid, h_mid, c_, p_, r_)
    for j in range(6):
        qs[j] = q0[j] + qdot[j] * dt
    momentum_matrices(qs, scale, i_end, h_end, com, ee_pos, ee_rot)
    kq = np.empty((4, 4))  # the four stages' d(quat)/dt
    kl = np.empty((4, 3))  # and dL/dt
    yq, yl = np.empty(4), np.empty(3)
    scratch = np.empty((5, 3))
    _deriv(i0, h0, quat, L, qdot, tau, kq[0], kl[0], scratch)
    for stage in range(1, 4):
        f = dt if stage == 3 else 0.5 * dt
        for a in range(4):
            yq[a] = quat[a] + f * kq[stage - 1, a]
        for a in range(3):
            yl[a] = L[a] + f * kl[stage - 1, a]
        if stage == 3:
            _deriv(i_end, h_end, yq, yl, qdot, tau, kq[3], kl[3], scratch)
        else:
            _deriv(i_mid, h_mid, yq, yl, qdot, tau, kq[stage], kl[stage], scratch)
    n = 0.0
    for a in range(4):
        quat[a] += dt / 6 * (kq[0, a] + 2 * kq[1, a] + 2 * kq[2, a] + kq[3, a])
        n += quat[a] * quat[a]
    n = np.sqrt(n)
    for a in range(4):
        quat[a] /= n
    for a in range(3):
        L[a] += dt / 6 * (kl[0, a] + 2 * kl[1, a] + 2 * kl[2, a] + kl[3, a])


@njit(parallel=True, **_JIT)
def step_batch(q, qdot_cmd, quat, L, tau, scale, dt, n_sub, contacts, clear, i0, h0,
               qdot_out, touched, bent, com, ee_pos, ee_rot):
    """One control step of every env in place (``MomentumBackend.step``): joint angles q, bus
    quaternion and momentum L; ``clear`` holds the clearances at q on entry and on exit
    (contacts only); ``i0``/``h0`` the model at q on entry, at the step's end on exit (with
    com, ee_pos, ee_rot). Writes the end joint velocity, touched pairs and the bent flags."""
    for b in prange(len(q)):
        v = qdot_cmd[b].copy()
        vel = np.empty((n_sub, 6))
        q_end = np.empty(6)
        is_bent = False
        if contacts:
            c_end = np.empty(N_PAIRS)
            is_bent = sweep(q[b], v, dt, clear[b], n_sub, q_end, vel, touched[b], c_end)
            clear[b] = c_end
        i_end, h_end = np.empty((3, 3)), np.empty((3, 6))
        if not is_bent:
            segment(quat[b], L[b], q[b], v, dt, tau[b], scale[b], i0[b], h0[b], i_end, h_end, com[b], ee_pos[b], ee_rot[b])
            q_end[:] = q[b] + v * dt
            qdot_out[b] = v
        else:
            h = dt / n_sub
            qb = q[b].copy()
            i_s, h_s = i0[b].copy(), h0[b].copy()
            lo = 0
            for hi in range(1, n_sub + 1):
                if hi < n_sub:
                    same = True
                    for j in range(6):
                        if vel[hi, j] != vel[hi - 1, j]:
                            same = False
                    if same:
                        continue
                d = (hi - lo) * h
                vr = vel[lo].copy()
                segment(quat[b], L[b], qb, vr, d, tau[b], scale[b], i_s, h_s, i_end, h_end, com[b], ee_pos[b], ee_rot[b])
                qb += vr * d
                i_s[:], h_s[:] = i_end, h_end
                lo = hi
            qdot_out[b] = vel[n_sub - 1]
        q[b] = q_end
        bent[b] = is_bent
        i0[b], h0[b] = i_end, h_end


@njit(parallel=True, **_JIT)
def batch_clearances(q, out):
    """Clearances (N, N_PAIRS) of configurations q (N, 6)."""
    for b in prange(len(q)):
        clearances(q[b], out[b])


@njit(parallel=True, **_JIT)
def batch_momentum(q, scale, i_sys, h, com, ee_pos, ee_rot):
    """``momentum.momentum_matrices`` for a batch, into the outputs."""
    for b in prange(len(q)):
        momentum_matrices(q[b], scale[b], i_sys[b], h[b], com[b], ee_pos[b], ee_rot[b])
