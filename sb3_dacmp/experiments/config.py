"""Build a method from its rl-zoo3 YAML (``zoo_configs/*.yml``) without the zoo's experiment
manager, so that the runner trains exactly what ``python -m sb3_dacmp.zoo --algo ... -conf ...``
trains, in chunks it can checkpoint and resume.

Understood keys: every algorithm keyword, plus the zoo's ``n_timesteps``, ``policy``, ``n_envs``,
``env_kwargs``, ``vec_env_wrapper``, ``policy_kwargs`` (a Python expression, as in the zoo),
``noise_type``/``noise_std`` (TD3) and ``callback`` (dropped: the runner logs its own curve and
periodic evaluation; said in the trial's ``config.json``). Any other zoo key the runner does
not implement (``normalize``, ``frame_stack``, ``env_wrapper`` ...) is refused.
"""

from __future__ import annotations

import copy
import importlib
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Tuple

import numpy as np
import yaml

ENV_ID = "SpaceManipulator-v0"
UNSUPPORTED = ("normalize", "frame_stack", "env_wrapper", "monitor_kwargs", "vec_env_class", "vec_env_kwargs")


def algorithms() -> Dict[str, type]:
    """The runner's algorithm names: those ``sb3_dacmp.zoo --algo`` accepts for this package."""
    from ..baselines import SplitTD3
    from ..dual_ppo import DualPPO
    from ..zoo import ALGO_NAME, BASELINE_ALGOS

    classes = {"DualPPO": DualPPO, "SplitTD3": SplitTD3}
    return {ALGO_NAME: DualPPO, **{k: classes[v] for k, v in BASELINE_ALGOS.items()}}


def load_hyperparams(path, overrides: Optional[Mapping[str, Any]] = None, env_id: str = ENV_ID) -> Dict[str, Any]:
    """The ``env_id`` section of a zoo YAML, with ``overrides`` applied (keys replaced whole,
    except ``env_kwargs``, merged key by key)."""
    path = Path(path)
    if not path.exists():
        raise ValueError(f"config {path}: no such file")
    data = yaml.load(path.read_text(), Loader=yaml.UnsafeLoader)  # the zoo's loader (!!float tags)
    if not isinstance(data, dict) or env_id not in data:
        raise ValueError(f"config {path} has no section {env_id!r}")
    hp = copy.deepcopy(data[env_id])
    for k, v in dict(overrides or {}).items():
        if k == "env_kwargs" and isinstance(v, Mapping):
            hp["env_kwargs"] = {**dict(hp.get("env_kwargs") or {}), **dict(v)}
        else:
            hp[k] = copy.deepcopy(v)
    bad = [k for k in UNSUPPORTED if k in hp and hp[k] not in (None, False)]
    if bad:
        raise ValueError(f"config {path}: the experiment runner does not implement {bad}; train such a method with sb3_dacmp.zoo")
    return hp


def _import(path: str):
    module, _, name = path.rpartition(".")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError) as e:
        raise ValueError(f"cannot import {path!r}: {e}") from None


def _wrappers(spec):
    if spec is None:
        return []
    out = []
    for item in spec if isinstance(spec, list) else [spec]:
        if isinstance(item, str):
            out.append((_import(item), {}))
        elif isinstance(item, dict) and len(item) == 1:
            name, kwargs = next(iter(item.items()))
            out.append((_import(name), dict(kwargs or {})))
        else:
            raise ValueError(f"vec_env_wrapper entries must be a class path or {{path: kwargs}}, got {item!r}")
    return out


def make_env(hp: Mapping[str, Any], seed: Optional[int] = None):
    """The training vector env of a method: the batched env with the config's ``env_kwargs`` and
    its vector-env wrappers (e.g. a single-agent view)."""
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv

    env_kwargs = dict(hp.get("env_kwargs") or {})
    env_kwargs.setdefault("backend", "momentum")
    venv = SpaceManipulatorVecEnv(int(hp.get("n_envs", 1)), **env_kwargs)
    for cls, kwargs in _wrappers(hp.get("vec_env_wrapper")):
        venv = cls(venv, **kwargs)
    if seed is not None:
        venv.seed(seed)
    return venv


def algo_kwargs(hp: Mapping[str, Any], env) -> Tuple[str, Dict[str, Any], Dict[str, Any]]:
    """(policy, keyword arguments of the algorithm, what was dropped) from a method's hyperparameters."""
    from torch import nn  # noqa: F401  (policy_kwargs expressions name nn.Tanh, as in the zoo)

    hp = dict(hp)
    dropped = {k: hp.pop(k) for k in ("callback",) if k in hp}
    for k in ("n_timesteps", "n_envs", "env_kwargs", "vec_env_wrapper"):
        hp.pop(k, None)
    policy = hp.pop("policy")
    if isinstance(hp.get("policy_kwargs"), str):
        hp["policy_kwargs"] = eval(hp["policy_kwargs"])  # noqa: S307 - the zoo's own convention for this key
    noise_type, noise_std = hp.pop("noise_type", None), hp.pop("noise_std", None)
    if noise_type is not None:
        from stable_baselines3.common.noise import NormalActionNoise

        if noise_type != "normal":
            raise ValueError(f"noise_type {noise_type!r}: the runner implements 'normal'")
        n = env.action_space.shape[0]
        hp["action_noise"] = NormalActionNoise(np.zeros(n), float(noise_std) * np.ones(n))
    return policy, hp, dropped
