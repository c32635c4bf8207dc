"""Imitation terms of the actors' loss, beyond the paper: behaviour cloning on TESG's expert
steps (``bc_coef``) and DAPG's demonstration term on a fixed set (``demonstrations``,
``demo_coef``, ``demo_decay``).

``bc_coef``: 0 (default, the paper) or a weight > 0 — one number for every guided agent, or
``{agent: weight}`` — under TESG only: each gradient step adds ``bc_coef * Σ_expert ||μ(s) -
a_expert||² / B`` to the agent's loss, the sum over the minibatch's (B samples) steps on which the
expert's action was executed, μ the actor's mean (its σ is left to PPO): the behaviour-cloning
loss Nair et al. (2018, *Overcoming Exploration in RL with Demonstrations*) add to DDPG's actor, in
DAPG's normalisation (Rajeswaran et al. 2018): the expert's steps weigh in as their share of the
data. PPO alone trains on those steps through their advantage, so an expert whose plans the critic
cannot yet value teaches little; this term copies them outright while guidance runs (relabelled
episodes excluded: their goal is not the expert's). Logged as ``train/<agent>/bc_loss`` (mean
squared distance on the expert's steps) and ``train/<agent>/bc_term``. Kept although its one A/B
lost (the optimiser-teacher run, research log): distilling a teacher is what the learning issue's
next step needs, and the term costs nothing when off.

``demonstrations``: ``{"observations": {agent: (N, obs_dim)} for every agent, "actions": {agent:
(N, act_dim)}}`` or its ``.npz`` (:mod:`.demonstrations` collects one); normalised as the policy's
own observations when the term is computed; not written into the model's zip (its SHA-256 digest
is, and a loaded model refuses another set). ``demo_coef``: 0 or a weight > 0 (one number or
``{agent: weight}``) of DAPG's term: each gradient step adds ``demo_coef * demo_decay**k * mean
||μ(s_d) - a_d||²`` over as many demonstration pairs as the minibatch has samples, drawn at random
(NumPy's global generator, saved and resumed with the run), k the completed updates; on every
update, whatever the guidance. ``demo_decay`` in (0, 1] (DAPG: 0.95–0.99). Logged as
``train/<agent>/demo_loss`` and ``train/<agent>/demo_weight``.
"""

from __future__ import annotations

import os
from typing import Any, Dict, List, Mapping, Optional, Sequence, Union

import numpy as np
import torch as th

from .plugins import Plugin


def check_bc_coef(bc_coef, label: str = "bc_coef") -> Union[float, Dict[str, float]]:
    """``bc_coef`` (or ``demo_coef``) as given, checked: a number >= 0 or ``{agent: number >= 0}``."""
    def one(name, v):
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v) or v < 0:
            raise ValueError(f"{name} must be a finite number >= 0 (0 disables the imitation term), got {v!r}")
        return float(v)

    if isinstance(bc_coef, Mapping):
        if not all(isinstance(a, str) for a in bc_coef):
            raise ValueError(f"{label}'s keys must be agent names, got {list(bc_coef)!r}")
        return {a: one(f"{label}[{a!r}]", v) for a, v in bc_coef.items()}
    return one(label, bc_coef)


def check_demo_decay(demo_decay) -> float:
    if isinstance(demo_decay, bool) or not isinstance(demo_decay, (int, float, np.integer, np.floating)) or not 0 < demo_decay <= 1:
        raise ValueError(f"demo_decay must be a number in (0, 1] (the demonstration weight's factor per update), got {demo_decay!r}")
    return float(demo_decay)


def weights_by_agent(model, name: str, weight, default_agents: Sequence[str]) -> Dict[str, float]:
    """A weight given as one number (for ``default_agents``) or ``{agent: number}``, as
    ``{agent: weight > 0}``; agents the env lacks are refused."""
    if isinstance(weight, dict):
        unknown = [a for a in weight if a not in model.agents]
        if unknown:
            raise ValueError(f"{name} names agents {unknown}; this env's agents are {list(model.agents)}")
        return {a: v for a, v in weight.items() if v > 0}
    return {a: weight for a in default_agents} if weight > 0 else {}


def wants_demos(model) -> bool:
    coef = getattr(model, "demo_coef", 0.0)
    return any(v > 0 for v in coef.values()) if isinstance(coef, dict) else coef > 0


