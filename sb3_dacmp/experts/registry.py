"""Defaults by environment id, for envs that do not declare their own.

An env tells DualPPO what to use where the caller gives nothing through its
``metadata["sb3_dacmp"]`` (``{"expert": ..., "action_filter": ..., "net_arch": ...}``; the
spacecraft envs declare the paper's prior, the clearance shield and the paper's networks there,
``envs.space_manipulator.env.ALGORITHM_DEFAULTS``). For an env one cannot edit, register them by
its id here; an env's own declaration comes first:

* the expert TESG executes (an expert config ``{"class": "module.attr", "kwargs": {...}}``, as
  ``make_expert`` takes; ``register_default_expert``),
* the action filter ``shield=True`` means (a config of the same form naming a class whose
  instances have ``agent``, ``state_key`` and ``__call__(state, actions) -> (safe, acted)``;
  ``register_default_action_filter``),
* each agent's hidden layers when ``policy_kwargs`` names none (``register_default_net_arch``);
  DualPPO writes them into the model's ``policy_kwargs``, so a saved model keeps its sizes.

The entries are data (class paths as strings): reading them imports nothing.
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional

_DEFAULTS: Dict[str, Dict[str, Any]] = {}
_ACTION_FILTERS: Dict[str, Dict[str, Any]] = {}
_NET_ARCH: Dict[str, Dict[str, List[int]]] = {}


def _key(env_id: Optional[str]) -> Optional[str]:
    return None if env_id is None else env_id.split(":")[-1]  # "envs:SpaceManipulator-v0" names the same env


def _check_config(config, what: str) -> Dict[str, Any]:
    if not isinstance(config, dict) or not isinstance(config.get("class"), str) or not set(config) <= {"class", "kwargs"}:
        raise ValueError(f"{what} must be a dict with a 'class' path (and optional 'kwargs'), got {config!r}")
    if not isinstance(config.get("kwargs", {}), dict):
        raise ValueError(f"{what}['kwargs'] must be a dict, got {config['kwargs']!r}")
    return {"class": config["class"], "kwargs": dict(config.get("kwargs", {}))}


def _check_env_id(env_id) -> None:
    if not isinstance(env_id, str) or not env_id:
        raise ValueError(f"env_id must be a non-empty string, got {env_id!r}")


def register_default_action_filter(env_id: str, config: Dict[str, Any]) -> None:
    """Make ``config`` the action filter ``DualPPO(shield=True)`` builds for envs of ``env_id``."""
    _check_env_id(env_id)
    _ACTION_FILTERS[env_id] = _check_config(config, "config")


def _config_copy(table: Dict[str, Dict[str, Any]], env_id: Optional[str]) -> Optional[Dict[str, Any]]:
    cfg = table.get(_key(env_id))
    return None if cfg is None else {"class": cfg["class"], "kwargs": dict(cfg["kwargs"])}


def default_action_filter(env_id: Optional[str]) -> Optional[Dict[str, Any]]:
    """The registered action-filter config for ``env_id`` (a copy), or None."""
    return _config_copy(_ACTION_FILTERS, env_id)


def register_default_net_arch(env_id: str, net_arch: Dict[str, List[int]]) -> None:
    """Make ``net_arch`` (agent name -> hidden layer sizes) the networks DualPPO builds for the
    agents of envs of ``env_id`` that ``policy_kwargs`` gives no size."""
    _check_env_id(env_id)
    if not isinstance(net_arch, dict) or not all(
            isinstance(a, str) and isinstance(v, (list, tuple)) and v and all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in v)
            for a, v in net_arch.items()):
        raise ValueError(f"net_arch must map agent names to non-empty lists of positive layer sizes, got {net_arch!r}")
    _NET_ARCH[env_id] = {a: list(v) for a, v in net_arch.items()}


def default_net_arch(env_id: Optional[str]) -> Optional[Dict[str, List[int]]]:
    """The registered hidden layers per agent for ``env_id`` (a copy), or None."""
    arch = _NET_ARCH.get(_key(env_id))
    return None if arch is None else {a: list(v) for a, v in arch.items()}


def register_default_expert(env_id: str, config: Dict[str, Any]) -> None:
    """Make ``config`` the expert DualPPO uses for envs of ``env_id`` when none is given."""
    _check_env_id(env_id)
    _DEFAULTS[env_id] = _check_config(config, "config")


def default_expert(env_id: Optional[str]) -> Optional[Dict[str, Any]]:
    """The registered expert config for ``env_id`` (a copy), or None."""
    return _config_copy(_DEFAULTS, env_id)


def env_id_of(env) -> Optional[str]:
    """The Gymnasium id of a (vector) env: its spec's id, or an ``env_id`` attribute."""
    for attr in ("spec", "env_id"):
        try:
            value = env.get_attr(attr)[0] if hasattr(env, "get_attr") else getattr(env, attr)
        except (AttributeError, IndexError):
            continue
        value = getattr(value, "id", value)
        if isinstance(value, str):
            return value
    return None
