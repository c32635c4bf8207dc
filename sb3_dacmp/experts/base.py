"""The expert (prior policy) interface that DualPPO and the evaluation command call.

An :class:`ExpertPolicy` proposes actions for some of the env's agents, in the env's
normalised action units, batched over ``n_envs`` environments. It sees only what the env
publishes in ``info`` (its privileged state), never the env object, so it works the same with
DummyVecEnv and SubprocVecEnv:

* ``reset(env_index, info)`` at the start of each episode of env ``env_index`` (with the
  reset info);
* ``act(infos) -> {agent: array (n_envs, dim)}`` once per step with the latest info of every env.

Its configuration is plain data (``to_config()`` -> ``{"class": "module.Class", "kwargs": {...}}``)
so an algorithm holding it can be saved, loaded and named in a YAML file; ``make_expert``
builds an expert back from such data.
"""

from __future__ import annotations

import copy
import importlib
from typing import Any, Dict, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from ..checks import check_int


class ExpertPolicy:
    """Base class of experts. Subclasses set ``agents`` and implement ``_reset`` and ``_act``."""

    agents: Tuple[str, ...] = ()

    def __init__(self, n_envs: int = 1, **kwargs: Any):
        self.n_envs = check_int("n_envs", n_envs, minimum=1)
        self._kwargs = dict(kwargs)
        # Per-env status of the latest plan/step, for logging (e.g. planning failures).
        self.status: list = [{} for _ in range(self.n_envs)]

    # -- public API -------------------------------------------------------------------------
    def reset(self, env_index: int, info: Mapping[str, Any]) -> None:
        if not 0 <= env_index < self.n_envs:
            raise ValueError(f"env_index must be in [0, {self.n_envs}), got {env_index}")
        self._reset(env_index, info)

    def act(self, infos: Sequence[Mapping[str, Any]]) -> Dict[str, np.ndarray]:
        if len(infos) != self.n_envs:
            raise ValueError(f"act() needs one info per env ({self.n_envs}), got {len(infos)}")
        return self._act(infos)

    # Attributes that hold the per-episode state of the envs (plans, integrators): what
    # ``get_state`` copies so that a resumed training run continues the episodes in flight.
    state_attrs: Tuple[str, ...] = ()

    def get_state(self) -> Dict[str, Any]:
        """A deep copy of the in-flight per-env state (``state_attrs`` and ``status``)."""
        return copy.deepcopy({k: getattr(self, k) for k in ("status",) + tuple(self.state_attrs)})

    def set_state(self, state: Mapping[str, Any]) -> None:
        """Restore a ``get_state`` dict of an expert of the same class and ``n_envs``."""
        want = ("status",) + tuple(self.state_attrs)
        if set(state) != set(want):
            raise ValueError(f"expert state has keys {sorted(state)}; a {type(self).__name__} expects {sorted(want)}")
        if len(state["status"]) != self.n_envs:
            raise ValueError(f"expert state is for {len(state['status'])} envs, this expert has n_envs={self.n_envs}")
        for k, v in copy.deepcopy(dict(state)).items():
            setattr(self, k, v)

    def to_config(self) -> Dict[str, Any]:
        cls = type(self)
        return {"class": f"{cls.__module__}.{cls.__qualname__}", "kwargs": dict(self._kwargs)}

    # -- to implement -----------------------------------------------------------------------
    def _reset(self, env_index: int, info: Mapping[str, Any]) -> None:  # pragma: no cover
        raise NotImplementedError

    def _act(self, infos: Sequence[Mapping[str, Any]]) -> Dict[str, np.ndarray]:  # pragma: no cover
        raise NotImplementedError

    def close(self) -> None:
        pass


ExpertSpec = Union[ExpertPolicy, Mapping[str, Any], None]


def make_expert(spec: ExpertSpec, n_envs: int = 1) -> Optional[ExpertPolicy]:
    """An expert from an instance (returned as is), a config dict or a class-path string.

    The path may also name a factory function ``f(n_envs=..., **kwargs) -> ExpertPolicy``
    (e.g. ``"sb3_dacmp.experts.paper_prior"``)."""
    if spec is None or isinstance(spec, ExpertPolicy):
        return spec
    if isinstance(spec, str):
        spec = {"class": spec, "kwargs": {}}
    if not isinstance(spec, Mapping) or "class" not in spec:
        raise ValueError(f"expert must be an ExpertPolicy, a class path or {{'class': ..., 'kwargs': ...}}, got {spec!r}")
    path = spec["class"]
    module, _, name = path.rpartition(".")
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError) as e:
        raise ValueError(f"expert class {path!r} cannot be imported: {e}") from None
    if isinstance(cls, type) and not issubclass(cls, ExpertPolicy) or not callable(cls):
        raise ValueError(f"expert class {path!r} is not an ExpertPolicy (or a factory returning one)")
    expert = cls(n_envs=n_envs, **dict(spec.get("kwargs", {})))
    if not isinstance(expert, ExpertPolicy):
        raise ValueError(f"expert factory {path!r} returned {type(expert).__name__}, not an ExpertPolicy")
    return expert
