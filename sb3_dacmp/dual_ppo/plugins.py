"""How DualPPO's features act on its PPO loop: a small hook protocol.

:class:`sb3_dacmp.DualPPO` itself is the N-agent PPO loop — a rollout of ``n_steps`` per env,
each agent's GAE on its own reward, each agent's clipped-objective update, save / load / exact
resume. Everything else is a :class:`Plugin` the model builds from its keywords when it sets up
(``model.plugins``, in the order of ``dual_ppo.PLUGINS``) and calls at fixed points, each hook
with the model ``m`` first:

- ``rollout_start(m, ro)``: prepare the rollout (``ro.k`` completed updates): plan, reset, arrays.
- ``choose(m, ro)``: replace ``ro.executed`` — what the env executes and the buffer stores (TESG's
  expert actions, the shield) — and set ``ro.share`` (the expert's share per env) or
  ``ro.store_own`` (train on the agents' own output, as linear blending does); the core then
  recomputes the stored actions' log-probabilities where they are not the agents' own.
- ``executed(m, ro)``: read the step's executed actions (imitation records the expert's steps).
- ``send(m, ro)``: replace ``ro.sent``, what the env receives beyond what is stored (residual: the
  prior's action added to the agents').
- ``stepped(m, ro)``: after ``env.step`` (``ro.infos``, ``ro.dones``): record (relabelling).
- ``rewards(m, ro)``: change ``ro.rewards`` in place (a cost's price) or watch them.
- ``episodes_began(m, ro, idx, resets)``: the envs ``idx`` began new episodes from ``resets``.
- ``rollout_end(m, ro)``: after GAE: derived samples (relabelling), dual steps (costs), statistics
  into ``ro.stats``.
- ``before_buffer(m, agent)``: before the agent's buffer is drawn (and shuffled).
- ``agent_batch(m, agent, batch)``: change the agent's training data (:class:`AgentBatch`): extra
  samples, masks, the minibatch size.
- ``loss(m, agent, batch, idx, data)``: an extra term of the minibatch loss (returned, weighted), or None.
- ``agent_end(m, agent, prefix)``: log under ``prefix`` (``train/<agent>``).

A plug-in keeps what a run must carry across save / load on the model, under the attribute name
it always had (``lagrange_multipliers``, ``reward_rms``, ``_guidance_rng``, ...): models saved
before this structure load unchanged. Where a new feature goes: one module with one
:class:`Plugin` subclass and a ``build(model)`` that returns it or None, and a place in
``dual_ppo.PLUGINS``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

import numpy as np


@dataclass
class Rollout:
    """One rollout as the hooks see it; the step fields hold the current step's values."""

    k: int  # completed updates
    n_steps: int  # steps per env in this rollout
    n_envs: int
    t: int = 0  # the step being taken (0-based)
    fresh: bool = False  # the episodes just began (the env was reset before this rollout)
    guided: bool = False  # guidance acts in this rollout (set by the guidance plug-in)
    obs_t: Any = None  # the agents' network inputs
    actions: Dict[str, np.ndarray] = field(default_factory=dict)  # the agents' own actions
    executed: Dict[str, np.ndarray] = field(default_factory=dict)
    share: Optional[np.ndarray] = None  # the expert's share of each env's executed action
    shares: List[float] = field(default_factory=list)  # its mean over the envs, step by step
    store_own: bool = False  # train on the agents' own actions, not the executed ones
    sent: Dict[str, np.ndarray] = field(default_factory=dict)
    infos: List[Dict[str, Any]] = field(default_factory=list)
    dones: Optional[np.ndarray] = None
    raw: Any = None  # the step's raw observations
    rewards: Dict[str, np.ndarray] = field(default_factory=dict)
    scales: Dict[str, float] = field(default_factory=dict)  # each agent's reward divisor (rollout_end)
    penalties: Optional[Dict[str, np.ndarray]] = None  # (n_steps, n_envs) a cost's price per agent (costs)
    timer: Dict[str, float] = field(default_factory=dict)
    stats: Dict[str, Any] = field(default_factory=dict)  # into rollout_stats


@dataclass
class AgentBatch:
    """One agent's training data for an update: ``data`` (the flattened, shuffled buffer as SB3's
    ``RolloutBufferSamples`` fields, plus any extra samples), ``real`` (how many rows are the
    rollout's own) and the minibatch size ``size``."""

    data: Dict[str, Any]
    real: int
    size: int


class Plugin:
    """A feature of DualPPO beyond the PPO loop; every hook is optional (see the module docstring)."""

    def rollout_start(self, model, ro: Rollout) -> None: ...

    def choose(self, model, ro: Rollout) -> None: ...

    def executed(self, model, ro: Rollout) -> None: ...

    def send(self, model, ro: Rollout) -> None: ...

    def stepped(self, model, ro: Rollout) -> None: ...

    def rewards(self, model, ro: Rollout) -> None: ...

    def episodes_began(self, model, ro: Rollout, idx: np.ndarray, resets) -> None: ...

    def rollout_end(self, model, ro: Rollout) -> None: ...

    def before_buffer(self, model, agent: str) -> None: ...

    def agent_batch(self, model, agent: str, batch: AgentBatch) -> None: ...

    def loss(self, model, agent: str, batch: AgentBatch, idx, data):
        return None

    def agent_end(self, model, agent: str, prefix: str) -> None: ...


#: the hooks a plug-in may define; the core calls only those a plug-in's class overrides
HOOKS = ("rollout_start", "choose", "executed", "send", "stepped", "rewards", "episodes_began", "rollout_end",
         "before_buffer", "agent_batch", "loss", "agent_end")


def hooked(plugins, hook: str) -> list:
    """The plug-ins whose class defines ``hook`` (the base class's no-op does not count)."""
    base = getattr(Plugin, hook)
    return [p for p in plugins if getattr(type(p), hook) is not base]
