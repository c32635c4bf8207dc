"""Discrete attitude PID of the paper (section 3.3.1, Eq. 21).

a_t = Kp e_t + Ki sum_{k<=t} e_k + Kd (e_t - e_{t-1}), e = Z-Y-X Euler error to the initial
attitude (zero), clipped to +-0.1 N m per axis. The derivative is the per-step *difference*, as
the paper writes it: with Kd = 800 a per-second rate (x 1/0.1 s) would make the loop ten times
stiffer (damping ratio about 14 instead of 1.4, measured on this model's closed loop). Euler angles
(roll, pitch, yaw) act on the bus x, y, z axes, which holds for the small angles of this task.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from .base import ExpertPolicy

TORQUE_LIMIT = 0.1  # N m, the env's bus torque scale


class AttitudePID:
    """Single-env controller: ``reset(info)`` and ``__call__(info) -> action (3,)`` in [-1, 1].

    It also serves as the bus controller of ``envs.wrappers.ManipulatorOnlyWrapper``.
    """

    def __init__(self, kp: float = 15.0, ki: float = 2.5, kd: float = 800.0, limit: float = TORQUE_LIMIT):
        for name, v in (("kp", kp), ("ki", ki), ("kd", kd)):
            if not np.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if not 0 < limit <= TORQUE_LIMIT:
            raise ValueError(f"limit must be in (0, {TORQUE_LIMIT}] N m, got {limit!r}")
        self.kp, self.ki, self.kd, self.limit = float(kp), float(ki), float(kd), float(limit)
        self.reset(None)

    def reset(self, info: Any) -> None:
        self._sum = np.zeros(3)
        self._prev = None

    def torque(self, euler: np.ndarray) -> np.ndarray:
        """Bus torque (N m) for the current Z-Y-X Euler angles (roll, pitch, yaw)."""
        e = -np.asarray(euler, dtype=float)
        self._sum = self._sum + e
        prev = e if self._prev is None else self._prev
        self._prev = e
        u = self.kp * e + self.ki * self._sum + self.kd * (e - prev)
        return np.clip(u, -self.limit, self.limit)

    def __call__(self, info: Mapping[str, Any]) -> np.ndarray:
        return self.torque(info["base_euler"]) / TORQUE_LIMIT


class PIDExpert(ExpertPolicy):
    """The attitude PID as a batched expert for the ``base`` agent: :class:`AttitudePID`'s
    arithmetic on every env at once (its integrators ``sums`` and last errors ``prevs`` as
    (n_envs, 3) arrays, NaN rows where an episode has had no step yet), element for element the
    single-env controller's, so the torques are the same to the bit (``tests/test_experts.py``)."""

    agents = ("base",)
    state_attrs = ("sums", "prevs")

    def __init__(self, n_envs: int = 1, kp: float = 15.0, ki: float = 2.5, kd: float = 800.0):
        super().__init__(n_envs, kp=kp, ki=ki, kd=kd)
        AttitudePID(kp, ki, kd)  # checks the gains
        self.kp, self.ki, self.kd, self.limit = float(kp), float(ki), float(kd), TORQUE_LIMIT
        self.sums = np.zeros((self.n_envs, 3))
        self.prevs = np.full((self.n_envs, 3), np.nan)

    def _reset(self, env_index: int, info: Mapping[str, Any]) -> None:
        self.sums[env_index] = 0.0
        self.prevs[env_index] = np.nan

    def _act(self, infos: Sequence[Mapping[str, Any]]):
        e = -np.stack([np.asarray(i["base_euler"], dtype=float) for i in infos])
        self.sums = self.sums + e
        prev = np.where(np.isnan(self.prevs), e, self.prevs)
        self.prevs = e
        u = self.kp * e + self.ki * self.sums + self.kd * (e - prev)
        return {"base": np.clip(u, -self.limit, self.limit) / TORQUE_LIMIT}

    def set_state(self, state: Mapping[str, Any]) -> None:
        """Also the state of models saved before the batched form (a list of ``controllers``)."""
        if "controllers" in state and "sums" not in state:
            cs = state["controllers"]
            state = {"status": state["status"], "sums": np.stack([c._sum for c in cs]),
                     "prevs": np.stack([np.full(3, np.nan) if c._prev is None else c._prev for c in cs])}
        super().set_state(state)
