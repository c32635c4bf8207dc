"""Residual policy learning on a prior (``DualPPO(residual=...)``), beyond the paper.

An expert (an ExpertPolicy, a config ``{"class": ..., "kwargs": ...}`` or a class path) that the
agents it acts for learn a correction of (Silver et al. 2018, *Residual Policy Learning*;
Johannink et al. 2019, *Residual Reinforcement Learning for Robot Control*). On every step such an
agent's env action is ``clip(clip(a) + a_prior)`` — its own action ``a`` and the prior's each in
the action's bounds, the sum held to them as the env holds every action — while the agent is
trained on ``a`` (the prior is part of what it acts on). A new policy's mean is near 0, so it
starts as the prior. The prior is reset at every episode start, its in-flight state saved and
resumed with the run, and its config saved with the model: ``sb3_dacmp.evaluation.evaluate_model``
adds it again; ``predict`` refuses (it has no infos for the prior; ``model.policy.predict`` gives
the corrections, which ``model.residual_actions`` adds the prior to). Needs ``guidance="none"``
(the prior acts on every step already) and no hindsight relabelling (a relabelled goal would have
changed the prior's action); not with a ``shield``.
"""

from __future__ import annotations

import time
from typing import Any, Dict, Mapping, Optional, Sequence

import numpy as np

from ..experts.base import ExpertPolicy, make_expert
from .plugins import Plugin


def check_residual_args(residual, guidance, her_updates, relabeller, shield) -> Optional[str]:
    """The guidance mode a residual model runs with ("none"), after refusing what it cannot run with."""
    if residual is None:
        return guidance
    if guidance is not None and guidance != "none":
        raise ValueError(f"residual needs guidance='none' (its prior acts on every step), got guidance={guidance!r}")
    if her_updates > 0 and relabeller is not None:
        raise ValueError("residual needs her_updates=0 or relabeller=None: a relabelled goal would have changed the "
                         f"prior's action, got her_updates={her_updates}")
    if shield is not None and shield is not False:
        raise ValueError("residual with a shield is not supported: the shield would filter the correction, not the "
                         "executed sum; give one of them")
    return "none"


def residual_actions(model, actions: Dict[str, np.ndarray], infos: Sequence[Mapping[str, Any]],
                     prior: Optional[ExpertPolicy] = None) -> Dict[str, np.ndarray]:
    """The env actions of a residual model: for each agent the prior acts for, ``clip(clip(a) +
    a_prior)`` in its action bounds, ``a_prior`` from ``prior.act(infos)`` (default: the model's own
    prior, ``residual_expert``, as in training); the other agents' actions as given. ``actions`` is
    ``{agent: (n_envs, dim)}``; the caller resets ``prior`` at each episode start
    (``prior.reset(i, reset_info)``), as training does."""
    prior = model.residual_expert if prior is None else prior
    if prior is None:
        raise ValueError("this model has no residual prior (DualPPO(residual=...))")
    proposal = prior.act(infos)
    out = dict(actions)
    for a, base in proposal.items():
        space = model.action_space[a]
        own = np.clip(np.asarray(actions[a], np.float32), space.low, space.high)
        out[a] = np.clip(own + np.asarray(base, np.float32).reshape(own.shape), space.low, space.high).astype(np.float32)
    return out


class Residual(Plugin):
    """Adds the prior's action to the agents' on every step; resets the prior at episode starts."""

    @classmethod
    def build(cls, model) -> Optional["Residual"]:
        model.residual_expert = None
        if getattr(model, "residual_config", None) is None:
            return None
        inst = getattr(model, "_residual_instance", None)
        model.residual_expert = inst if inst is not None and inst.n_envs == model.n_envs else make_expert(model.residual_config, model.n_envs)
        unknown = [a for a in model.residual_expert.agents if a not in model.agents]
        if unknown:
            raise ValueError(f"the residual's prior acts for {unknown}, which the env's action space does not have")
        return cls()

    def rollout_start(self, model, ro) -> None:
        if ro.fresh:
            for i in range(model.n_envs):
                model.residual_expert.reset(i, model._expert_infos[i])

    def send(self, model, ro) -> None:
        t3 = time.perf_counter()
        ro.sent = residual_actions(model, ro.executed, model._expert_infos)
        ro.timer["residual"] = ro.timer.get("residual", 0.0) + time.perf_counter() - t3

    def episodes_began(self, model, ro, idx, resets) -> None:
        for i in idx:
            model.residual_expert.reset(int(i), resets[i])


def store_residual(model, residual, guidance, shield) -> Optional[str]:
    """Keep the residual prior's config (or instance); the guidance mode it leaves."""
    guidance = check_residual_args(residual, guidance, model.her_updates, model._relabeller_arg, shield)
    model._residual_instance = residual if isinstance(residual, ExpertPolicy) else None
    model.residual_config = residual.to_config() if isinstance(residual, ExpertPolicy) else residual
    return guidance
