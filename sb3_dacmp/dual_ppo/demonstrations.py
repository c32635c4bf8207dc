"""Demonstrations for DualPPO's demonstration term (``DualPPO(demonstrations=..., demo_coef=...)``).

A demonstration set holds, one row per step an expert took, what every agent observed and what the
expert commanded for the agents it acts for::

    {"observations": {agent: (N, obs_dim) float32, ...},   # every agent of the env
     "actions": {agent: (N, act_dim) float32, ...}}        # the agents demonstrated

Row i of every array is the same step. Every agent's observation is kept, not only the demonstrated
agents', because an agent whose network reads the joint observation (a central critic,
``DualAgentPolicy(central_critic=...)``) needs all of them; the policy normalises them with its
current statistics when the term is computed, as it does for a rollout.

Where TESG lets an agent learn from its expert only on the steps the expert executed, and only while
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

Demonstrations = Dict[str, Dict[str, np.ndarray]]  # {'observations': {agent: array}, 'actions': {agent: array}}


def collect_demonstrations(expert, env, episodes: int, keep: Optional[Callable[[Mapping[str, Any]], bool]] = None) -> Demonstrations:
    """Run ``expert`` (an ExpertPolicy with ``n_envs == env.num_envs``) alone on ``env`` until
    ``episodes`` episodes have ended, and return the actions it took for the agents it acts for,
    with every agent's observation on the same rows, from the episodes that ``keep(final_info)``
    accepts (all where ``keep`` is None). Actions are clipped to each agent's action space, as the
    env applies them."""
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
    observed = tuple(env.observation_space.spaces)
    # per env, the running episode's rows: observations of every agent, actions of the expert's
    running: List[Dict[str, Dict[str, List[np.ndarray]]]] = [_rows(observed, agents) for _ in range(env.num_envs)]
    kept = _rows(observed, agents)
    ended = 0
    while ended < episodes:
        proposal = expert.act(infos)
        actions = {}
        for a, space in spaces.items():
            act = np.asarray(proposal[a], np.float32) if a in proposal else np.zeros((env.num_envs,) + space.shape, np.float32)
            actions[a] = np.clip(act, space.low, space.high)
        for i in range(env.num_envs):
            for a in observed:
                running[i]["observations"][a].append(np.asarray(obs[a][i], np.float32).copy())
            for a in agents:
                running[i]["actions"][a].append(actions[a][i].copy())
        obs, _, dones, infos = env.step(actions)
        infos = list(infos)
        for i in np.flatnonzero(dones):
            if ended < episodes and (keep is None or keep(infos[i])):
                for field in ("observations", "actions"):
                    for a, rows in running[i][field].items():
                        kept[field][a] += rows
            ended += 1
            running[i] = _rows(observed, agents)
            expert.reset(i, env.reset_infos[i])
            infos[i] = env.reset_infos[i]  # the expert acts next on the new episode's state
    if not kept["actions"][agents[0]]:
        raise ValueError(f"none of the {episodes} expert episodes was kept")
    return {field: {a: np.stack(rows) for a, rows in kept[field].items()} for field in ("observations", "actions")}


def _rows(observed, agents) -> Dict[str, Dict[str, List[np.ndarray]]]:
    return {"observations": {a: [] for a in observed}, "actions": {a: [] for a in agents}}


def check_demonstrations(demos: Any, observation_spaces: Mapping[str, Any], action_spaces: Mapping[str, Any]) -> Demonstrations:
    """``demos`` as float32 arrays, checked against the env's per-agent spaces: observations of
    every agent, actions of one or more, all with the same number of rows."""
    form = "{'observations': {agent: (N, obs_dim)}, 'actions': {agent: (N, act_dim)}}"
    if not isinstance(demos, Mapping) or set(demos) != {"observations", "actions"}:
        got = sorted(demos) if isinstance(demos, Mapping) else type(demos).__name__
        raise ValueError(f"demonstrations must be {form}, got {got}")
    obs, acts = demos["observations"], demos["actions"]
    if not isinstance(obs, Mapping) or set(obs) != set(observation_spaces):
        raise ValueError(f"demonstrations['observations'] must hold every agent of the env {list(observation_spaces)} "
                         f"(a central critic reads them all), got {sorted(obs) if isinstance(obs, Mapping) else type(obs).__name__}")
    if not isinstance(acts, Mapping) or not acts or not set(acts) <= set(action_spaces):
        raise ValueError(f"demonstrations['actions'] must hold one or more of this env's agents {list(action_spaces)}, "
                         f"got {sorted(acts) if isinstance(acts, Mapping) else type(acts).__name__}")
    out: Demonstrations = {"observations": {}, "actions": {}}
    for field, arrays, spaces in (("observations", obs, observation_spaces), ("actions", acts, action_spaces)):
        for a, arr in arrays.items():
            x = np.asarray(arr, np.float32)
            want = tuple(spaces[a].shape)
            if x.ndim != 1 + len(want) or x.shape[1:] != want or not len(x):
                raise ValueError(f"demonstrations[{field!r}][{a!r}] has shape {x.shape}; this env's {a!r} space needs (N, {want}) with N >= 1")
            if not np.isfinite(x).all():
                raise ValueError(f"demonstrations[{field!r}][{a!r}] holds non-finite values")
            out[field][a] = x
    rows = {f"{field}/{a}": len(x) for field, arrays in out.items() for a, x in arrays.items()}
    if len(set(rows.values())) > 1:
        raise ValueError(f"demonstrations: every array needs the same number of rows (one per step), got {rows}")
    return out


def digest(demos: Demonstrations) -> str:
    """A SHA-256 of the set (fields, agents, shapes and values): what a saved model records, so
    that it can tell the set it was trained with from another on load."""
    h = hashlib.sha256()
    for field in ("observations", "actions"):
        for a in sorted(demos[field]):
            arr = np.ascontiguousarray(demos[field][a], np.float32)
            h.update(f"{field}/{a}/{arr.shape}".encode())
            h.update(arr.tobytes())
    return h.hexdigest()


def save_demonstrations(path, demos: Demonstrations) -> None:
    """Write the set as a compressed ``.npz`` with entries ``observations/AGENT`` and ``actions/AGENT``."""
    np.savez_compressed(path, **{f"{field}/{a}": v for field, arrays in demos.items() for a, v in arrays.items()})


def load_demonstrations(path) -> Demonstrations:
    """Read a set written by :func:`save_demonstrations`."""
    out: Dict[str, Dict[str, np.ndarray]] = {"observations": {}, "actions": {}}
    with np.load(path, allow_pickle=False) as z:
        for key in z.files:
            field, _, agent = key.partition("/")
            if not agent or field not in out:
                raise ValueError(f"{path}: {key!r} is not an 'observations/AGENT' or 'actions/AGENT' entry")
            out[field][agent] = z[key]
    return out
