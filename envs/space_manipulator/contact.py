"""Contacts as one-sided kinematic stops: the joint path of one control step, batched.

Arm–bus, arm–panel and arm–arm contact forces are internal to the free-floating system, so they
never change its momentum; under kinematic joint-velocity control a contact only changes the
joint *path*, and the bus attitude follows from that path through the momentum model. This
module computes the path: the commanded joint velocity ``v`` is held for the control step
except where it would drive two checked shapes into each other.

Method (a velocity-level time-stepping scheme, as rigid-body engines use, on the clearances of
``collision.py``: exact below 1 cm, lower bounds beyond, which the tests below only need):

1. Certification. Each pair's clearance changes at most at the speed bound
   ``rho = sum_j |v_j| PAIR_REACH[p, j]``. A straight segment of duration T whose two ends have
   clearances ``c0`` and ``c1`` is free of contact if ``c0 + c1 > rho T`` for every pair. Most
   steps of most envs are certified with the two clearance evaluations that the step needs
   anyway (start: cached from the previous step; end).
2. The other envs advance in ``n_sub`` substeps of ``h = dt / n_sub`` (while an env's path is still
   straight, its pairs far enough for the whole step, ``c0 + c1 > rho (dt + 2h) + 2 margin``,
   are not re-evaluated: they can be neither in reach nor in contact). In each, every pair that
   the substep could reach (``c <= rho h + margin``) becomes a linearised constraint
   ``grad_c . v' >= -c / h`` (the clearance may fall to zero by the substep's end, never below,
   and a pair that is slightly inside is pushed out), and ``v'`` is the *command* repaired to satisfy
   them, each contact's blocked motion taken up by the joint whose motor gives way first
   (``project``). Motion that pushes into an obstacle is removed for as long as the command
   pushes; motion that slides along it or moves away passes unchanged; the obstacle holds no
   link back (no friction, as the PyBullet model has zero friction). An env that has not touched anything yet leaves the loop
   as soon as its remaining straight segment is certified (step 1).
3. A pair is *in contact* during the step if its clearance was at or below ``TOUCH`` at any
   substep boundary or at the end (resting contact included, as PyBullet reports it).

PyBullet resolves the same contact through its motor and contact constraints, with compliance
(ERP, a slight penetration), so the two agree closely but not exactly; ``tests/test_contacts.py``
bounds the difference.
"""

from __future__ import annotations

from typing import Dict, Optional

import numpy as np

from . import collision, model

TOUCH = 1e-3  # m: a pair within this clearance is in contact (flags, contact pairs)
MARGIN = 2e-3  # m: a pair this close, beyond what the substep can close, is constrained too
N_SUB = 10  # substeps of a control step while a contact is possible (10 ms at 0.1 s)
PGS_ITERS = 10  # passes over a substep's constraint rows
MAX_ROWS = 6  # constraints per env and substep (the six joint DOF), the closest pairs first



def all_clearances(q: np.ndarray) -> np.ndarray:
    """(N, N_PAIRS) clearances, exact below ``collision.EXACT_BELOW`` (lower bounds above)."""
    cap, box = collision.clearances(np.atleast_2d(q))
    return np.concatenate([cap, box], 1)


def project(v: np.ndarray, grad: np.ndarray, bound: np.ndarray, active: np.ndarray, iters: int = PGS_ITERS) -> np.ndarray:
    """Joint velocities closest to the command ``v`` (K, 6) in the motors' effort-weighted L1
    sense, sum_j F_j |v'_j - v_j|, subject to grad_r . v' >= bound_r for the active rows r
    (rows (K, R, 6), bounds (K, R), mask (K, R)).

    Why L1 with the effort limits F_j: a velocity-controlled joint holds its command until the
    torque that a contact force f puts on it, |grad_j| f, exceeds its motor limit. As the
    contact pushes back, the first joint to give way is the one with the largest
    |grad_j| / F_j, and it alone takes up the blocked motion: the other joints keep their
    commands (PyBullet's velocity motors behave this way: a shoulder-lift joint pressed onto
    the bus stops while the pan joint holds). With several rows, each violated row is repaired
    on its own weakest joint, in passes over the rows (Gauss–Seidel), closest pair first.
    """
    out = np.array(v, float)
    weight = np.array(model.UR5_EFFORT_LIMITS, float)
    lever = np.abs(grad) / weight  # (K, R, 6)
    jstar = np.argmax(lever, -1)  # (K, R): the joint that gives way for each row
    gj = np.take_along_axis(grad, jstar[..., None], -1)[..., 0]
    ok = active & (np.abs(gj) > 1e-9)
    rows = np.arange(len(out))
    going = np.ones(len(out), bool)  # each env iterates until its own rows hold (batch-independent)
    for _ in range(iters):
        worst = np.zeros(len(out))
        for r in range(bound.shape[1]):
            deficit = bound[:, r] - np.einsum("kj,kj->k", grad[:, r], out)
            fix = going & ok[:, r] & (deficit > 0)
            if fix.any():
                worst[fix] = np.maximum(worst[fix], deficit[fix])
                out[rows[fix], jstar[fix, r]] += deficit[fix] / gj[fix, r]
        going &= worst >= 1e-10
        if not going.any():
            break
    return out


