"""What DualPPO reads from its env and refuses of it: the task's own vector env below generic
wrappers, the options a model depends on beyond its spaces, the episode statistics, the network
sizes the env declares (``env_defaults``), and wrappers whose effect DualPPO would bypass."""

from __future__ import annotations

import copy
import inspect
import warnings
from typing import Any, Dict, Mapping, Optional

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, unwrap_vec_normalize

from .options import _defines, mean_episode_fields


def base_env(env) -> VecEnv:
    """The task's own vector env, found by interface: the outermost layer whose class defines
    ``get_state`` and ``set_state`` (the task's resumable state: ``SpaceManipulatorVecEnv``, or
    a view over it such as ``envs.wrappers.AgentView``), else the innermost vector env; its
    ``reset_infos`` are the task's. Generic wrappers (SB3's VecMonitor, VecNormalize, a
    user's) between it and the algorithm pass the actions and infos on."""
    layer = env
    while isinstance(layer, VecEnvWrapper) and not (_defines(layer, "get_state") and _defines(layer, "set_state")):
        layer = layer.venv
    return layer


DEFAULT_KINDS = ("expert", "action_filter", "net_arch")


def env_defaults(env, kind: str) -> Optional[Dict[str, Any]]:
    """What the env declares DualPPO should use where the caller gives nothing: its
    ``metadata["sb3_dacmp"][kind]`` — ``"expert"`` (TESG's prior, a ``make_expert`` config),
    ``"action_filter"`` (what ``shield=True`` builds, the same form) or ``"net_arch"`` (each
    agent's hidden layers) — read from the task's env below generic wrappers, or else from a
    vector env's first env; for an env that declares nothing (one a user cannot edit), what
    :mod:`sb3_dacmp.experts.registry` holds for its id. A copy, or None."""
    if kind not in DEFAULT_KINDS:
        raise ValueError(f"kind must be one of {DEFAULT_KINDS}, got {kind!r}")
    if env is None:
        return None
    declared = None
    for source in (lambda: getattr(base_env(env), "metadata", None), lambda: env.get_attr("metadata", [0])[0]):
        try:
            meta = source()
        except (AttributeError, IndexError, TypeError):
            continue
        if isinstance(meta, Mapping) and isinstance(meta.get("sb3_dacmp"), Mapping):
            declared = meta["sb3_dacmp"]
            break
    if declared is not None:
        value = declared.get(kind)
        return None if value is None else copy.deepcopy(dict(value))
    from ..experts import registry

    return getattr(registry, f"default_{kind}")(registry.env_id_of(env))


def read_env_options(env) -> Optional[Dict[str, Any]]:
    """The training env's ``model_options`` (the options a model depends on that its spaces do
    not show, e.g. ``SpaceManipulator-v0``'s ``goal_choice``), or None where the env has none."""
    if env is None:
        return None
    base = base_env(env)
    options = getattr(base, "model_options", None)
    if options is None and hasattr(base, "get_attr"):  # a DummyVecEnv / SubprocVecEnv of Gymnasium envs
        try:
            options = base.get_attr("model_options", [0])[0]
        except AttributeError:
            options = None
    return dict(options) if isinstance(options, Mapping) else None


def aggregate_episodes(env):
    """The env's ``aggregate_metrics(episodes) -> {name: value}`` over its ``info["episode_metrics"]``
    records, or :func:`mean_episode_fields` for an env that defines none."""
    try:
        fn = env.get_attr("aggregate_metrics", indices=[0])[0]
    except AttributeError:
        fn = None
    return fn if callable(fn) else mean_episode_fields


def check_env(env) -> None:
    """Refuse wrappers whose effect DualPPO would silently bypass."""
    vn = unwrap_vec_normalize(env) if env is not None else None
    if vn is not None and vn.norm_reward:
        raise ValueError(
            "DualPPO trains each agent on its own reward from info['rewards'], so VecNormalize(norm_reward=True) "
            "would have no effect; use VecNormalize(norm_reward=False) (each agent's critic fits its own reward scale)")


def check_scalar_reward(env_rewards, infos) -> None:
    """The env's scalar reward should be the sum of the agents' rewards (as ``SpaceManipulator-v0``
    returns it). If it is not, something — typically a reward wrapper — changed it, and that
    change has no effect here: DualPPO trains on ``info["rewards"]``."""
    try:
        total = np.array([sum(info["rewards"].values()) for info in infos], dtype=np.float64)
    except (KeyError, AttributeError, TypeError):
        raise ValueError("DualPPO needs each agent's reward in info['rewards'] = {agent: float}; the env's infos lack it") from None
    if not np.allclose(np.asarray(env_rewards, np.float64), total, rtol=1e-4, atol=1e-4):
        warnings.warn("the env's scalar reward differs from the sum of info['rewards'] (a reward wrapper?): DualPPO "
                      "trains each agent on its own info['rewards'][agent], so a change to the scalar reward has no effect")


def fill_net_arch(model) -> None:
    """Each agent's hidden layers into ``policy_kwargs["agent_kwargs"]`` where ``policy_kwargs``
    gives none, so that a saved model holds its sizes: those of a model saved before this (read
    from its parameters), else those the env declares
    (:func:`env_defaults`); an agent neither names keeps the policy's default."""
    saved = model.__dict__.pop("_saved_net_arch", None)
    kw = dict(model.policy_kwargs or {})
    if kw.get("net_arch") is not None or "agent_kwargs" not in inspect.signature(model.policy_class.__init__).parameters:
        return
    agent_kwargs = {a: dict(v) for a, v in (kw.get("agent_kwargs") or {}).items()}
    missing = [a for a in model.action_space.spaces if "net_arch" not in agent_kwargs.get(a, {})]
    if not missing:
        return
    source = saved
    if not source and model.env is not None:
        source = env_defaults(model.env, "net_arch")
    found = [a for a in missing if a in (source or {})]
    if not found:
        return
    for agent in found:
        agent_kwargs.setdefault(agent, {})["net_arch"] = copy.deepcopy(source[agent])
    kw["agent_kwargs"] = agent_kwargs
    model.policy_kwargs = kw
