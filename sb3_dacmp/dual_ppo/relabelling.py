"""Hindsight relabelling (paper, section 3.3.3: HER for the first ``her_updates`` updates).

Each finished episode whose final pose the relabeller accepts is added once more to its agent's
training data with that pose as the goal (``buffers.py`` records and recomputes them). The
relabeller: ``"auto"`` (the env's ``relabeller`` attribute, if it has one), None, or an object
with ``agent``, ``info_keys`` and ``relabel(obs, infos) -> (obs', rewards') | None``
(:class:`envs.space_manipulator.relabel.HindsightRelabeller`). ``her_minibatches``: ``"fixed"``
(default: as many minibatches per epoch as without them, C / batch_size, each larger, so K stays
the paper's 90, as the predecessor counted relabelled transitions into C) or ``"extra"``
(minibatches of ``batch_size`` over C plus the relabelled samples; the default before the A/B in
``benchmarks/results/ab_her_fixed.txt`` found no difference in learning).
"""

from __future__ import annotations

import time
from typing import Optional

import torch as th
from stable_baselines3.common.vec_env import unwrap_vec_normalize

from .buffers import HindsightRecorder, hindsight_samples
from .plugins import Plugin


def make_relabeller(model):
    """The relabeller ``model._relabeller_arg`` names, checked against the model's agents and env."""
    arg = model._relabeller_arg
    if arg != "auto":
        rel = arg
    elif model.env is None:
        return None
    else:
        try:
            rel = model.env.get_attr("relabeller", indices=[0])[0]
        except AttributeError:
            rel = None
    if rel is not None and rel.agent not in model.agents:
        raise ValueError(f"the relabeller acts for agent {rel.agent!r}, which the env does not have")
    vn = unwrap_vec_normalize(model.env) if model.env is not None else None
    if rel is not None and vn is not None and vn.norm_obs and model.her_updates > 0:
        raise ValueError(
            "hindsight relabelling needs raw observations, which VecNormalize(norm_obs=True) hides; use "
            "VecNormalize(norm_obs=False) (DualAgentPolicy normalises each agent's observations itself), "
            "or turn relabelling off with relabeller=None or her_updates=0")
    return rel


class Relabelling(Plugin):
    """Records the rollout for the relabeller and adds the relabelled episodes to its agent's data."""

    @classmethod
    def build(cls, model) -> Optional["Relabelling"]:
        model.relabeller = make_relabeller(model)
        model._her_data = None
        return cls() if model.her_updates > 0 else None

    def rollout_start(self, model, ro) -> None:
        self.record = None
        model._her_data = None
        if model.relabeller is None or ro.k >= model.her_updates:
            return
        agent = model.relabeller.agent
        central = agent in getattr(model.policy, "central_agents", ())  # its critic reads the others' observations too
        others = {a: model.observation_space[a].shape[0] for a in model.agents if a != agent} if central else None
        self.record = HindsightRecorder(model.relabeller, ro.n_steps, model.n_envs, model.observation_space[agent].shape[0], others)

    def stepped(self, model, ro) -> None:
        if self.record is not None:
            self.record.record(ro.t, ro.raw, model._last_episode_starts, ro.infos, ro.dones)

    def rollout_end(self, model, ro) -> None:
        if self.record is None:
            return
        t4 = time.perf_counter()
        agent = model.relabeller.agent
        penalties = ro.penalties  # a cost's price, paid by the relabelled episodes too
        replays = self.record.relabelled_episodes(model.rollout_buffer[agent].actions,
                                                  reward_offset=None if penalties is None else -penalties[agent])
        model._her_data = hindsight_samples(replays, model.policy, agent, model.gamma, model.gae_lambda, model.device,
                                            reward_scale=ro.scales[agent])
        ro.timer["relabel"] = time.perf_counter() - t4
        her = model._her_data or {"episodes": 0, "actions": ()}
        ro.stats["her_episodes"] = her["episodes"]
        model.logger.record("her/episodes", her["episodes"])
        model.logger.record("her/transitions", len(her["actions"]))

    def agent_batch(self, model, agent: str, batch) -> None:
        extra = model._her_data if model.relabeller is not None and agent == model.relabeller.agent else None
        if extra is None:
            return
        batch.data = {key: th.cat([v, extra[key]]) for key, v in batch.data.items()}
        if model.her_minibatches == "fixed":  # as many minibatches per epoch as without relabelling
            buf = model.rollout_buffer[agent]
            n_mini = -(-buf.buffer_size * buf.n_envs // model.batch_size)
            batch.size = -(-len(batch.data["actions"]) // n_mini)


def store_relabelling(model, her_updates, relabeller, her_minibatches) -> None:
    from ..checks import check_int

    model.her_updates = check_int("her_updates", her_updates, minimum=0, note="0 disables relabelling")
    if not (relabeller is None or relabeller == "auto" or hasattr(relabeller, "relabel")):
        raise ValueError(f"relabeller must be 'auto', None or an object with a relabel() method, got {relabeller!r}")
    model._relabeller_arg = relabeller
    if her_minibatches not in ("extra", "fixed"):
        raise ValueError(f"her_minibatches must be 'extra' or 'fixed', got {her_minibatches!r}")
    model.her_minibatches = her_minibatches
