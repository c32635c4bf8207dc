"""Batched collision checks from the model's primitive shapes (the same ones the URDF holds).

Collisions depend on the joint angles only (the bus, its panels and the arm base are one rigid
body), so the check is a function of q, vectorised over a batch. Arm links are capsules, the
bus cube and the panels axis-aligned boxes in the bus frame, the panel booms capsules. As in
the PyBullet model, parent–child link pairs are not checked (they touch at their joints); two
shapes collide when their distance is <= 0.
"""

from __future__ import annotations

from typing import List, Optional, Tuple

import numpy as np

from . import model
from .kinematics import dh_frames

# Body indices: 0 bus, 1 ur5_base, 2..7 links 1..6 (as robot.LINK_LABELS, shifted by one).
BODY_NAMES = ("bus", "ur5_base") + model.LINK_NAMES


def _arm_capsules():
    """(body, segment start, segment end, radius) of every capsule carried by the arm links."""
    out = []
    for i, shapes in enumerate(model.LINK_SHAPES):
        for c in shapes:
            a, b = c.segment()
            out.append((i + 2, a, b, c.radius))
    return out


_ARM = _arm_capsules()
_ARM_BODY = np.array([c[0] for c in _ARM])
_ARM_A = np.array([c[1] for c in _ARM])  # in DH frame of its link
_ARM_B = np.array([c[2] for c in _ARM])
_ARM_R = np.array([c[3] for c in _ARM])
_BASE_A, _BASE_B = (np.array(p) + np.array(model.MOUNT_POS) for p in model.UR5_BASE_SHAPE.segment())

_BUS_BOXES, _BUS_CAPS = [], []
for _shape in model.bus_shapes():
    if isinstance(_shape, model.Box):
        _BUS_BOXES.append((np.array(_shape.center), np.array(_shape.size) / 2))
    else:
        _BUS_CAPS.append((*_shape.segment(), _shape.radius))
_BOX_C = np.array([b[0] for b in _BUS_BOXES])
_BOX_H = np.array([b[1] for b in _BUS_BOXES])


def _adjacent(a: int, b: int) -> bool:
    return abs(a - b) == 1  # chain bus(0) - ur5_base(1) - link1(2) - ... - link6(7)


# Capsule list: arm capsules, then the UR5 base capsule, then the bus booms.
_CAP_BODY = np.concatenate([_ARM_BODY, [1], np.zeros(len(_BUS_CAPS), int)])
_CAP_R = np.concatenate([_ARM_R, [model.UR5_BASE_SHAPE.radius], [c[2] for c in _BUS_CAPS]])
_CAP_PAIRS = np.array(
    [
        (i, j)
        for i in range(len(_CAP_BODY))
        for j in range(i + 1, len(_CAP_BODY))
        if _CAP_BODY[i] != _CAP_BODY[j] and not _adjacent(_CAP_BODY[i], _CAP_BODY[j]) and _CAP_BODY[i] >= 2
    ]
)
_BOX_PAIRS = np.array([(i, k) for i in range(len(_ARM)) for k in range(len(_BUS_BOXES)) if _ARM_BODY[i] >= 2])


