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
    """The attitude PID as a batched expert for the ``base`` agent."""

    agents = ("base",)
    state_attrs = ("controllers",)

    def __init__(self, n_envs: int = 1, kp: float = 15.0, ki: float = 2.5, kd: float = 800.0):
        super().__init__(n_envs, kp=kp, ki=ki, kd=kd)
        self.controllers = [AttitudePID(kp, ki, kd) for _ in range(self.n_envs)]

    def _reset(self, env_index: int, info: Mapping[str, Any]) -> None:
        self.controllers[env_index].reset(info)

    def _act(self, infos: Sequence[Mapping[str, Any]]):
        return {"base": np.stack([c(i) for c, i in zip(self.controllers, infos)])}
