"""An action filter on the executed actions (``DualPPO(shield=...)``), beyond the paper.

None (default, the paper); True (the filter the env declares or is registered for its id — for
``SpaceManipulator-v0`` the clearance shield, :class:`sb3_dacmp.shield.ClearanceShield`); a dict
of that filter's keywords; a config ``{"class": "module.Class", "kwargs": {...}}``; or a filter
object (``agent``, ``state_key``, ``__call__(state, actions) -> (safe, acted)``). Every executed
action of the filter's agent (the agent's or the expert's) passes through it, and the filtered
action is what is stored and trained on (its log-probability recomputed, as for TESG's expert
actions; linear blending keeps training on the agent's own output). Saved with the model;
evaluation applies it too unless told not to.
"""

from __future__ import annotations

import numpy as np

from .options import import_path
from .plugins import Plugin


def is_action_filter(obj) -> bool:
    """An action filter: says which agent it filters (``agent``), at which info entry it reads the
    state (``state_key``), and maps ``(state, actions)`` to ``(safe_actions, acted)``."""
    return callable(obj) and isinstance(getattr(obj, "agent", None), str) and isinstance(getattr(obj, "state_key", None), str)


def make_shield(shield, env=None):
    """None, or the action filter that ``shield`` names: True (the one the env declares or its id is registered with,
    ``env_interface.env_defaults``), a config ``{"class": path, "kwargs":
    {...}}``, a dict of keywords for the registered one, or a filter object (:func:`is_action_filter`)."""
    if shield is None or shield is False:
        return None
    if is_action_filter(shield):
        return shield
    if shield is True or (isinstance(shield, dict) and "class" not in shield):
        from .env_interface import env_defaults

        config = env_defaults(env, "action_filter")
        if config is None:
            from ..experts.registry import env_id_of

            env_id = None if env is None else env_id_of(env)
            raise ValueError(f"shield={shield!r} builds the action filter the env declares (metadata['sb3_dacmp']"
                             f"['action_filter']); this env declares none and none is registered for {env_id!r} "
                             "(sb3_dacmp.experts.registry.register_default_action_filter): pass a filter object or "
                             "{'class': 'module.Class', 'kwargs': {...}}")
        config.setdefault("kwargs", {})
        if isinstance(shield, dict):
            config["kwargs"].update(shield)
        shield = config
    if isinstance(shield, dict):
        if not isinstance(shield.get("class"), str) or not set(shield) <= {"class", "kwargs"}:
            raise ValueError(f"shield config must be {{'class': 'module.Class', 'kwargs': {{...}}}}, got {shield!r}")
        built = import_path(shield["class"], "shield")(**dict(shield.get("kwargs", {})))
        if not is_action_filter(built):
            raise ValueError(f"shield class {shield['class']!r} does not make an action filter (agent, state_key, __call__)")
        return built
    raise ValueError("shield must be None, True, a dict of the registered filter's keywords, {'class': ..., 'kwargs': ...} "
                     f"or an action filter object (agent, state_key, __call__), got {shield!r}")


class Shield(Plugin):
    """Filters the executed actions of the filter's agent at the state its info entry gives.
    Reads ``model.shield`` at every rollout, so a filter set on a loaded model (fine-tuning with
    a shield, ``python -m sb3_dacmp.train --from-model M --shield``) acts from its next rollout."""

    @classmethod
    def build(cls, model):
        return cls()

    def rollout_start(self, model, ro) -> None:
        self.filter, self.acted = model.shield, 0

    def choose(self, model, ro) -> None:
        if self.filter is None:
            return
        agent = self.filter.agent
        space = model.action_space[agent]
        state = np.stack([np.asarray(info[self.filter.state_key], float) for info in model._expert_infos])
        safe, acted = self.filter(state, np.clip(ro.executed[agent], space.low, space.high))
        self.acted += int(acted.sum())
        if acted.any():
            ro.executed = {**ro.executed, agent: np.where(acted[:, None], safe, ro.executed[agent]).astype(np.float32)}

    def episodes_began(self, model, ro, done_idx, resets) -> None:
        reset = getattr(self.filter, "reset", None)
        if reset is not None:  # a stateful filter (the clearance shield's delay guard) forgets the finished episodes
            reset(done_idx)

    def rollout_end(self, model, ro) -> None:
        if self.filter is not None:
            ro.stats["shield_fraction"] = self.acted / (ro.n_steps * ro.n_envs)
            model.logger.record("rollout/shield_fraction", ro.stats["shield_fraction"])


def store_shield(model, shield) -> None:
    model.shield = make_shield(shield, model.env)
    if model.shield is not None and model.env is not None and model.shield.agent not in model.action_space.spaces:
        raise ValueError(f"shield filters the {model.shield.agent!r} agent's actions; this env's agents are "
                         f"{list(model.action_space.spaces)}")
