"""Saving and loading DualPPO: the zip's members, what a saved model's data and parameters
say about the options and network sizes it was built with, and the in-flight state of a run
that ``DualPPO.load(path, env, resume=True)`` puts back."""

from __future__ import annotations

import inspect
import io
import json
import os
import warnings
import zipfile
from typing import Any, Dict, Optional

import numpy as np
import torch as th
from stable_baselines3.common.save_util import open_path
from stable_baselines3.common.vec_env import VecMonitor

from ..experts.base import ExpertPolicy
from .options import BEFORE_THE_OPTION


def zip_member(path, member: str) -> Optional[bytes]:
    """One member of a saved model's zip (a path, SB3's suffix-less form, or a file object, which
    is rewound for SB3's own load), or None where the zip has no such member."""
    if hasattr(path, "read"):
        pos = path.tell()
        try:
            with zipfile.ZipFile(path) as z:
                return z.read(member) if member in z.namelist() else None
        finally:
            path.seek(pos)
    name = os.fspath(path)
    if not os.path.exists(name) and os.path.exists(name + ".zip"):  # SB3 adds the suffix too
        name += ".zip"
    with zipfile.ZipFile(name) as z:
        return z.read(member) if member in z.namelist() else None


def write_deflated(raw: io.BytesIO, path) -> None:
    """Write the zip SB3 built in ``raw`` to ``path`` (a path, given the ``.zip`` suffix where it has
    none, as SB3 does, or an open binary file) with every member deflated: SB3 stores its members
    uncompressed, and a resumable checkpoint's optimiser moments and rollout state shrink ~40 %.
    The members' bytes are unchanged, so ``load`` reads the same model."""
    raw.seek(0)
    target = open_path(path, "w", verbose=0, suffix="zip")
    try:
        with zipfile.ZipFile(raw) as src, zipfile.ZipFile(target, mode="w", compression=zipfile.ZIP_DEFLATED) as out:
            for info in src.infolist():
                out.writestr(info.filename, src.read(info), compress_type=zipfile.ZIP_DEFLATED)
    finally:
        if isinstance(path, (str, os.PathLike)):
            target.close()


def saved_keys(path) -> set:
    """The attribute names a saved model's ``data`` holds (cheap: its JSON only, no parameters)."""
    return set(json.loads(zip_member(path, "data")))


def saved_net_arch(path) -> Dict[str, Any]:
    """Each agent's hidden layers as a saved model's parameters hold them (``{agent: [..]}``, or
    ``{agent: {"pi": [..], "vf": [..]}}`` where they differ): what a model saved before DualPPO
    wrote the sizes into ``policy_kwargs`` was built with."""
    raw = zip_member(path, "policy.pth")
    if raw is None:
        return {}

    state = th.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    layers: Dict[str, Dict[str, Dict[int, int]]] = {}
    for key, value in state.items():
        parts = key.split(".")  # policies.<agent>.mlp_extractor.<policy_net|value_net>.<i>.weight
        if len(parts) == 6 and parts[0] == "policies" and parts[2] == "mlp_extractor" and parts[5] == "weight":
            layers.setdefault(parts[1], {}).setdefault(parts[3], {})[int(parts[4])] = int(value.shape[0])
    out: Dict[str, Any] = {}
    for agent, nets in layers.items():
        pi, vf = ([n for _, n in sorted(nets.get(k, {}).items())] for k in ("policy_net", "value_net"))
        out[agent] = pi if pi == vf else {"pi": pi, "vf": vf}
    return out


def vec_monitor(env) -> Optional[VecMonitor]:
    """The VecMonitor layer of ``env`` (DualPPO's ``__init__`` and ``set_env`` add one), or None."""
    layer = env
    while layer is not None and not isinstance(layer, VecMonitor):
        layer = getattr(layer, "venv", None)
    return layer