def _repair(q: np.ndarray, v: np.ndarray, c: np.ndarray, reach: np.ndarray, h: float) -> np.ndarray:
    """The command ``v`` (K, 6) repaired for one substep of length ``h`` against the pairs in
    ``reach`` (K, P); rows are added while the repaired velocity could reach further pairs."""
    rows = reach.copy()
    for _ in range(3):
        env, pair = np.nonzero(rows)
        clear, grad = collision.clearance_jacobians(q, rows)
        k = min(MAX_ROWS, int(rows.sum(1).max()))
        # Per env, its constrained pairs padded to k rows, closest first.
        order = np.lexsort((clear, env))
        env, pair, clear, grad = env[order], pair[order], clear[order], grad[order]
        start = np.searchsorted(env, np.arange(len(q)))
        slot = np.arange(len(env)) - start[env]
        keep = slot < k
        g = np.zeros((len(q), k, 6))
        bnd = np.zeros((len(q), k))
        act = np.zeros((len(q), k), bool)
        g[env[keep], slot[keep]] = grad[keep]
        bnd[env[keep], slot[keep]] = -clear[keep] / h
        act[env[keep], slot[keep]] = True
        out = project(v, g, bnd, act)
        more = (c <= (np.abs(out) @ collision.PAIR_REACH.T) * h + MARGIN) & ~rows
        if not more.any():
            return out
        rows |= more
    return out


def sweep(q0: np.ndarray, v: np.ndarray, dt: float, clear0: Optional[np.ndarray] = None, n_sub: int = N_SUB) -> Dict[str, np.ndarray]:
    """Joint path of one control step with contacts (module docstring).

    :param q0: joint angles at the start (B, 6)
    :param v: commanded joint velocities (B, 6), held for the step
    :param dt: the step (s)
    :param clear0: clearances at ``q0`` (B, N_PAIRS) if known (e.g. from the previous step)
    :return: ``q`` (B, 6) at the end; ``velocities`` (B, n_sub, 6), the joint velocity over each
        substep (equal to ``v`` throughout for an env that met nothing); ``constrained`` (B,),
        whether the path differs from the straight one; ``touched`` (B, N_PAIRS), the pairs in
        contact during the step; ``clearance`` (B, N_PAIRS) at the end
    """
    q0 = np.asarray(q0, float)
    v = np.asarray(v, float)
    n = len(q0)
    h = dt / n_sub
    c_start = all_clearances(q0) if clear0 is None else clear0
    q_straight = q0 + v * dt
    c_end = all_clearances(q_straight)
    rho = np.abs(v) @ collision.PAIR_REACH.T  # (B, P) speed bound of each pair under v
    touched = (c_start <= TOUCH) | (c_end <= TOUCH)
    certified = ((c_start + c_end) > rho * dt).all(1) & ~(c_start <= TOUCH).any(1)
    # Pairs far for the whole straight step: along it their clearance stays above
    # (c_start + c_end - rho dt) / 2 > rho h + MARGIN, so while the path is straight they can be
    # neither in reach nor touched, and they are not re-evaluated (+inf) at the substeps.
    far = (c_start + c_end) > rho * (dt + 2 * h) + 2 * MARGIN
    velocities = np.broadcast_to(v[:, None], (n, n_sub, 6)).copy()
    q_out, c_out = q_straight.copy(), c_end.copy()
    constrained = np.zeros(n, bool)
    idx = np.flatnonzero(~certified)
    if len(idx):
        q = q0[idx].copy()
        vc = v[idx]
        c = c_start[idx]
        ce, rh = c_end[idx], rho[idx]
        free = np.ones(len(idx), bool)  # nothing constrained yet: the path is still straight
        live = np.ones(len(idx), bool)  # still in the substep loop
        tch = touched[idx]
        for s in range(n_sub):
            remaining = dt - s * h
            # A still-straight env whose rest of the step is certified leaves the loop.
            done = live & free & ((c + ce) > rh * remaining).all(1) & ~(c <= TOUCH).any(1)
            live &= ~done
            if s > 0:
                tch[live] |= c[live] <= TOUCH
            if not live.any():
                break
            li = np.flatnonzero(live)
            # Pairs the commanded motion could close within this substep.
            reach = c[li] <= rh[li] * h + MARGIN
            need = reach.any(1)
            vel = vc[li].copy()
            if need.any():
                ni = li[need]
                vel[need] = _repair(q[ni], vc[ni], c[ni], reach[need], h)
                changed = np.abs(vel[need] - vc[ni]).max(1) > 1e-12
                free[ni[changed]] = False
            q[li] += vel * h
            velocities[idx[li], s] = vel
            if s + 1 < n_sub:
                c[li] = all_clearances(q[li])
                straight = li[free[li]]
                c[straight] = np.where(far[idx[straight]], np.inf, c[straight])
        # Envs never constrained end exactly on the straight segment; the others where the
        # substeps took them.
        fin = ~free
        q_fin = q0[idx] + vc * dt
        q_fin[fin] = q[fin]
        c_fin = ce.copy()
        if fin.any():
            c_fin[fin] = all_clearances(q[fin])
        tch |= c_fin <= TOUCH
        q_out[idx], c_out[idx] = q_fin, c_fin
        touched[idx] = tch
        constrained[idx] = fin
    return {"q": q_out, "velocities": velocities, "constrained": constrained, "touched": touched, "clearance": c_out}
