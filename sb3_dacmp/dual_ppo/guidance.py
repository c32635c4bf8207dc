"""Prior-policy guidance (paper, section 3.3.2): TESG switching, linear blending, none.

TESG — per env and per timestep one Bernoulli draw zeta ~ U(0, 1), shared by the guided
agents: zeta <= p(k) executes the agents' actions, otherwise the expert's (Eq. 23), with the
selection probability of Eq. (24), p(k) = p0 + span k / k_g for k <= k_g and 1 after
(p0 = 0.3, span = 0.5, k_g = 15; k = number of completed updates).

Linear blending (Cao et al. 2023, Eq. 22) — a = w_k a_theta + (1 - w_k) a_prior with the same
schedule as TESG's p(k) for w_k (0.3 -> 0.8 over k_g updates, then 1), so the two differ only in
how the prior enters, not in how much of it there is.

What the agents are trained on (``DualPPO``): under TESG the executed action, the agent's or
the expert's, with its log-probability under the current policy (recomputed where the expert
acted), so the PPO ratio is defined; under linear blending the agent's own output a_theta, as in
the paper's description of Eq. (22): the blend is executed, so the agent must learn actions that
make up for the prior's share ("compensatory actions", the weakness the paper names).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Dict, Optional, Sequence, Tuple

import numpy as np

MODES = ("tesg", "linear", "none")


@dataclass(frozen=True)
class GuidanceSchedule:
    """p(k) of Eq. (24): ``p0 + span * k / k_g`` for ``k <= k_g``, 1 after."""

    k_g: int = 15
    p0: float = 0.3
    span: float = 0.5

    def __post_init__(self):
        if isinstance(self.k_g, bool) or not isinstance(self.k_g, (int, np.integer)) or self.k_g < 0:
            raise ValueError(f"k_g must be an integer >= 0 (guidance updates), got {self.k_g!r}")
        if not (0.0 <= self.p0 <= 1.0 and 0.0 <= self.p0 + self.span <= 1.0):
            raise ValueError(f"p0 and p0 + span must lie in [0, 1], got p0={self.p0!r}, span={self.span!r}")

    def __call__(self, k: int) -> float:
        if k > self.k_g:
            return 1.0
        return self.p0 + self.span * (k / self.k_g if self.k_g else 1.0)


class Guidance:
    """Mixes agent and expert actions.

    :param mode: ``"tesg"``, ``"linear"`` or ``"none"``
    :param schedule: the p(k) / w_k schedule
    :param agents: the guided agents (default: every agent the expert acts for)
    """

    def __init__(self, mode: str = "tesg", schedule: Optional[GuidanceSchedule] = None, agents: Optional[Sequence[str]] = None):
        if mode not in MODES:
            raise ValueError(f"guidance must be one of {MODES}, got {mode!r}")
        self.mode = mode
        self.schedule = schedule or GuidanceSchedule()
        self.agents = tuple(agents) if agents is not None else None

    def active(self, k: int) -> bool:
        return self.mode != "none" and self.schedule(k) < 1.0

    def mix(
        self,
        k: int,
        agent_actions: Dict[str, np.ndarray],
        expert_actions: Dict[str, np.ndarray],
        rng: np.random.Generator,
    ) -> Tuple[Dict[str, np.ndarray], np.ndarray]:
        """Executed actions per agent, and the per-env share of the expert in them (B,):
        1/0 for TESG switching, 1 - w_k for blending."""
        n = len(next(iter(agent_actions.values())))
        guided = [a for a in (self.agents or expert_actions.keys()) if a in expert_actions]
        out = dict(agent_actions)
        if not self.active(k) or not guided:
            return out, np.zeros(n)
        p = self.schedule(k)
        if self.mode == "tesg":
            use_expert = rng.uniform(size=n) > p  # zeta <= p(k): the agents act
            for a in guided:
                out[a] = np.where(use_expert[:, None], expert_actions[a], agent_actions[a])
            return out, use_expert.astype(float)
        for a in guided:  # linear blending, agent actions clipped to the action bounds first
            out[a] = p * np.clip(agent_actions[a], -1.0, 1.0) + (1.0 - p) * expert_actions[a]
        return out, np.full(n, 1.0 - p)

    def to_config(self) -> dict:
        return {"mode": self.mode, "schedule": asdict(self.schedule), "agents": list(self.agents) if self.agents else None}
