"""Default experts by environment id, so that ``DualPPO("DualAgentPolicy", env)`` guides with
the paper's prior on the project's env without the algorithm importing any env.

An entry is an expert config (``{"class": "module.attr", "kwargs": {...}}``, as
``make_expert`` takes). ``register_default_expert`` adds one for a user's own env.
"""

from __future__ import annotations

from typing import Any, Dict, Optional

_DEFAULTS: Dict[str, Dict[str, Any]] = {
    # The paper's prior (section 3.3): RRT* in joint space for the arm, the attitude PID for the bus.
    "SpaceManipulator-v0": {"class": "sb3_dacmp.experts.paper_prior", "kwargs": {}},
}


def register_default_expert(env_id: str, config: Dict[str, Any]) -> None:
    """Make ``config`` the expert DualPPO uses for envs of ``env_id`` when none is given."""
    if not isinstance(env_id, str) or not env_id:
        raise ValueError(f"env_id must be a non-empty string, got {env_id!r}")
    if not isinstance(config, dict) or not isinstance(config.get("class"), str):
        raise ValueError(f"config must be a dict with a 'class' path (and optional 'kwargs'), got {config!r}")
    _DEFAULTS[env_id] = {"class": config["class"], "kwargs": dict(config.get("kwargs", {}))}


def default_expert(env_id: Optional[str]) -> Optional[Dict[str, Any]]:
    """The registered expert config for ``env_id`` (a copy), or None."""
    if env_id is None:
        return None
    key = env_id.split(":")[-1]  # "envs:SpaceManipulator-v0" names the same env
    cfg = _DEFAULTS.get(key)
    return None if cfg is None else {"class": cfg["class"], "kwargs": dict(cfg["kwargs"])}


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