class BehaviourCloning(Plugin):
    """The BC term on the rollout's expert-executed steps."""

    def __init__(self):
        self.coef = 0.0

    @classmethod
    def build(cls, model) -> Optional["BehaviourCloning"]:
        """``model._bc = {agent: coefficient > 0}``, checked against the agents and the guidance."""
        bc = getattr(model, "bc_coef", 0.0)  # a model saved before the option loads without it
        guided = tuple(model.guidance.agents or (model.expert.agents if model.expert is not None else model.agents))
        chosen = weights_by_agent(model, "bc_coef", bc, guided)
        if chosen and model.guidance_mode != "tesg":
            raise ValueError(f"bc_coef imitates the actions the expert executed, which only TESG switching stores (guidance='tesg'); "
                             f"guidance is {model.guidance_mode!r}: set bc_coef=0")
        unguided = [a for a in chosen if a not in guided]
        if unguided:
            raise ValueError(f"bc_coef names {unguided}, for which the expert does not act (guided agents: {list(guided)})")
        model._bc = chosen
        return cls() if chosen else None

    def rollout_start(self, model, ro) -> None:
        model._expert_steps = np.zeros((ro.n_steps, ro.n_envs), bool) if ro.guided else None

    def executed(self, model, ro) -> None:
        if model._expert_steps is not None:
            model._expert_steps[ro.t] = ro.share > 0  # TESG: 1 where the expert's action was executed

    def before_buffer(self, model, agent: str) -> None:
        model.timings.pop(f"bc_loss_{agent}", None)
        self.coef = model._bc.get(agent, 0.0) if model._expert_steps is not None else 0.0
        self.losses: List[float] = []
        self.terms: List[float] = []
        if self.coef:  # the term needs the order of the shuffle SB3's get() draws next
            buf = model.rollout_buffer[agent]
            state = np.random.get_state()
            self.order = np.random.permutation(buf.buffer_size * buf.n_envs)
            np.random.set_state(state)

    def agent_batch(self, model, agent: str, batch) -> None:
        """The term's samples: the real rollout's expert-executed steps (never relabelled ones: the
        expert acted for another goal), flattened as SB3's buffer flattens (env-major) and in the
        order of the shuffle."""
        self.mask = None
        if not self.coef:
            return
        buf, order = model.rollout_buffer[agent], self.order
        flat = model._expert_steps.swapaxes(0, 1).reshape(-1)[order]
        if not np.array_equal(buf.actions[order], batch.data["actions"][: len(order)].cpu().numpy()):
            raise RuntimeError("the rollout buffer's samples are not in the order bc_coef expects (SB3's RolloutBuffer.get changed?)")
        mask = th.as_tensor(flat, device=model.device)
        extra = len(batch.data["actions"]) - batch.real
        if extra:
            mask = th.cat([mask, th.zeros(extra, dtype=th.bool, device=model.device)])
        self.mask = mask

    def loss(self, model, agent: str, batch, idx, data):
        if self.mask is None:
            return None
        mask = self.mask[idx]
        if not bool(mask.any()):
            return None
        with model._autocast():  # squared distance of the actor's mean to the expert's action
            mean = model.policy.policies[agent].get_distribution(data.observations[mask]).distribution.mean
        sq = ((mean.float() - data.actions[mask]) ** 2).sum(dim=-1)
        term = sq.sum() / len(idx)  # per minibatch sample, as the expert's share of the batch
        self.losses.append(sq.mean().item())
        self.terms.append(term.item())
        return self.coef * term

    def agent_end(self, model, agent: str, prefix: str) -> None:
        if self.losses:  # the mean squared distance on the expert's steps, and the term the loss carried
            model.timings[f"bc_loss_{agent}"] = float(np.mean(self.losses))
            model.logger.record(f"{prefix}/bc_loss", model.timings[f"bc_loss_{agent}"])
            model.logger.record(f"{prefix}/bc_term", float(np.mean(self.terms)))


