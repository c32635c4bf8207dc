"""Compiled (numba) twins of two experts' per-step work: the clearance filter
(:func:`sb3_dacmp.shield.clearance_filter`, used by the shield and by every arm expert) and the
forecast-descent rule (:func:`sb3_dacmp.experts.descent.descent_step`).

Why: in NumPy both pay call overhead per env, per pair and per candidate bend (the filter loops
over envs and pairs in Python; the rule makes a forecast and a clearance call for each of five
candidate bends), so the residual default's prior cost ~4x the batched env's step. Here each is
one loop over the batch (``prange``: both cores), built from the env's own kernels
(``envs.space_manipulator.kernels``: the momentum model, the straight-path rotation, the
clearances), operation for operation as the NumPy code, which stays as the reference:
``tests/test_prior_kernels.py`` holds the two to round-off. ``nogil``: callers may overlap them
with other work.
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

from envs.space_manipulator import kernels as K

_JIT = dict(cache=True, nogil=True, error_model="numpy")

#: the sideways steps the descent rule tries (``descent.SIZES``, in units of bend x three straight steps)
SIZES = np.array([0.0, 0.125, 0.25, 0.5, 1.0])
GRADIENT_STEP = 1e-3  # task.attitude_forecast_gradient's default step (rad)
FORECAST_SEGMENTS = 10  # task.attitude_forecast_rotation's segments
SEGMENT_SEGMENTS = 2  # descent.segment_rotation's segments


# ----------------------------------------------------------------------------- the clearance filter
@njit(**_JIT)
def project_clearance(clear, grad, n, qdot, stop_distance, watch_distance, dt, sweeps, use_box, lo, hi):
    """``shield.project_clearance`` on the first ``n`` rows of ``clear`` / ``grad`` (its pairs
    closer than ``watch_distance`` act), ``qdot`` (6,) projected in place; the box (``lo``,
    ``hi``) applied after each sweep when ``use_box``. Returns whether any constraint acted."""
    near = np.flatnonzero(clear[:n] < watch_distance)
    if len(near) == 0:
        return False
    order = near[np.argsort(clear[near])]
    acted = False
    for _ in range(sweeps):
        worst = 0.0
        for m in range(len(order)):
            p = order[m]
            gg = 0.0
            gq = 0.0
            for j in range(6):
                gg += grad[p, j] * grad[p, j]
                gq += grad[p, j] * qdot[j]
            if gg < 1e-12:
                continue
            deficit = (stop_distance - clear[p]) / dt - gq
            if deficit > 1e-12:
                for j in range(6):
                    qdot[j] = qdot[j] + deficit * grad[p, j] / gg
                worst = max(worst, deficit)
                acted = True
        if use_box:
            for j in range(6):
                qdot[j] = min(max(qdot[j], lo[j]), hi[j])
        if worst < 1e-9:
            break
    return acted


@njit(parallel=True, **_JIT)
def clearance_filter_batch(q, qdot, stop_distance, watch_distance, respect_limits, joint_limits, vmax, dt, out, acted, steps=1.0):
    """``shield.clearance_filter`` (engine ``"numba"``) for the rows of ``q`` and ``qdot`` (n, 6):
    the projected rates, clipped to ``vmax``, into ``out`` (n, 6), and which envs the constraint
    changed into ``acted`` (n,). ``steps``: the clearance must hold after that many steps of
    ``dt`` at the rate (the joint box stays one step's)."""
    for b in prange(q.shape[0]):
        bound = np.empty(K.N_PAIRS)
        K.clearances(q[b], bound)
        v = qdot[b].copy()
        acted[b] = False
        pairs = np.flatnonzero(bound < watch_distance)
        n = len(pairs)
        if n > 0:
            clear, grad = np.empty(n), np.empty((n, 6))
            K.clearance_jacobians(q[b], pairs, n, clear, grad)
            lo, hi = np.empty(6), np.empty(6)
            for j in range(6):  # shield.rate_box
                a = min(max((-joint_limits[j] - q[b, j]) / dt, -vmax), vmax)
                c = min(max((joint_limits[j] - q[b, j]) / dt, -vmax), vmax)
                lo[j], hi[j] = min(a, c), max(a, c)
            acted[b] = project_clearance(clear, grad, n, v, stop_distance, watch_distance, dt * steps, 10, respect_limits, lo, hi)
        for j in range(6):
            out[b, j] = min(max(v[j], -vmax), vmax)


# ----------------------------------------------------------------------------- rotations
@njit(**_JIT)
def _matmul(a, b, out):
    for i in range(3):
        for j in range(3):
            out[i, j] = a[i, 0] * b[0, j] + a[i, 1] * b[1, j] + a[i, 2] * b[2, j]


@njit(**_JIT)
def _angle(r):
    """``kinematics.rotation_angle`` of one matrix."""
    s0, s1, s2 = r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]
    cos = 0.5 * (r[0, 0] + r[1, 1] + r[2, 2] - 1.0)
    return np.arctan2(0.5 * np.sqrt(s0 * s0 + s1 * s1 + s2 * s2), cos)


