"""Demonstrations for DualPPO's demonstration term (``DualPPO(demonstrations=..., demo_coef=...)``).

A demonstration set holds, per agent, the observations an expert saw and the actions it took:
``{agent: {"observations": (N, obs_dim) float32, "actions": (N, act_dim) float32}}``. Where TESG
lets an agent learn from its expert only on the steps the expert executed, and only while
guidance lasts, DAPG (Rajeswaran et al. 2018, *Learning Complex Dexterous Manipulation with Deep RL
and Demonstrations*) keeps a fixed set of demonstrations and adds a behaviour-cloning term on it
to every policy update, with a weight that decays geometrically; this module makes such a set
from any :class:`~sb3_dacmp.experts.base.ExpertPolicy` run on a VecEnv with ``Dict``
observations and actions (one entry per agent), and reads and writes it as ``.npz``.
"""

from __future__ import annotations

import hashlib
from typing import Any, Callable, Dict, List, Mapping, Optional

import numpy as np

Demonstrations = Dict[str, Dict[str, np.ndarray]]


def collect_demonstrations(expert, env, episodes: int, keep: Optional[Callable[[Mapping[str, Any]], bool]] = None) -> Demonstrations:
    """Run ``expert`` (an ExpertPolicy with ``n_envs == env.num_envs``) alone on ``env`` until
    ``episodes`` episodes have ended, and return the observations and actions of the agents it acts
    for, from the episodes that ``keep(final_info)`` accepts (all where ``keep`` is None).
    Actions are clipped to each agent's action space, as the env applies them."""
    from ..checks import check_int

    check_int("episodes", episodes, minimum=1)
    if getattr(expert, "n_envs", None) != env.num_envs:
        raise ValueError(f"the expert has n_envs={getattr(expert, 'n_envs', None)}, the env {env.num_envs}")
    agents = tuple(expert.agents)
    spaces = env.action_space.spaces
    if not agents or not set(agents) <= set(spaces):
        raise ValueError(f"the expert acts for {list(agents)}; the env's agents are {list(spaces)}")
    obs = env.reset()
    infos = list(env.reset_infos)
    for i in range(env.num_envs):
        expert.reset(i, infos[i])
    running: List[Dict[str, List[List[np.ndarray]]]] = [{a: [[], []] for a in agents} for _ in range(env.num_envs)]
    kept: Dict[str, List[List[np.ndarray]]] = {a: [[], []] for a in agents}
    ended = 0
    while ended < episodes:
        proposal = expert.act(infos)
        actions = {}
        for a, space in spaces.items():
            act = np.asarray(proposal[a], np.float32) if a in proposal else np.zeros((env.num_envs,) + space.shape, np.float32)
            actions[a] = np.clip(act, space.low, space.high)
        for i in range(env.num_envs):
            for a in agents:
                running[i][a][0].append(np.asarray(obs[a][i], np.float32).copy())
                running[i][a][1].append(actions[a][i].copy())
        obs, _, dones, infos = env.step(actions)
        infos = list(infos)
        for i in np.flatnonzero(dones):
            if ended < episodes and (keep is None or keep(infos[i])):
                for a in agents:
                    kept[a][0] += running[i][a][0]
                    kept[a][1] += running[i][a][1]
            ended += 1
            running[i] = {a: [[], []] for a in agents}
            expert.reset(i, env.reset_infos[i])
            infos[i] = env.reset_infos[i]  # the expert acts next on the new episode's state
    if not kept[agents[0]][0]:
        raise ValueError(f"none of the {episodes} expert episodes was kept")
    return {a: {"observations": np.stack(kept[a][0]), "actions": np.stack(kept[a][1])} for a in agents}


def check_demonstrations(demos: Any, observation_spaces: Mapping[str, Any], action_spaces: Mapping[str, Any]) -> Demonstrations:
    """``demos`` as float32 arrays, checked against the env's per-agent spaces."""
    if not isinstance(demos, Mapping) or not demos:
        raise ValueError(f"demonstrations must be {{agent: {{'observations', 'actions'}}}}, got {type(demos).__name__}")
    out: Demonstrations = {}
    for a, d in demos.items():
        if a not in action_spaces:
            raise ValueError(f"demonstrations name agent {a!r}; this env's agents are {list(action_spaces)}")
        if not isinstance(d, Mapping) or set(d) != {"observations", "actions"}:
            raise ValueError(f"demonstrations[{a!r}] must hold exactly 'observations' and 'actions'")
        o, u = np.asarray(d["observations"], np.float32), np.asarray(d["actions"], np.float32)
        want_o, want_u = tuple(observation_spaces[a].shape), tuple(action_spaces[a].shape)
        if o.ndim != 1 + len(want_o) or o.shape[1:] != want_o or u.shape[1:] != want_u or len(o) != len(u) or not len(o):
            raise ValueError(f"demonstrations[{a!r}]: observations {o.shape} and actions {u.shape} must be (N, {want_o}) "
                             f"and (N, {want_u}) with the same N >= 1 (this env's {a!r} spaces)")
        if not (np.isfinite(o).all() and np.isfinite(u).all()):
            raise ValueError(f"demonstrations[{a!r}] holds non-finite values")
        out[a] = {"observations": o, "actions": u}
    return out


def digest(demos: Demonstrations) -> str:
    """A SHA-256 of the set (agents, shapes and values): what a saved model records, so that it
    can tell the set it was trained with from another on load."""
    h = hashlib.sha256()
    for a in sorted(demos):
        for k in ("observations", "actions"):
            arr = np.ascontiguousarray(demos[a][k], np.float32)
            h.update(f"{a}/{k}/{arr.shape}".encode())
            h.update(arr.tobytes())
    return h.hexdigest()


def save_demonstrations(path, demos: Demonstrations) -> None:
    np.savez_compressed(path, **{f"{a}/{k}": v for a, d in demos.items() for k, v in d.items()})


def load_demonstrations(path) -> Demonstrations:
    out: Dict[str, Dict[str, np.ndarray]] = {}
    with np.load(path, allow_pickle=False) as z:
        for key in z.files:
            agent, _, field = key.rpartition("/")
            if not agent or field not in ("observations", "actions"):
                raise ValueError(f"{path}: {key!r} is not an 'agent/observations' or 'agent/actions' entry")
            out.setdefault(agent, {})[field] = z[key]
    return out