def resolve_demonstrations(model) -> Optional[Dict[str, Any]]:
    """``{"observations": {agent: tensor} for every agent, "actions": {agent: (tensor, demo_coef)}}``
    for the agents with a demonstration weight, or None where the model has none; checks the set
    against the env's spaces and, for a loaded model, against the digest of the set it was
    trained with."""
    from .demonstrations import check_demonstrations, digest, load_demonstrations

    coef = getattr(model, "demo_coef", 0.0)  # a model saved before the option loads without it
    demos = getattr(model, "demonstrations", None)
    if isinstance(demos, (str, os.PathLike)):
        demos = load_demonstrations(demos)
    if demos is None:
        weights_by_agent(model, "demo_coef", coef, ())  # names only this env's agents
        if wants_demos(model) and getattr(model, "_demo_digest", None) is None:
            raise ValueError("demo_coef > 0 needs demonstrations: DualPPO(..., demonstrations={agent: {'observations', "
                             "'actions'}} or a .npz path; sb3_dacmp.dual_ppo.demonstrations.collect_demonstrations makes one)")
        return None  # a loaded model predicts without them; learn() asks for them
    demos = check_demonstrations(demos, model.observation_space.spaces, model.action_space.spaces)
    chosen = weights_by_agent(model, "demo_coef", coef, tuple(demos["actions"]))
    missing = [a for a in chosen if a not in demos["actions"]]
    if missing:
        raise ValueError(f"demo_coef weighs {missing}, for which the demonstrations hold no actions (they hold {sorted(demos['actions'])})")
    saved = getattr(model, "_demo_digest", None)
    got = digest(demos)
    if saved is not None and saved != got:
        raise ValueError("these demonstrations are not the set this model was trained with (their digest differs); "
                         "pass the run's own set, e.g. runs/NAME/demonstrations.npz")
    model._demo_digest = got
    model.demonstrations = None  # not pickled into the model's zip: its digest is
    return {"observations": {a: th.as_tensor(x, device=model.device) for a, x in demos["observations"].items()},
            "actions": {a: (th.as_tensor(demos["actions"][a], device=model.device), chosen[a]) for a in chosen}}


class DemonstrationTerm(Plugin):
    """DAPG's term: the actor's mean against a minibatch of demonstrations."""

    @classmethod
    def build(cls, model) -> Optional["DemonstrationTerm"]:
        model._demos = resolve_demonstrations(model)
        return None if model._demos is None else cls()

    def before_buffer(self, model, agent: str) -> None:
        model.timings.pop(f"demo_loss_{agent}", None)
        self.set = model._demos["actions"].get(agent)  # (actions, demo_coef) where this agent imitates
        self.weight = self.set[1] * model.demo_decay ** model.n_updates_done if self.set is not None else 0.0
        self.losses: List[float] = []

    def loss(self, model, agent: str, batch, idx, data):
        if self.set is None:
            return None
        pick = th.as_tensor(np.random.randint(0, len(self.set[0]), size=len(idx)), device=model.device)
        # the network's input as in a rollout: normalised with the current statistics, and the
        # joint observation where this agent has a central critic
        demo_in = model.policy.agent_obs({a: x[pick] for a, x in model._demos["observations"].items()})[agent]
        with model._autocast():
            mean = model.policy.policies[agent].get_distribution(demo_in).distribution.mean
        demo_loss = ((mean.float() - self.set[0][pick]) ** 2).sum(dim=-1).mean()
        self.losses.append(demo_loss.item())
        return self.weight * demo_loss

    def agent_end(self, model, agent: str, prefix: str) -> None:
        if self.losses:  # the mean squared distance to the demonstrations, and the weight of this update
            model.timings[f"demo_loss_{agent}"] = float(np.mean(self.losses))
            model.logger.record(f"{prefix}/demo_loss", model.timings[f"demo_loss_{agent}"])
            model.timings[f"demo_weight_{agent}"] = self.weight
            model.logger.record(f"{prefix}/demo_weight", self.weight)


def store_imitation(model, bc_coef, demonstrations, demo_coef, demo_decay) -> None:
    model.bc_coef = check_bc_coef(bc_coef)  # resolved per agent when the plug-in is built
    model.demo_coef = check_bc_coef(demo_coef, "demo_coef")
    model.demo_decay = check_demo_decay(demo_decay)
    model.demonstrations = demonstrations  # checked against the env's spaces when the plug-in is built
    model._demo_digest = None
