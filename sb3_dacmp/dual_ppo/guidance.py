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

import time
from dataclasses import asdict, dataclass
from typing import Dict, Optional, Sequence, Tuple

import warnings

import numpy as np

from ..experts.base import ExpertPolicy, make_expert
from .plugins import Plugin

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


class ExpertGuidance(Plugin):
    """The plug-in (:mod:`.plugins`) through which TESG and linear blending act on a rollout:
    the expert planned where it will act, its proposal mixed into the executed actions, and reset
    at each episode start while guidance runs (an episode that began unguided is marked stale and
    planned for when a guided rollout reaches it)."""

    def __init__(self, model):
        self.mode = model.guidance_mode

    @classmethod
    def build(cls, model):
        return None if model.guidance_mode == "none" else cls(model)

    def rollout_start(self, model, ro) -> None:
        self.guided = ro.guided = model.guidance.active(ro.k)
        ro.store_own = self.mode == "linear"  # blending trains on the agents' own output (Eq. 22)
        if self.guided and model.expert is None:
            raise RuntimeError(
                f"guidance {self.mode!r} is active at update {ro.k} but the expert {model.expert_config!r} "
                "could not be built; load the model with DualPPO.load(path, env, expert=<ExpertPolicy>)")
        if ro.fresh:
            model._expert_stale = np.ones(model.n_envs, bool)
        if self.guided and model._expert_stale.any():  # an expert that plans at reset (RRT*, an optimiser) plans only where it will act
            stale = np.flatnonzero(model._expert_stale)
            self._reset(model, stale, model._expert_infos)
            model._expert_stale[stale] = False
        # episodes that end on this rollout's last step begin in the next update: plan for them
        # only if that update is guided too
        self.guided_next = self.guided and model.guidance.active(ro.k + 1)

    @staticmethod
    def _reset(model, indices, infos) -> None:
        if model.expert is not None:
            for i in indices:
                model.expert.reset(int(i), infos[i])

    def choose(self, model, ro) -> None:
        if not self.guided:
            return
        t1 = time.perf_counter()
        proposal = model.expert.act(model._expert_infos)
        ro.timer["expert"] += time.perf_counter() - t1
        ro.executed, ro.share = model.guidance.mix(ro.k, ro.actions, proposal, model._guidance_rng)

    def episodes_began(self, model, ro, idx, resets) -> None:
        if self.guided if ro.t + 1 < ro.n_steps else self.guided_next:  # once guidance has ended the expert rests
            t3 = time.perf_counter()
            self._reset(model, idx, model._expert_infos)
            ro.timer["expert"] += time.perf_counter() - t3
        else:
            model._expert_stale[idx] = True


def build_expert(model) -> None:
    """``model.expert``: the guidance's expert built for the model's env count (None without guidance)."""
    if model.guidance_mode != "none" and model.expert_config is None and model._expert_instance is None:
        raise ValueError(f"guidance={model.guidance_mode!r} needs an expert (expert=...), or use guidance='none'")
    model.expert = None
    if model.guidance_mode == "none":
        return
    inst = model._expert_instance
    if inst is not None:
        model.expert_config = inst.to_config()
    try:
        model.expert = inst if inst is not None and inst.n_envs == model.n_envs else make_expert(model.expert_config, model.n_envs)
    except ValueError as e:
        if not getattr(model, "_lenient_expert", False):
            raise
        # load(): a model can predict and evaluate without its expert (e.g. one defined in a
        # user's script); guided learning asks for it (load(..., expert=...)).
        warnings.warn(f"the saved expert could not be rebuilt ({e}); pass load(..., expert=...) to continue guided learning")
    unknown = [a for a in (model.expert.agents if model.expert is not None else ()) if a not in model.agents]
    if unknown:
        raise ValueError(f"the expert acts for {unknown}, which the env's action space does not have")


def store_guidance(model, guidance, expert, k_g, p0, span, agents) -> None:
    """The guidance keywords; the expert registered for the env's id where none is given, and
    TESG by default where there is one."""
    model.k_g, model.guidance_p0, model.guidance_span = k_g, p0, span
    model.guidance_agents = list(agents) if agents is not None else None
    if expert is None and guidance != "none" and model.env is not None:
        from .env_interface import env_defaults

        expert = env_defaults(model.env, "expert")
    if guidance is None:
        if expert is None and model.env is not None:
            warnings.warn("no expert given and none declared by the env (metadata['sb3_dacmp']['expert']) or registered "
                          "for its id (sb3_dacmp.experts.register_default_expert): DualPPO runs without guidance")
        guidance = "tesg" if expert is not None else "none"
    model.guidance_mode = guidance
    model._expert_instance = expert if isinstance(expert, ExpertPolicy) else None
    model.expert_config = expert.to_config() if isinstance(expert, ExpertPolicy) else expert


def check_guidance_mode(guidance) -> None:
    if guidance is not None and guidance not in MODES:
        raise ValueError(f"guidance must be one of {MODES} (or None: TESG where an expert is known), got {guidance!r}")