def in_flight_state(model) -> Dict[str, Any]:
    """What a run holds between updates besides its parameters: the random streams (torch,
    NumPy; the guidance's generator is saved as an attribute), the episodes in flight (last
    observations, the expert's and the residual prior's plans and integrators, the env's own
    state where the env can give it, VecMonitor's counters)."""
    base = model._base_env() if model.env is not None else None
    env_state = base.get_state() if base is not None and hasattr(base, "get_state") else None
    mon = None
    layer = vec_monitor(model.env)
    if layer is not None:
        mon = {k: np.copy(getattr(layer, k)) for k in ("episode_returns", "episode_lengths")}
        mon["episode_count"] = layer.episode_count
    return {
        "torch_rng": th.get_rng_state(),
        "numpy_rng": np.random.get_state(),
        "last_obs": model._last_obs,
        "last_episode_starts": model._last_episode_starts,
        "expert_infos": model._expert_infos,
        "expert_stale": None if model._expert_stale is None else model._expert_stale.copy(),
        "expert": model.expert.get_state() if model.expert is not None else None,
        "residual": model.residual_expert.get_state() if getattr(model, "residual_expert", None) is not None else None,
        "env": env_state,
        "monitor": mon,
    }


def resume(model) -> None:
    """Put the in-flight state that ``load`` found in the zip back (see :func:`in_flight_state`)."""
    state = model.__dict__.pop("_resume_state", None)
    if state is None:
        raise ValueError("this file holds no in-flight state (saved before resumable checkpoints); load without resume=True")
    if model.env is None:
        raise ValueError("resume=True needs the env to continue on: DualPPO.load(path, env=..., resume=True)")
    if state["env"] is None:
        raise ValueError("the run was saved on an env without get_state(), so its episodes in flight cannot be "
                         "restored; load without resume=True (the env is reset)")
    base = model._base_env()
    if not hasattr(base, "set_state"):
        raise ValueError(f"{type(base).__name__} has no set_state(); resume needs the env type the run was saved on")
    base.set_state(state["env"])
    layer = vec_monitor(model.env)
    if state["monitor"] is not None and layer is not None:
        layer.episode_returns, layer.episode_lengths = state["monitor"]["episode_returns"], state["monitor"]["episode_lengths"]
        layer.episode_count = state["monitor"]["episode_count"]
    model._last_obs = state["last_obs"]
    model._last_episode_starts = state["last_episode_starts"]
    model._expert_infos = state["expert_infos"]
    stale = state.get("expert_stale")  # absent from runs saved before it existed: they reset while guided
    model._expert_stale = (np.zeros(model.n_envs, bool) if model._expert_infos is not None else None) if stale is None else stale.copy()
    if model.expert is not None and state["expert"] is not None:
        model.expert.set_state(state["expert"])
    if model.residual_expert is not None:
        if state.get("residual") is None:
            raise ValueError("this model has a residual prior but its checkpoint holds no prior state to resume")
        model.residual_expert.set_state(state["residual"])
    th.set_rng_state(state["torch_rng"])
    np.random.set_state(state["numpy_rng"])


def load_kwargs(cls, path, saved: set, kwargs: Dict[str, Any], expert=None, residual=None) -> Dict[str, Any]:
    """``load``'s keywords for SB3's: the saved network sizes; for each option the model was
    saved before, the value DualPPO had then (``BEFORE_THE_OPTION``), so it trains on as it was
    trained (said when it trains, where today's default differs: ``warn_legacy_options``); the
    expert and residual prior given instead of rebuilt; an expert that cannot be rebuilt warns."""
    kwargs = dict(kwargs, _lenient_expert=True, _saved_net_arch=saved_net_arch(path))
    older = {k: v for k, v in BEFORE_THE_OPTION.items() if k not in saved and k not in kwargs}
    defaults = inspect.signature(cls.__init__).parameters
    changed = {k: v for k, v in older.items() if v != defaults[k].default}
    kwargs.update(older)
    kwargs["_legacy_options"] = {"path": str(path), "options": changed} if changed else None
    for name, given in (("expert", expert), ("residual", residual)):
        if given is not None:
            if not isinstance(given, ExpertPolicy):
                raise ValueError(f"{name} must be an ExpertPolicy instance, got {type(given).__name__}")
            kwargs[f"_{name}_instance"] = given
    return kwargs


def warn_legacy_options(model) -> None:
    """Once, when a loaded model trains: the options it keeps from before they existed."""
    legacy = model.__dict__.pop("_legacy_options", None)
    if legacy:
        changed = legacy["options"]
        warnings.warn(f"{legacy['path']} was saved before DualPPO had {sorted(changed)}: it trains on as it was trained "
                      f"({', '.join(f'{k}={v!r}' for k, v in changed.items())}); pass DualPPO.load(..., "
                      f"{next(iter(changed))}=...) to change it")
