"""System momentum from body states and the model's inertial parameters (Umetani & Yoshida 1989).

Independent of any simulator: it takes each body's centre-of-mass position, inertial-frame
rotation and velocities, with masses and principal inertias from ``model.link_inertials()``.
"""

from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np

from . import model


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
