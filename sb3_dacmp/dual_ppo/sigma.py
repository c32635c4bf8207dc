"""A σ schedule for the agents' actions (``DualPPO(sigma_schedule=...)``), beyond the paper.

None (SB3 and the paper): each agent's σ (SB3's state-independent log-std) is learned.
``{"start": s0, "end": s1, "updates": N}``: σ is not learned; before update k (0-based) every
agent's σ is s0 (s1/s0)^(min(k, N)/N) — log-linear from s0 to s1 over N updates, then constant.
``{agent: {...}, ...}``: the same per agent named; the others' σ stays learned. Why: a learned σ
falls about 0.01 per update, while a trained policy's episodes meet the success thresholds only
below σ ≈ 0.05 (research log, "How much noise an episode survives"). The residual default uses it.
"""

from __future__ import annotations

from typing import Any, Dict, Optional, Sequence

import numpy as np
import torch as th

from ..checks import check_int, check_positive
from .plugins import Plugin


SIGMA_SCHEDULE_KEYS = ("start", "end", "updates")


def _one_sigma_schedule(name: str, schedule) -> Dict[str, Any]:
    if not isinstance(schedule, dict) or set(schedule) != set(SIGMA_SCHEDULE_KEYS):
        raise ValueError(f"{name} must be a dict with exactly the keys start, end, updates, got {schedule!r}")
    return {"start": check_positive(f"{name}['start']", schedule["start"]), "end": check_positive(f"{name}['end']", schedule["end"]),
            "updates": check_int(f"{name}['updates']", schedule["updates"], minimum=1)}


def check_sigma_schedule(schedule) -> Optional[Dict[str, Any]]:
    """None; one schedule ``{"start": float, "end": float, "updates": int}`` (every agent); or such
    schedules by agent name (``{"base": {...}}``: the agents named, the others' σ stays learned) —
    after checking it."""
    if schedule is None:
        return None
    if isinstance(schedule, dict) and schedule and set(schedule) != set(SIGMA_SCHEDULE_KEYS) and all(
            isinstance(k, str) and isinstance(v, dict) for k, v in schedule.items()):
        return {agent: _one_sigma_schedule(f"sigma_schedule[{agent!r}]", s) for agent, s in schedule.items()}
    if not isinstance(schedule, dict) or set(schedule) != set(SIGMA_SCHEDULE_KEYS):
        raise ValueError("sigma_schedule must be None, a dict with exactly the keys start, end, updates (every agent's σ), "
                         f"or such dicts by agent name (those agents' σ), got {schedule!r}")
    return _one_sigma_schedule("sigma_schedule", schedule)


def sigma_plans(schedule: Optional[Dict[str, Any]], agents: Sequence[str]) -> Dict[str, Dict[str, Any]]:
    """The checked ``sigma_schedule`` as one schedule per scheduled agent."""
    if schedule is None:
        return {}
    if set(schedule) == set(SIGMA_SCHEDULE_KEYS):
        return {a: schedule for a in agents}
    unknown = sorted(set(schedule) - set(agents))
    if unknown:
        raise ValueError(f"sigma_schedule names agents {unknown} this env does not have; its agents are {list(agents)}")
    return {a: schedule[a] for a in agents if a in schedule}


def check_against_log_std_init(schedule, policy_kwargs) -> None:
    """A schedule for every agent would overwrite ``policy_kwargs['log_std_init']``: refused."""
    if schedule is not None and set(schedule) == set(SIGMA_SCHEDULE_KEYS) and "log_std_init" in (policy_kwargs or {}):
        raise ValueError("sigma_schedule sets every agent's σ from the first update on, so policy_kwargs['log_std_init'] "
                         "would have no effect: give one of them")


def sigma_at(plan: Dict[str, Dict[str, Any]], k: int) -> float:
    """σ of one agent's schedule ``plan`` before update ``k``."""
    frac = min(k, plan["updates"]) / plan["updates"]
    return float(plan["start"] * (plan["end"] / plan["start"]) ** frac)


def set_sigma(model, sigma: float, agents: Optional[Sequence[str]] = None) -> None:
    """Set the action σ (all dimensions) of ``agents`` (default: every agent) to ``sigma``."""
    if not (sigma > 0 and np.isfinite(sigma)):
        raise ValueError(f"sigma must be a finite value > 0, got {sigma!r}")
    with th.no_grad():
        for agent in (model.agents if agents is None else agents):
            model.policy.policies[agent].log_std.fill_(float(np.log(sigma)))


class SigmaSchedule(Plugin):
    """Sets each scheduled agent's σ before every rollout (the rollout and its update use one σ)."""

    def __init__(self, plan: Dict[str, Dict[str, Any]]):
        self.plan = plan

    @classmethod
    def build(cls, model) -> Optional["SigmaSchedule"]:
        plan = sigma_plans(model.sigma_schedule, model.agents)
        model._sigma_plan = plan
        if not plan:
            return None
        kwargs = model.policy_kwargs or {}
        own = {a for a in plan if "log_std_init" in (kwargs.get("agent_kwargs") or {}).get(a, {})}
        if own or ("log_std_init" in kwargs and set(plan) == set(model.agents)):
            raise ValueError(f"sigma_schedule sets the σ of {sorted(own or plan)} from the first update on, so "
                             "their log_std_init would have no effect: give one of them")
        for agent in plan:
            policy = model.policy.policies[agent]
            if not hasattr(policy, "log_std"):
                raise ValueError("sigma_schedule needs agents with a state-independent Gaussian log-std (SB3's DiagGaussian), "
                                 f"{agent!r} has none")
            policy.log_std.requires_grad_(False)  # set by the schedule, not learned (Adam skips it)
        self = cls(plan)
        self.apply(model, model.n_updates_done)
        return self

    def apply(self, model, k: int) -> None:
        for agent, plan in self.plan.items():
            set_sigma(model, sigma_at(plan, k), [agent])

    def rollout_start(self, model, ro) -> None:
        self.apply(model, ro.k)


def store_sigma(model, schedule, policy_kwargs) -> None:
    model.sigma_schedule = check_sigma_schedule(schedule)
    check_against_log_std_init(model.sigma_schedule, policy_kwargs)


def model_sigma_at(model, k: int, agent: Optional[str] = None) -> Optional[float]:
    """The scheduled σ of ``agent`` before update ``k``; None where its σ is learned (no
    ``sigma_schedule``, or one that does not name it). ``agent`` may be left out when one schedule
    sets every agent's σ."""
    if agent is None:
        if model.sigma_schedule is not None and set(model.sigma_schedule) != set(SIGMA_SCHEDULE_KEYS):
            raise ValueError(f"sigma_schedule is per agent ({sorted(model.sigma_schedule)}): name the agent")
        plan = next(iter(model._sigma_plan.values()), None)
    else:
        if agent not in model.agents:
            raise ValueError(f"agent must be one of {list(model.agents)}, got {agent!r}")
        plan = model._sigma_plan.get(agent)
    return None if plan is None else sigma_at(plan, k)