@njit(**_JIT)
def _axis_angle(v0, v1, v2, r):
    """``kinematics.axis_angle_to_matrix`` (Rodrigues) of one rotation vector into ``r``."""
    ang = np.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    d = ang if ang > 0 else 1.0
    x, y, z = v0 / d, v1 / d, v2 / d
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    kk = np.empty((3, 3))
    _matmul(k, k, kk)
    s, c = np.sin(ang), 1 - np.cos(ang)
    for i in range(3):
        for j in range(3):
            r[i, j] = (1.0 if i == j else 0.0) + s * k[i, j] + c * kk[i, j]


@njit(**_JIT)
def _path_matrix(q0, q1, n, r, i_sys, h, com, ee_pos, ee_rot, qs, dq, b, w, scale=1.0):
    """The bus rotation matrix ``r`` of the straight path q0 -> q1 in ``n`` segments
    (``quat_to_matrix(momentum.straight_path_rotation(q0, q1, n))``); the arrays after ``r`` are
    scratch space (``kernels._straight_path_quat``'s)."""
    x, y, z, qw = K._straight_path_quat(q0, q1, n, i_sys, h, com, ee_pos, ee_rot, qs, dq, b, w, scale)
    K._rot(np.array([x, y, z, qw]), r)


# ----------------------------------------------------------------------------- the descent rule
@njit(parallel=True, **_JIT)
def descent_step_batch(q, goal, bus_rot, steps_left, bend, clearance, out, mass_scale=1.0):
    """``descent.descent_step`` for the rows of ``q``, ``goal`` (n, 6; finite goals), ``bus_rot``
    (n, 3, 3), ``steps_left`` (n,): the next configurations into ``out`` (n, 6). ``mass_scale``:
    the bus mass the forecast assumes, a multiple of nominal (the NumPy rule knows only 1)."""
    for row in prange(q.shape[0]):
        i_sys, h = np.empty((3, 3)), np.empty((3, 6))
        com, ee_pos, ee_rot = np.empty(3), np.empty(3), np.empty((3, 3))
        qs, dq, bb, w = np.empty(6), np.empty(6), np.empty(3), np.empty(3)
        k = max(float(steps_left[row]), 1.0)
        q0, g = q[row], goal[row]
        base = np.empty(6)
        for j in range(6):
            base[j] = q0[j] + (g[j] - q0[j]) / k
        for j in range(6):
            out[row, j] = base[j]
        if not (bend > 0 and k > 1):
            continue
        seg, r0, rest = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
        tmp, tmp2, turn = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
        # r0: the bus after the straight step (task.attitude_forecast_gradient's bus_rot)
        _path_matrix(q0, base, SEGMENT_SEGMENTS, seg, i_sys, h, com, ee_pos, ee_rot, qs, dq, bb, w, mass_scale)
        _matmul(bus_rot[row], seg, r0)
        # the forecast's slope at the straight step's end (task.attitude_forecast_gradient)
        coupling = np.empty((1, 3, 6))
        K.bus_coupling(base.reshape(1, 6), coupling, mass_scale)
        _path_matrix(base, g, FORECAST_SEGMENTS, rest, i_sys, h, com, ee_pos, ee_rot, qs, dq, bb, w, mass_scale)
        _matmul(r0, rest, tmp)
        now = _angle(tmp)
        slope = np.empty(6)
        moved = np.empty(6)
        for jj in range(6):
            for j in range(6):
                moved[j] = base[j] + (GRADIENT_STEP if j == jj else 0.0)
            _path_matrix(moved, g, FORECAST_SEGMENTS, rest, i_sys, h, com, ee_pos, ee_rot, qs, dq, bb, w, mass_scale)
            _axis_angle(GRADIENT_STEP * coupling[0, 0, jj], GRADIENT_STEP * coupling[0, 1, jj], GRADIENT_STEP * coupling[0, 2, jj], turn)
            _matmul(r0, turn, tmp)
            _matmul(tmp, rest, tmp2)
            slope[jj] = (_angle(tmp2) - now) / GRADIENT_STEP
        norm = 0.0
        size = 0.0
        for j in range(6):
            norm += slope[j] * slope[j]
            size += (g[j] - q0[j]) ** 2
        norm = max(np.sqrt(norm), 1e-12)
        size = np.sqrt(size) / k
        floor = np.empty(K.N_PAIRS)
        near = np.empty(K.N_PAIRS)
        if clearance > 0:
            K.clearances(q0, floor)
            for p in range(K.N_PAIRS):
                floor[p] = min(floor[p], clearance) - 1e-3
        best = np.inf
        cand = np.empty(6)
        for s in SIZES:
            for j in range(6):
                cand[j] = base[j] - (s * bend * 3.0) * size * (slope[j] / norm)
            _path_matrix(q0, cand, SEGMENT_SEGMENTS, seg, i_sys, h, com, ee_pos, ee_rot, qs, dq, bb, w, mass_scale)
            _matmul(bus_rot[row], seg, tmp)
            _path_matrix(cand, g, FORECAST_SEGMENTS, rest, i_sys, h, com, ee_pos, ee_rot, qs, dq, bb, w, mass_scale)
            _matmul(tmp, rest, tmp2)
            fc = _angle(tmp2)
            better = fc < best - 1e-9
            if better and clearance > 0 and s > 0:
                K.clearances(cand, near)
                for p in range(K.N_PAIRS):
                    if near[p] < floor[p]:
                        better = False
                        break
            if better:
                best = fc
                for j in range(6):
                    out[row, j] = cand[j]
