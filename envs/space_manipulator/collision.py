"""Batched collision checks from the model's primitive shapes (the same ones the URDF holds).

Collisions depend on the joint angles only (the bus, its panels and the arm base are one rigid
body), so the check is a function of q, vectorised over a batch. Arm links are capsules, the
bus cube and the panels axis-aligned boxes in the bus frame, the panel booms capsules. As in
the PyBullet model, parent–child link pairs are not checked (they touch at their joints); two
shapes collide when their distance is <= 0.
"""

from __future__ import annotations

from typing import List, Tuple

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
    return np.linalg.norm(c1 - c2, axis=-1)


def _point_box_distance(p, center, half):
    d = np.maximum(np.abs(p - center) - half, 0.0)
    return np.sqrt(np.einsum("...i,...i->...", d, d))


def segment_box_distance(a, b, center, half, iters: int = 24) -> np.ndarray:
    """Distance from segments a-b to axis-aligned boxes (batched). The distance to a convex set
    is convex along a segment, so a ternary search finds its minimum (the bracket shrinks to
    0.67^iters of the segment: 24 iterations, < 0.02 mm for these links; the distance error is
    smaller still, being flat at the minimum)."""
    lo, hi = np.zeros(a.shape[:-1]), np.ones(a.shape[:-1])
    d = b - a
    for _ in range(iters):
        m1, m2 = lo + (hi - lo) / 3, hi - (hi - lo) / 3
        f1 = _point_box_distance(a + d * m1[..., None], center, half)
        f2 = _point_box_distance(a + d * m2[..., None], center, half)
        left = f1 <= f2
        hi = np.where(left, m2, hi)
        lo = np.where(left, lo, m1)
    return _point_box_distance(a + d * ((lo + hi) / 2)[..., None], center, half)


def clearances(q: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Clearances of every checked pair: capsule pairs (N, n_cap_pairs) and arm-capsule /
    bus-box pairs (N, n_box_pairs); <= 0 means contact.

    Capsule pairs are exact. A capsule-box clearance is exact where it is small; where the
    capsule's bounding sphere is clear of the box it is that sphere's (positive) clearance, a
    lower bound, which saves the search for the far pairs that dominate.
    """
    a, b = capsule_segments(q)
    i, j = _CAP_PAIRS[:, 0], _CAP_PAIRS[:, 1]
    cap = segment_distance(a[:, i], b[:, i], a[:, j], b[:, j]) - (_CAP_R[i] + _CAP_R[j])
    ci, k = _BOX_PAIRS[:, 0], _BOX_PAIRS[:, 1]
    pa, pb = a[:, ci], b[:, ci]
    mid, half_len = (pa + pb) / 2, np.sqrt(np.einsum("...i,...i->...", pb - pa, pb - pa)) / 2
    box = _point_box_distance(mid, _BOX_C[k], _BOX_H[k]) - half_len - _CAP_R[ci]
    near = box <= 0
    if near.any():
        n_idx, p_idx = np.nonzero(near)
        exact = segment_box_distance(pa[n_idx, p_idx], pb[n_idx, p_idx], _BOX_C[k[p_idx]], _BOX_H[k[p_idx]])
        box[n_idx, p_idx] = exact - _CAP_R[ci[p_idx]]
    return cap, box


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