def capsule_segments(q: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Segment end points (N, n_caps, 3) of every capsule in the bus frame for joint angles q (N, 6)."""
    q = np.atleast_2d(q)
    frames = dh_frames(q)  # (N, 7, 4, 4) arm base frame
    link_frames = frames[:, _ARM_BODY - 1]  # DH frame i for body i+1 -> index body-1
    rot, pos = link_frames[..., :3, :3], link_frames[..., :3, 3] + np.array(model.MOUNT_POS)
    a = np.einsum("ncij,cj->nci", rot, _ARM_A) + pos
    b = np.einsum("ncij,cj->nci", rot, _ARM_B) + pos
    n = len(q)
    fixed_a = np.concatenate([[_BASE_A], [c[0] for c in _BUS_CAPS]])
    fixed_b = np.concatenate([[_BASE_B], [c[1] for c in _BUS_CAPS]])
    a = np.concatenate([a, np.broadcast_to(fixed_a, (n,) + fixed_a.shape)], 1)
    b = np.concatenate([b, np.broadcast_to(fixed_b, (n,) + fixed_b.shape)], 1)
    return a, b


def segment_distance(p1, q1, p2, q2) -> np.ndarray:
    """Distance between segments p1-q1 and p2-q2 (batched; closest-point method of Ericson,
    *Real-Time Collision Detection*, 5.1.9)."""
    return _segment_closest(p1, q1, p2, q2)[0]


def _segment_closest(p1, q1, p2, q2) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Distance between segments p1-q1 and p2-q2 and the closest point on each (batched)."""
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = np.einsum("...i,...i->...", d1, d1)
    e = np.einsum("...i,...i->...", d2, d2)
    f = np.einsum("...i,...i->...", d2, r)
    c = np.einsum("...i,...i->...", d1, r)
    b = np.einsum("...i,...i->...", d1, d2)
    denom = a * e - b * b
    eps = 1e-12
    safe = lambda x: np.where(x > eps, x, 1.0)  # noqa: E731
    # General case; parallel segments (denom ~ 0) start from s = 0.
    s = np.where(denom > eps, np.clip((b * f - c * e) / safe(denom), 0.0, 1.0), 0.0)
    t = (b * s + f) / safe(e)
    t_c = np.clip(t, 0.0, 1.0)
    s = np.where(t != t_c, np.clip((b * t_c - c) / safe(a), 0.0, 1.0), s)
    t = t_c
    # Degenerate segments (points): the second a point -> t = 0; the first a point -> s = 0.
    point2, point1 = e <= eps, a <= eps
    s = np.where(point2, np.clip(-c / safe(a), 0.0, 1.0), s)
    t = np.where(point2, 0.0, t)
    t = np.where(point1, np.clip(f / safe(e), 0.0, 1.0), t)
    s = np.where(point1, 0.0, s)
    c1 = p1 + d1 * s[..., None]
    c2 = p2 + d2 * t[..., None]
    return np.linalg.norm(c1 - c2, axis=-1), c1, c2


def _point_box_distance(p, center, half):
    d = np.maximum(np.abs(p - center) - half, 0.0)
    return np.sqrt(np.einsum("...i,...i->...", d, d))


def segment_box_closest(a, b, center, half) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact distance from segments a-b to axis-aligned boxes (batched), with the closest point
    on each segment and on each box.

    Along the segment p(s) = a + s (b - a) the squared distance to the box is a convex,
    piecewise quadratic function of s whose pieces end where a coordinate crosses a face plane
    (six break points). On each piece the active coordinates are fixed, so its minimiser is
    closed-form; the smallest of the seven piece minima is the exact distance.
    """
    d = b - a
    u0 = a - center
    with np.errstate(divide="ignore", invalid="ignore"):
        brk = np.concatenate([(-half - u0) / d, (half - u0) / d], -1)  # (..., 6)
    brk = np.where(np.isfinite(brk), np.clip(brk, 0.0, 1.0), 0.0)
    knots = np.sort(np.concatenate([np.zeros(brk.shape[:-1] + (1,)), brk, np.ones(brk.shape[:-1] + (1,))], -1), -1)
    lo, hi = knots[..., :-1], knots[..., 1:]  # (..., 7) pieces
    mid = (lo + hi) / 2
    u_mid = u0[..., None, :] + mid[..., None] * d[..., None, :]  # (..., 7, 3)
    h = half[..., None, :]
    # On the piece, the excess of coordinate i is alpha_i + s d_i (zero where it is inside).
    alpha = np.where(u_mid > h, u0[..., None, :] - h, np.where(u_mid < -h, u0[..., None, :] + h, 0.0))
    dd = np.where((u_mid > h) | (u_mid < -h), d[..., None, :], 0.0)
    num = -(alpha * dd).sum(-1)
    den = (dd * dd).sum(-1)
    s_star = np.clip(np.where(den > 1e-15, num / np.where(den > 1e-15, den, 1.0), lo), lo, hi)
    f = ((alpha + s_star[..., None] * dd) ** 2).sum(-1)
    k = np.argmin(f, -1)
    s = np.take_along_axis(s_star, k[..., None], -1)[..., 0]
    p = a + d * s[..., None]
    q = np.clip(p, center - half, center + half)
    return np.linalg.norm(p - q, axis=-1), p, q


def segment_box_distance(a, b, center, half) -> np.ndarray:
    """Distance from segments a-b to axis-aligned boxes (batched, exact)."""
    return segment_box_closest(a, b, center, half)[0]


EXACT_BELOW = 0.01  # m: capsule-box clearances below this are exact (contact flags use 1 mm)


def clearances(q: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Clearances of every checked pair: capsule pairs (N, n_cap_pairs) and arm-capsule /
    bus-box pairs (N, n_box_pairs); <= 0 means contact.

    A clearance is exact where it is below ``EXACT_BELOW``; where the bounding spheres of the
    two shapes (a capsule's: centred at its segment's midpoint, radius half its segment plus its
    radius) are farther apart than that, it is their clearance, a lower bound, which saves the
    exact computation for the far pairs that dominate. Contact (<= 0) and the contact module's
    thresholds (1 mm, 2 mm) are therefore decided on exact values.
    """
    a, b = capsule_segments(q)
    i, j = _CAP_PAIRS[:, 0], _CAP_PAIRS[:, 1]
    mid, half_len = (a + b) / 2, np.sqrt(np.einsum("...i,...i->...", b - a, b - a)) / 2
    gap = mid[:, i] - mid[:, j]
    cap = np.sqrt(np.einsum("...i,...i->...", gap, gap)) - half_len[:, i] - half_len[:, j] - (_CAP_R[i] + _CAP_R[j])
    near = cap <= EXACT_BELOW
    if near.any():
        n_idx, p_idx = np.nonzero(near)
        ii, jj = i[p_idx], j[p_idx]
        cap[n_idx, p_idx] = segment_distance(a[n_idx, ii], b[n_idx, ii], a[n_idx, jj], b[n_idx, jj]) - (_CAP_R[ii] + _CAP_R[jj])
    ci, k = _BOX_PAIRS[:, 0], _BOX_PAIRS[:, 1]
    pa, pb = a[:, ci], b[:, ci]
    mid, half_len = (pa + pb) / 2, np.sqrt(np.einsum("...i,...i->...", pb - pa, pb - pa)) / 2
    box = _point_box_distance(mid, _BOX_C[k], _BOX_H[k]) - half_len - _CAP_R[ci]
    near = box <= EXACT_BELOW
    if near.any():
        n_idx, p_idx = np.nonzero(near)
        exact = segment_box_distance(pa[n_idx, p_idx], pb[n_idx, p_idx], _BOX_C[k[p_idx]], _BOX_H[k[p_idx]])
        box[n_idx, p_idx] = exact - _CAP_R[ci[p_idx]]
    return cap, box


# --------------------------------------------------------------------------------------------
# Clearances with their joint-space gradients (for contacts as one-sided kinematic stops)
# --------------------------------------------------------------------------------------------
# Every checked pair, capsule pairs first, then capsule-box pairs: the two bodies of each.
PAIR_BODIES = np.concatenate(
    [np.stack([_CAP_BODY[_CAP_PAIRS[:, 0]], _CAP_BODY[_CAP_PAIRS[:, 1]]], 1),
     np.stack([_ARM_BODY[_BOX_PAIRS[:, 0]], np.zeros(len(_BOX_PAIRS), int)], 1)]
)
N_PAIRS = len(PAIR_BODIES)


def _moves(body: np.ndarray) -> np.ndarray:
    """(..., 6) whether joint j moves body ``body`` (links 1..6 are bodies 2..7)."""
    return (body[..., None] >= 2) & (np.arange(6) <= body[..., None] - 2)


def _capsule_reach() -> np.ndarray:
    """(n_caps, 6): an upper bound, over all configurations, on the distance from joint j's axis
    origin to any point of capsule c that joint j moves (0 where it does not move it): the
    lengths of the DH translations between the joint and the capsule's link, plus the farthest
    end of the segment in the link's frame (triangle inequality)."""
    step = np.hypot(np.array(model.DH_A), np.array(model.DH_D))  # |translation| of DH transform k (frame k-1 -> k)
    reach = np.zeros((len(_CAP_BODY), 6))
    for c, body in enumerate(_CAP_BODY):
        if body < 2:
            continue
        link = body - 1  # DH frame index of the link
        far = max(np.linalg.norm(_ARM_A[c]), np.linalg.norm(_ARM_B[c]))
        for j in range(link):  # joint j (0-based) turns about DH frame j's z axis
            reach[c, j] = step[j:link].sum() + far
    return reach


_CAP_REACH = _capsule_reach()


def _pair_reach() -> np.ndarray:
    """Speed bound of each pair: |d clearance / dt| <= sum_j |qdot_j| PAIR_REACH[p, j].

    A clearance depends only on the two bodies' relative pose. A joint that moves both bodies
    (one up the chain from both) turns them together, rigidly, so it does not change their
    clearance: it contributes nothing. A joint that moves one of them contributes that body's
    reach about the joint (a point of it moves at most at reach x |qdot_j|)."""
    bodies = np.concatenate([_CAP_PAIRS, np.stack([_BOX_PAIRS[:, 0], np.full(len(_BOX_PAIRS), -1)], 1)])
    out = np.zeros((len(bodies), 6))
    for p, (a, b) in enumerate(bodies):
        move_a = _moves(_CAP_BODY[a])
        move_b = _moves(_CAP_BODY[b]) if b >= 0 else np.zeros(6, bool)  # -1: a bus box (fixed)
        out[p] = np.where(move_a & ~move_b, _CAP_REACH[a], 0.0) + (np.where(move_b & ~move_a, _CAP_REACH[b], 0.0) if b >= 0 else 0.0)
    return out


PAIR_REACH = _pair_reach()


def clearance_jacobians(q: np.ndarray, pairs: Optional[np.ndarray] = None) -> Tuple[np.ndarray, np.ndarray]:
    """Exact clearances and their gradients with respect to the joint angles, in the bus frame.

    :param q: joint angles (N, 6)
    :param pairs: optional (N, N_PAIRS) mask of the pairs wanted
    :return: without ``pairs``, clearances (N, N_PAIRS) and gradients (N, N_PAIRS, 6); with it,
        the flat lists for the selected (env, pair) entries in row-major order: (M,), (M, 6)

    The gradient is that of the distance between the closest points (envelope theorem):
    d c / d q_j = n . (v_j(p_a) - v_j(p_b)), with n the unit vector from the closest point of
    the second shape to that of the first and v_j(p) = z_j x (p - o_j) the velocity that a unit
    rate of joint j gives a point p of a body it moves.
    """
    q = np.atleast_2d(np.asarray(q, float))
    full = pairs is None
    if full:
        pairs = np.ones((len(q), N_PAIRS), bool)
    env, pair = np.nonzero(pairs)
    a, b = capsule_segments(q)
    frames = dh_frames(q)
    z = frames[:, :6, :3, 2][env]  # joint axes (M, 6, 3)
    o = (frames[:, :6, :3, 3] + np.array(model.MOUNT_POS))[env]
    n_cap = len(_CAP_PAIRS)
    is_cap = pair < n_cap
    m = len(env)
    clear = np.empty(m)
    pa, pb = np.empty((m, 3)), np.empty((m, 3))
    if is_cap.any():
        e, pp = env[is_cap], pair[is_cap]
        i, j = _CAP_PAIRS[pp, 0], _CAP_PAIRS[pp, 1]
        dist, pa[is_cap], pb[is_cap] = _segment_closest(a[e, i], b[e, i], a[e, j], b[e, j])
        clear[is_cap] = dist - (_CAP_R[i] + _CAP_R[j])
    if (~is_cap).any():
        e, pp = env[~is_cap], pair[~is_cap] - n_cap
        ci, k = _BOX_PAIRS[pp, 0], _BOX_PAIRS[pp, 1]
        dist, pa[~is_cap], pb[~is_cap] = segment_box_closest(a[e, ci], b[e, ci], _BOX_C[k], _BOX_H[k])
        clear[~is_cap] = dist - _CAP_R[ci]
    diff = pa - pb
    norm = np.linalg.norm(diff, axis=-1, keepdims=True)
    n = np.where(norm > 1e-12, diff / np.where(norm > 1e-12, norm, 1.0), 0.0)
    # n . (z_j x (pa - o_j)) = z_j . ((pa - o_j) x n): one cross product per joint and point.
    ma, mb = _moves(PAIR_BODIES[pair, 0]), _moves(PAIR_BODIES[pair, 1])  # (M, 6)
    ga = np.einsum("mjk,mjk->mj", z, np.cross(pa[:, None] - o, n[:, None])) * ma
    gb = np.einsum("mjk,mjk->mj", z, np.cross(pb[:, None] - o, n[:, None])) * mb
    grad = ga - gb
    if full:
        return clear.reshape(len(q), N_PAIRS), grad.reshape(len(q), N_PAIRS, 6)
    return clear, grad


def pair_names(pair_mask: np.ndarray) -> List[Tuple[str, str]]:
    """Sorted distinct body-name pairs of the pairs selected by a (N_PAIRS,) mask."""
    out = {tuple(sorted((BODY_NAMES[PAIR_BODIES[p, 0]], BODY_NAMES[PAIR_BODIES[p, 1]])))
           for p in np.flatnonzero(pair_mask)}
    return sorted(out)


def in_collision(q: np.ndarray) -> np.ndarray:
    """Collision flags (N,) for joint angles q (N, 6)."""
    cap, box = clearances(q)
    return (cap <= 0).any(-1) | (box <= 0).any(-1)


def contact_pairs(q: np.ndarray) -> List[List[Tuple[str, str]]]:
    """Names of the body pairs in contact, per configuration (sorted, like the PyBullet backend)."""
    cap, box = clearances(q)
    out: List[List[Tuple[str, str]]] = [[] for _ in range(len(cap))]
    for n in np.flatnonzero((cap <= 0).any(-1) | (box <= 0).any(-1)):
        pairs = set()
        for (i, j) in _CAP_PAIRS[cap[n] <= 0]:
            pairs.add(tuple(sorted((BODY_NAMES[_CAP_BODY[i]], BODY_NAMES[_CAP_BODY[j]]))))
        for (ci, _) in _BOX_PAIRS[box[n] <= 0]:
            pairs.add(tuple(sorted(("bus", BODY_NAMES[_ARM_BODY[ci]]))))
        out[n] = sorted(pairs)
    return out
