"""``DualPPO``: one PPO learner per agent sharing one environment, with prior-policy guidance.

The paper's method (sections 3.1–3.3, Appendix B): fill a buffer of C = ``n_steps * n_envs``
transitions, with TESG choosing per env and timestep whether the agents' or the expert's
actions are executed; then for each agent run ``n_epochs`` passes of ``C / batch_size``
minibatch updates of the clipped objective (paper: 9 x 10 = 90 gradient steps, minibatch
8 000, C = 80 000); flush. Each agent has its own critic, its own GAE (gamma, lambda) on its
own reward (``info["rewards"][agent]``), and bootstraps timeouts with its own critic.

SB3 keywords keep their meaning (``n_steps``, ``batch_size``, ``n_epochs``, ``gamma``,
``gae_lambda``, ``clip_range``, ``learning_rate`` — the actor's — , ``ent_coef``, ``vf_coef``,
``max_grad_norm``, ``policy_kwargs``, ``seed``, ``verbose``, ``tensorboard_log``); new ones:
``critic_learning_rate``, ``guidance``, ``expert``, ``k_g``, ``guidance_p0``, ``guidance_span``,
``guidance_agents``. ``policy_kwargs`` apply to every agent, ``policy_kwargs["agent_kwargs"]``
overrides per agent.
"""

from __future__ import annotations

import contextlib
import copy
import importlib
import inspect
import io
import json
import logging
import os
import time
import warnings
import zipfile
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple, Type, Union

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import RolloutBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.on_policy_algorithm import OnPolicyAlgorithm
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.save_util import open_path
from stable_baselines3.common.type_aliases import GymEnv, RolloutBufferSamples, Schedule
from stable_baselines3.common.utils import FloatSchedule, explained_variance
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecMonitor, is_vecenv_wrapped, unwrap_vec_normalize
from torch.nn import functional as F

from .buffers import HindsightRecorder, hindsight_samples
from ..checks import check_int, check_positive
from ..experts.base import ExpertPolicy, make_expert
from .guidance import MODES as GUIDANCE_MODES
from .guidance import Guidance, GuidanceSchedule
from .policies import DualAgentPolicy

def _defines(layer, name: str) -> bool:
    """Whether ``layer``'s own class (not a layer below it: SB3's VecEnvWrapper forwards unknown
    attributes down the stack) defines ``name``."""
    return any(name in vars(c) for c in type(layer).__mro__)


def view_spec_of(env) -> Optional[Dict[str, Any]]:
    """The spec of the single-agent view inside ``env`` (a layer whose class defines
    ``view_spec()``, as ``envs.wrappers.AgentView`` does); None: the env's own agents."""
    layer = env
    while layer is not None:
        if _defines(layer, "view_spec"):
            return layer.view_spec()
        layer = getattr(layer, "venv", None)
    return None


TRAIN_PRECISIONS = ("fp32", "bf16", "auto")
PAPER_UPDATES = 150  # the paper's budget: 12 M steps of C = 80 000 transitions per update


def bf16_is_fast(device: Union[th.device, str]) -> bool:
    """Whether ``device`` runs bfloat16 matrix products natively (so mixed precision pays off):
    a CUDA device that torch reports bf16 support for, or a CPU whose flags (Linux
    ``/proc/cpuinfo``) include AVX-512 BF16 or AMX-BF16, which oneDNN uses for bf16 matmuls.
    Elsewhere bf16 is emulated and slower than fp32.

    :param device: a torch device or its name
    """
    device = th.device(device)
    if device.type == "cuda":
        return bool(th.cuda.is_available() and th.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def _check_ppo_numbers(gamma: Any, gae_lambda: Any, clip_range: Any) -> None:
    """PPO's discount, GAE lambda and clip epsilon: each a number in its range (a schedule for
    ``clip_range`` is checked where it is called); refused with the argument named."""
    def number(name, v):
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
            raise ValueError(f"{name} must be a finite number, got {v!r}")
        return float(v)

    if not 0 <= number("gamma", gamma) <= 1:
        raise ValueError(f"gamma must lie in [0, 1] (the discount factor; paper 0.96), got {gamma!r}")
    if not 0 <= number("gae_lambda", gae_lambda) <= 1:
        raise ValueError(f"gae_lambda must lie in [0, 1] (paper 0.95), got {gae_lambda!r}")
    if not callable(clip_range) and not number("clip_range", clip_range) > 0:
        raise ValueError(f"clip_range must be > 0 (PPO's clip epsilon; paper 0.1) or a schedule, got {clip_range!r}")


def resolve_train_precision(train_precision: str, device: Union[th.device, str]) -> str:
    """``"fp32"`` or ``"bf16"`` for ``train_precision`` on ``device`` (``"auto"``: bf16 where
    :func:`bf16_is_fast`, else fp32).

    :param train_precision: ``"fp32"``, ``"bf16"`` or ``"auto"``
    :param device: the device the gradient steps run on
    """
    if train_precision not in TRAIN_PRECISIONS:
        raise ValueError(f"train_precision must be one of {TRAIN_PRECISIONS}, got {train_precision!r}")
    if train_precision == "auto":
        return "bf16" if bf16_is_fast(device) else "fp32"
    return train_precision


def mean_episode_fields(episodes: Sequence[Dict[str, float]]) -> Dict[str, float]:
    """The mean over episodes of every number the env reports in ``info["episode_metrics"]``,
    under the field's own name: the rollout statistics of an env without ``aggregate_metrics``."""
    fields = [k for k in episodes[0] if all(isinstance(e.get(k), (int, float, np.number)) and not isinstance(e.get(k), bool)
                                            for e in episodes)]
    out = {}
    for key in fields:
        values = np.array([e[key] for e in episodes], dtype=float)
        out[key] = float(np.nanmean(values)) if np.any(~np.isnan(values)) else float("nan")
    return out


def _import_path(path: str, what: str):
    module, _, name = path.rpartition(".")
    try:
        return getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError, ValueError) as e:
        raise ValueError(f"{what} class {path!r} cannot be imported: {e}") from None


def _is_action_filter(obj) -> bool:
    """An action filter: says which agent it filters (``agent``), at which info entry it reads the
    state (``state_key``), and maps ``(state, actions)`` to ``(safe_actions, acted)``."""
    return callable(obj) and isinstance(getattr(obj, "agent", None), str) and isinstance(getattr(obj, "state_key", None), str)


def _make_shield(shield, env=None):
    """None, or the action filter that ``shield`` names: True (the one registered for the env's id,
    :func:`sb3_dacmp.experts.registry.default_action_filter`), a config ``{"class": path, "kwargs":
    {...}}``, a dict of keywords for the registered one, or a filter object (:func:`_is_action_filter`)."""
    if shield is None or shield is False:
        return None
    if _is_action_filter(shield):
        return shield
    if shield is True or (isinstance(shield, dict) and "class" not in shield):
        from ..experts.registry import default_action_filter, env_id_of

        env_id = None if env is None else env_id_of(env)
        config = default_action_filter(env_id)
        if config is None:
            raise ValueError(f"shield={shield!r} builds the action filter registered for the env's id, and none is registered "
                             f"for {env_id!r} (sb3_dacmp.experts.registry.register_default_action_filter): pass a filter "
                             "object or {'class': 'module.Class', 'kwargs': {...}}")
        if isinstance(shield, dict):
            config["kwargs"].update(shield)
        shield = config
    if isinstance(shield, dict):
        if not isinstance(shield.get("class"), str) or not set(shield) <= {"class", "kwargs"}:
            raise ValueError(f"shield config must be {{'class': 'module.Class', 'kwargs': {{...}}}}, got {shield!r}")
        built = _import_path(shield["class"], "shield")(**dict(shield.get("kwargs", {})))
        if not _is_action_filter(built):
            raise ValueError(f"shield class {shield['class']!r} does not make an action filter (agent, state_key, __call__)")
        return built
    raise ValueError("shield must be None, True, a dict of the registered filter's keywords, {'class': ..., 'kwargs': ...} "
                     f"or an action filter object (agent, state_key, __call__), got {shield!r}")


SIGMA_SCHEDULE_KEYS = ("start", "end", "updates")


def _one_sigma_schedule(name: str, schedule) -> Dict[str, Any]:
    if not isinstance(schedule, dict) or set(schedule) != set(SIGMA_SCHEDULE_KEYS):
        raise ValueError(f"{name} must be a dict with exactly the keys start, end, updates, got {schedule!r}")
    return {"start": check_positive(f"{name}['start']", schedule["start"]), "end": check_positive(f"{name}['end']", schedule["end"]),
            "updates": check_int(f"{name}['updates']", schedule["updates"], minimum=1)}


def _check_bc_coef(bc_coef, label: str = "bc_coef") -> Union[float, Dict[str, float]]:
    """``bc_coef`` (or ``demo_coef``) as given, checked: a number >= 0 or ``{agent: number >= 0}``."""
    def one(name, v):
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v) or v < 0:
            raise ValueError(f"{name} must be a finite number >= 0 (0 disables the imitation term), got {v!r}")
        return float(v)

    if isinstance(bc_coef, Mapping):
        if not all(isinstance(a, str) for a in bc_coef):
            raise ValueError(f"{label}'s keys must be agent names, got {list(bc_coef)!r}")
        return {a: one(f"{label}[{a!r}]", v) for a, v in bc_coef.items()}
    return one(label, bc_coef)


def _check_sigma_schedule(schedule) -> Optional[Dict[str, Any]]:
    """None; one schedule ``{"start": float, "end": float, "updates": int}`` (every agent); or such
    schedules by agent name (``{"base": {...}}``: the agents named, the others' σ stays learned) —
    after checking it."""
    if schedule is None:
        return None
    if isinstance(schedule, dict) and schedule and set(schedule) != set(SIGMA_SCHEDULE_KEYS) and all(
            isinstance(k, str) and isinstance(v, dict) for k, v in schedule.items()):
        return {agent: _one_sigma_schedule(f"sigma_schedule[{agent!r}]", s) for agent, s in schedule.items()}
    if not isinstance(schedule, dict) or set(schedule) != set(SIGMA_SCHEDULE_KEYS):
        raise ValueError("sigma_schedule must be None, a dict with exactly the keys start, end, updates (every agent's σ), "
                         f"or such dicts by agent name (those agents' σ), got {schedule!r}")
    return _one_sigma_schedule("sigma_schedule", schedule)


def _sigma_plans(schedule: Optional[Dict[str, Any]], agents: Sequence[str]) -> Dict[str, Dict[str, Any]]:
    """The checked ``sigma_schedule`` as one schedule per scheduled agent."""
    if schedule is None:
        return {}
    if set(schedule) == set(SIGMA_SCHEDULE_KEYS):
        return {a: schedule for a in agents}
    unknown = sorted(set(schedule) - set(agents))
    if unknown:
        raise ValueError(f"sigma_schedule names agents {unknown} this env does not have; its agents are {list(agents)}")
    return {a: schedule[a] for a in agents if a in schedule}


COST_CONSTRAINT_KEYS = ("agents", "limit", "lr", "init")


def _check_cost_constraints(constraints, agents: Sequence[str]) -> Optional[Dict[str, Dict[str, Any]]]:
    """``cost_constraints`` checked and completed: ``{cost: {"agents": [...], "limit", "lr", "init"}}``."""
    if constraints is None:
        return None
    if not isinstance(constraints, Mapping) or not constraints:
        raise ValueError(f"cost_constraints must be None or a non-empty dict {{cost name: {{agents, limit, lr, init}}}}, got {constraints!r}")
    out = {}
    for name, spec in constraints.items():
        where = f"cost_constraints[{name!r}]"
        if not isinstance(name, str) or not isinstance(spec, Mapping):
            raise ValueError(f"{where} must map a cost name to a dict with keys {list(COST_CONSTRAINT_KEYS)}, got {spec!r}")
        unknown = sorted(set(spec) - set(COST_CONSTRAINT_KEYS))
        if unknown or "limit" not in spec:
            raise ValueError(f"{where} takes the keys {list(COST_CONSTRAINT_KEYS)} ('limit' required), got {sorted(spec)}")
        who = spec.get("agents", "all")
        who = list(agents) if who == "all" else ([who] if isinstance(who, str) else list(who))
        bad = [a for a in who if a not in agents]
        if bad or not who:
            raise ValueError(f"{where}['agents'] must be 'all' or agents of this env {list(agents)}, got {spec.get('agents')!r}")
        vals = {}
        for key, default, lo in (("limit", None, 0.0), ("lr", 0.05, None), ("init", 0.0, 0.0)):
            v = spec.get(key, default)
            ok = isinstance(v, (int, float, np.floating, np.integer)) and not isinstance(v, bool) and np.isfinite(v)
            if not ok or (lo is not None and v < lo) or (key == "lr" and v <= 0):
                rule = "> 0" if key == "lr" else ">= 0"
                raise ValueError(f"{where}[{key!r}] must be a finite number {rule}, got {v!r}")
            vals[key] = float(v)
        out[name] = {"agents": who, **vals}
    return out


# What DualPPO did before each of these options existed: a model saved then loads with that value,
# so it goes on training as it was trained (never silently with today's default)
BEFORE_THE_OPTION = {"her_minibatches": "extra", "grad_clip": "joint", "gradient_steps": None, "sigma_schedule": None,
                     "reward_scaling": False, "train_precision": "fp32", "shield": None, "cost_constraints": None,
                     "cost_info_key": "costs", "demo_coef": 0.0, "demo_decay": 1.0, "residual": None}


def _zip_member(path, member: str) -> Optional[bytes]:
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


def _write_deflated(raw: io.BytesIO, path) -> None:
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


def _saved_keys(path) -> set:
    """The attribute names a saved model's ``data`` holds (cheap: its JSON only, no parameters)."""
    return set(json.loads(_zip_member(path, "data")))


def _saved_net_arch(path) -> Dict[str, Any]:
    """Each agent's hidden layers as a saved model's parameters hold them (``{agent: [..]}``, or
    ``{agent: {"pi": [..], "vf": [..]}}`` where they differ): what a model saved before DualPPO
    wrote the sizes into ``policy_kwargs`` was built with."""
    raw = _zip_member(path, "policy.pth")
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


class DualPPO(OnPolicyAlgorithm):
    """Dual-agent PPO with TESG prior guidance (see module docstring).

    :param policy: ``"DualAgentPolicy"`` or the class
    :param env: a vector env or env (id) with Dict observation and action spaces, one entry per agent
    :param learning_rate: actor learning rate (schedule allowed); paper 2e-4
    :param critic_learning_rate: critic learning rate (schedule allowed); paper 1e-4
    :param n_steps: steps per env per rollout; default ``buffer_size / n_envs`` (rounded up to a
        whole step), so the buffer C = n_steps * n_envs is the paper's whatever the env count
    :param buffer_size: the rollout buffer C used when ``n_steps`` is not given (paper 80 000)
    :param batch_size: minibatch size N; default C / 10 (the paper's 10 minibatches per epoch:
        N = 8 000 for C = 80 000)
    :param n_epochs: passes over the buffer per update (gradient steps = n_epochs * C / N); default
        9 (the paper's 9 x 10 = 90), unless ``gradient_steps`` is given
    :param gamma: discount factor (paper 0.96)
    :param gae_lambda: GAE lambda (paper 0.95)
    :param clip_range: PPO clip epsilon (schedule allowed; paper 0.1)
    :param normalize_advantage: normalise each minibatch's advantages (SB3's default, True)
    :param ent_coef: entropy coefficient of the loss (paper 0)
    :param vf_coef: value-loss coefficient (SB3's 0.5)
    :param max_grad_norm: gradient-norm clip (SB3's 0.5; see ``grad_clip``)
    :param guidance: ``"tesg"``, ``"linear"`` or ``"none"``; default (None): ``"tesg"`` when an
        expert is given or registered for the env's id (``sb3_dacmp.experts.registry``), else
        ``"none"`` with a warning
    :param expert: an ExpertPolicy, its config ``{"class": ..., "kwargs": ...}`` / class or factory
        path, or None: the expert registered for the env's id (the paper's RRT*+PID for
        ``SpaceManipulator-v0``)
    :param k_g: guidance updates (paper 15): TESG's probability of executing the agents' actions
        rises over the first ``k_g`` updates, then guidance stops
    :param guidance_p0: TESG's probability at update 0 (paper 0.3): p(k) = p0 + span k / k_g
    :param guidance_span: its rise over the ``k_g`` updates (paper 0.5)
    :param guidance_agents: agents whose actions the guidance may replace (default: the expert's)
    :param her_updates: hindsight relabelling during the first ``her_updates`` updates (paper 70;
        0 disables): each finished episode whose final pose the relabeller accepts is added once
        more to its agent's training data with that pose as the goal
    :param relabeller: ``"auto"`` (the env's ``relabeller`` attribute, if it has one), None, or an
        object with ``agent``, ``info_keys`` and ``relabel(obs, infos) -> (obs', rewards') | None``
        (see :class:`envs.space_manipulator.relabel.HindsightRelabeller`)
    :param her_minibatches: how relabelled samples enter the epochs: ``"fixed"`` (default: the
        same number of minibatches per epoch as without them, C / batch_size, each proportionally
        larger, so K stays the paper's 90, as the predecessor counted relabelled transitions into
        C) or ``"extra"`` (minibatches of ``batch_size`` over C plus the relabelled samples: up to
        171 gradient steps per update; the default before the A/B in
        ``benchmarks/results/ab_her_fixed.txt`` found no difference in learning with "fixed",
        whose compute is about the same: the same samples in fewer, larger minibatches). Not
        offered: counting relabelled transitions into C (the predecessor's buffer, which then
        fills, and updates, sooner): the paper's own budget, M T = 2.4e5 x 50 = 12 M steps for 150
        updates of C = 80 000, holds only if they do not count
    :param gradient_steps: None (default: ``n_epochs`` passes of C / N minibatches) or the number
        of minibatch steps per update (e.g. RTPC's K = 45); not with ``n_epochs``
    :param grad_clip: ``"joint"`` (SB3: one norm clip of ``max_grad_norm`` over actor and critic
        together) or ``"separate"`` (the actor's and the critic's gradients clipped each on its own,
        so the critic's larger gradient does not shrink the actor's step)
    :param shield: None (default, the paper), True (the action filter registered for the env's id;
        for ``SpaceManipulator-v0`` the clearance shield, :class:`sb3_dacmp.shield.ClearanceShield`),
        a dict of that filter's keywords (``{"stop_distance": ..., "watch_distance": ...}``), a config
        ``{"class": "module.Class", "kwargs": {...}}``, or a filter object (``agent``, ``state_key``,
        ``__call__(state, actions) -> (safe, acted)``): every executed action of the filter's agent (the
        agent's or the expert's) passes through it, and the filtered action is
        what is stored and trained on (its log-probability recomputed, as for TESG's expert
        actions; linear blending keeps training on the agent's own output). Saved with the model;
        evaluation applies it too unless told not to.
    :param sigma_schedule: None (default, SB3 and the paper): each agent's action σ (SB3's
        state-independent log-std) is a learned parameter. ``{"start": s0, "end": s1, "updates":
        N}``: σ is not learned; before update k (0-based) every agent's σ is set to
        s0 (s1/s0)^(min(k, N)/N) — log-linear from s0 to s1 over N updates, then constant.
        ``{agent: {"start": ..., "end": ..., "updates": ...}, ...}``: the same per agent, for the
        agents named; the others' σ stays learned (their ``log_std_init`` applies). Beyond
        the paper: a learned σ falls about 0.01 per update, while a trained policy's episodes
        meet the success thresholds only below σ ≈ 0.05 (research log, "How much noise an episode survives")
    :param train_precision: the numerics of the gradient steps: ``"auto"`` (default), ``"fp32"``, ``"bf16"``
        (mixed precision: the forward and backward passes of each minibatch under bfloat16
        autocast, while the master weights, Adam's state, the losses, log-probability ratios,
        advantages and value targets stay fp32; the rollout's log-probabilities are recomputed in
        bf16 before the first step so that the first ratio is 1) or ``"auto"`` (bf16 where the
        device runs it natively — AVX-512 BF16 / AMX CPUs, CUDA GPUs with bf16 — else fp32; the
        default since the 150-update A/B, ``docs/results/learning.md``, found bf16's ASR, SSR and
        collision rate within the fp32 seeds' noise). The
        choice is logged once (``logging`` name ``sb3_dacmp``; printed with ``verbose >= 1``).
        Rollout inference stays fp32. A model saved before the option existed loads as fp32
    :param reward_scaling: False (default, the paper's text) or True: each agent's rewards are
        divided by the running standard deviation of its discounted return (the predecessor's
        "reward scaling", the same statistic as SB3's ``VecNormalize(norm_reward=True)`` keeps;
        no mean is subtracted, nothing is clipped), so that every critic fits targets of about
        unit scale whatever its reward's magnitude. The statistic is updated with the raw
        rewards of each rollout, then that rollout's rewards — real and relabelled alike — are
        divided by the one scale it gives, before GAE; saved and resumed with the model
    :param cost_constraints: None (default, the paper) or ``{cost: {"limit": d, "agents": "all" |
        [agents], "lr": 0.05, "init": 0.0}}``: constrained RL in the PPO-Lagrangian form (Ray,
        Achiam & Amodei 2019, *Benchmarking Safe Exploration in Deep RL*). The env publishes per-step
        costs in ``info[cost_info_key][cost]``; each named agent trains on ``r - λ_c c`` (its
        relabelled episodes too), and after each rollout ``λ_c ← max(0, λ_c + lr (J_c - d))``, J_c
        the rollout's mean cost per step: the price of a cost rises while the constraint
        ``J_c <= d`` is violated and falls back to 0 once it holds. ``lagrange_multipliers`` holds
        the λ (saved and resumed with the model); logged as ``constraints/<cost>_cost`` and
        ``constraints/<cost>_lambda``
    :param cost_info_key: the info entry holding the per-step costs (a dict by cost name;
        ``SpaceManipulator-v0``: ``"costs"`` with ``attitude`` and ``contact``)
    :param bc_coef: 0 (default, the paper) or a weight > 0 — one number for every guided agent, or
        ``{agent: weight}`` — of an imitation term beyond the paper, under TESG only: each gradient
        step adds ``bc_coef * Σ_expert ||μ(s) - a_expert||² / B`` to the agent's loss, the sum over the
        minibatch's (B samples) steps on which the expert's action was executed, μ the actor's mean
        (its σ is left to PPO). It is the behaviour-cloning loss Nair et al. (2018, *Overcoming
        Exploration in RL with Demonstrations*) add to DDPG's actor and DAPG's demonstration term
        (Rajeswaran et al. 2018) in their normalisation: the expert's steps weigh in as their share of
        the data. PPO alone trains on those steps through their advantage — raising the expert's
        action where it did better than the critic expected and lowering it elsewhere — so an
        expert whose plans the critic cannot yet value teaches little; this term copies them
        outright while guidance runs (relabelled episodes excluded: their goal is not the
        expert's). Logged as ``train/<agent>/bc_loss`` (mean squared distance on the expert's steps)
        and ``train/<agent>/bc_term``
    :param demonstrations: a fixed demonstration set for the demonstration term, one row per
        step: ``{"observations": {agent: (N, obs_dim)} for every agent, "actions": {agent: (N,
        act_dim)} for the demonstrated agents}``, or the path of its ``.npz``
        (``sb3_dacmp.dual_ppo.demonstrations``: ``collect_demonstrations`` runs an expert alone
        and keeps its episodes); the observations are normalised as the policy's own when the
        term is computed. Not written into the model's zip (its SHA-256 digest is, and a
        loaded model refuses another set); pass it again to ``load`` to train on
    :param demo_coef: 0 (default) or a weight > 0 — one number for every agent the set holds actions of, or
        ``{agent: weight}`` — of DAPG's demonstration term (Rajeswaran et al. 2018) beyond the
        paper: each gradient step adds ``demo_coef * demo_decay**k * mean ||μ(s_d) - a_d||²`` over
        as many demonstration pairs as the minibatch has samples, drawn at random (NumPy's global
        generator, saved and resumed with the run), k the completed updates. Unlike ``bc_coef``
        it acts on every update, whatever the guidance. Logged as ``train/<agent>/demo_loss`` and
        ``train/<agent>/demo_weight``
    :param demo_decay: the demonstration weight's factor per update, in (0, 1] (1: constant;
        DAPG: 0.95–0.99)
    :param residual: None (default, the paper) or an expert (an ExpertPolicy, a config ``{"class":
        ..., "kwargs": ...}`` or a class path) that the agents it acts for learn a correction of:
        residual policy learning beyond the paper (Silver et al. 2018, *Residual Policy Learning*;
        Johannink et al. 2019, *Residual Reinforcement Learning for Robot Control*). On every step
        such an agent's env action is ``clip(clip(a) + a_prior)`` — its own action ``a`` and the
        expert's ``a_prior`` each in the action's bounds, the sum held to them as the env holds
        every action — while the agent is trained on ``a`` (the prior is part of what it acts on).
        A new policy's mean is near 0, so it starts as the prior. The expert is reset at every
        episode start, its in-flight state saved and resumed with the run, and its config saved
        with the model: ``sb3_dacmp.evaluation.evaluate_model`` adds it again; ``predict`` refuses
        (it has no infos for the prior; ``model.policy.predict`` gives the corrections, which
        :meth:`residual_actions` adds the prior to). Needs
        ``guidance="none"`` (the prior acts on every step already) and no hindsight relabelling
        (``her_updates=0`` or ``relabeller=None``: a relabelled goal would have changed the prior's
        action); not with a ``shield``
    :param stats_window_size: episodes over which the rollout/ statistics are averaged (SB3)
    :param tensorboard_log: TensorBoard log folder, or None (SB3)
    :param policy_kwargs: keywords of :class:`sb3_dacmp.DualAgentPolicy` (``agent_kwargs``: per
        agent)
    :param verbose: 0 quiet, 1 SB3's rollout and train tables (SB3)
    :param seed: seed of every random stream of the run: torch, NumPy, the env, the guidance
    :param device: torch device (default ``"cpu"``: these networks are small)
    """

    policy_aliases = {"DualAgentPolicy": DualAgentPolicy}
    policy: DualAgentPolicy

    def __init__(
        self,
        policy: Union[str, Type[DualAgentPolicy]],
        env: Union[GymEnv, str, None],
        learning_rate: Union[float, Schedule] = 2e-4,
        critic_learning_rate: Union[float, Schedule] = 1e-4,
        n_steps: Optional[int] = None,
        batch_size: Optional[int] = None,
        buffer_size: int = 80_000,
        n_epochs: Optional[int] = None,
        gamma: float = 0.96,
        gae_lambda: float = 0.95,
        clip_range: Union[float, Schedule] = 0.1,
        normalize_advantage: bool = True,
        ent_coef: float = 0.0,
        vf_coef: float = 0.5,
        max_grad_norm: float = 0.5,
        guidance: Optional[str] = None,
        expert: Union[ExpertPolicy, Dict[str, Any], str, None] = None,
        k_g: int = 15,
        guidance_p0: float = 0.3,
        guidance_span: float = 0.5,
        guidance_agents: Optional[Sequence[str]] = None,
        her_updates: int = 70,
        relabeller: Any = "auto",
        her_minibatches: str = "fixed",
        grad_clip: str = "joint",
        gradient_steps: Optional[int] = None,
        shield: Any = None,
        sigma_schedule: Optional[Dict[str, Any]] = None,
        reward_scaling: bool = False,
        train_precision: str = "auto",
        cost_constraints: Optional[Dict[str, Dict[str, Any]]] = None,
        cost_info_key: str = "costs",
        bc_coef: Union[float, Dict[str, float]] = 0.0,
        demonstrations: Any = None,
        demo_coef: Union[float, Dict[str, float]] = 0.0,
        demo_decay: float = 1.0,
        residual: Union[ExpertPolicy, Dict[str, Any], str, None] = None,
        stats_window_size: int = 100,
        tensorboard_log: Optional[str] = None,
        policy_kwargs: Optional[Dict[str, Any]] = None,
        verbose: int = 0,
        seed: Optional[int] = None,
        device: Union[th.device, str] = "cpu",
        _init_setup_model: bool = True,
    ):
        if guidance is not None and guidance not in GUIDANCE_MODES:
            raise ValueError(f"guidance must be one of {GUIDANCE_MODES} (or None: TESG where an expert is known), got {guidance!r}")
        check_int("buffer_size", buffer_size, minimum=1, note="the rollout buffer C")
        if isinstance(env, VecEnv):
            self._check_env(env)
        if env is not None and isinstance(env, VecEnv) and not is_vecenv_wrapped(env, VecMonitor):
            env = VecMonitor(env)
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            n_steps=1 if n_steps is None else n_steps,
            gamma=gamma,
            gae_lambda=gae_lambda,
            ent_coef=ent_coef,
            vf_coef=vf_coef,
            max_grad_norm=max_grad_norm,
            use_sde=False,
            sde_sample_freq=-1,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            device=device,
            seed=seed,
            _init_setup_model=False,
            supported_action_spaces=(spaces.Dict,),
        )
        _check_ppo_numbers(gamma, gae_lambda, clip_range)
        self.critic_learning_rate = critic_learning_rate
        self.buffer_size = int(buffer_size)
        if n_steps is None and self.env is not None:
            self.n_steps = -(-self.buffer_size // self.n_envs)  # paper C whatever the env count
        if batch_size is None and self.env is not None:
            batch_size = max(1, (self.n_steps * self.n_envs) // 10)  # 10 minibatches per epoch
        self.batch_size = batch_size
        if gradient_steps is not None and n_epochs is not None:
            raise ValueError(f"give n_epochs ({n_epochs!r}) or gradient_steps ({gradient_steps!r}), not both: "
                             "gradient_steps replaces the whole passes of n_epochs")
        self.n_epochs = 9 if n_epochs is None and gradient_steps is None else n_epochs
        self.clip_range = clip_range
        self.normalize_advantage = normalize_advantage
        self.guidance_mode = guidance
        self.k_g, self.guidance_p0, self.guidance_span = k_g, guidance_p0, guidance_span
        self.guidance_agents = list(guidance_agents) if guidance_agents is not None else None
        self.her_updates = check_int("her_updates", her_updates, minimum=0, note="0 disables relabelling")
        if not (relabeller is None or relabeller == "auto" or hasattr(relabeller, "relabel")):
            raise ValueError(f"relabeller must be 'auto', None or an object with a relabel() method, got {relabeller!r}")
        self._relabeller_arg = relabeller
        if her_minibatches not in ("extra", "fixed"):
            raise ValueError(f"her_minibatches must be 'extra' or 'fixed', got {her_minibatches!r}")
        if grad_clip not in ("joint", "separate"):
            raise ValueError(f"grad_clip must be 'joint' or 'separate', got {grad_clip!r}")
        self.her_minibatches, self.grad_clip = her_minibatches, grad_clip
        self.gradient_steps = None if gradient_steps is None else check_int(
            "gradient_steps", gradient_steps, minimum=1, note="or None: n_epochs passes")
        if residual is not None:
            if guidance is None:  # auto: the prior acts on every step, so no TESG
                guidance = self.guidance_mode = "none"
            if guidance != "none":
                raise ValueError(f"residual needs guidance='none' (its prior acts on every step), got guidance={guidance!r}")
            if her_updates > 0 and relabeller is not None:
                raise ValueError("residual needs her_updates=0 or relabeller=None: a relabelled goal would have changed the "
                                 f"prior's action, got her_updates={her_updates}")
            if shield is not None and shield is not False:
                raise ValueError("residual with a shield is not supported: the shield would filter the correction, not the "
                                 "executed sum; give one of them")
        self._residual_instance = residual if isinstance(residual, ExpertPolicy) else None
        self.residual_config = residual.to_config() if isinstance(residual, ExpertPolicy) else residual
        if expert is None and guidance != "none" and self.env is not None:
            from ..experts.registry import default_expert, env_id_of

            expert = default_expert(env_id_of(self.env))
        if guidance is None:
            if expert is None and self.env is not None:
                warnings.warn(
                    "no expert given and none registered for this env's id "
                    "(sb3_dacmp.experts.register_default_expert): DualPPO runs without guidance"
                )
            guidance = "tesg" if expert is not None else "none"
            self.guidance_mode = guidance
        if isinstance(expert, ExpertPolicy):
            self.expert_config = expert.to_config()
            self._expert_instance: Optional[ExpertPolicy] = expert
        else:
            self.expert_config = expert
            self._expert_instance = None
        self.shield = _make_shield(shield, self.env)
        if not isinstance(reward_scaling, (bool, np.bool_)):
            raise ValueError(f"reward_scaling must be True or False, got {reward_scaling!r}")
        self.reward_scaling = bool(reward_scaling)
        self.reward_rms: Optional[Dict[str, RunningMeanStd]] = None  # per agent, built in _setup_model
        self._running_returns: Optional[Dict[str, np.ndarray]] = None
        if train_precision not in TRAIN_PRECISIONS:
            raise ValueError(f"train_precision must be one of {TRAIN_PRECISIONS}, got {train_precision!r}")
        self.train_precision = train_precision
        self.sigma_schedule = _check_sigma_schedule(sigma_schedule)
        if self.sigma_schedule is not None and set(self.sigma_schedule) == set(SIGMA_SCHEDULE_KEYS) and "log_std_init" in (policy_kwargs or {}):
            raise ValueError("sigma_schedule sets every agent's σ from the first update on, so policy_kwargs['log_std_init'] "
                             "would have no effect: give one of them")
        if self.shield is not None and self.env is not None and self.shield.agent not in self.action_space.spaces:
            raise ValueError(f"shield filters the {self.shield.agent!r} agent's actions; this env's agents are {list(self.action_space.spaces)}")
        if not isinstance(cost_info_key, str) or not cost_info_key:
            raise ValueError(f"cost_info_key must be a non-empty string (an info entry), got {cost_info_key!r}")
        self.cost_info_key = cost_info_key
        self.bc_coef = _check_bc_coef(bc_coef)  # resolved per agent in _setup_model
        self.demo_coef = _check_bc_coef(demo_coef, "demo_coef")  # resolved per agent in _setup_model
        if isinstance(demo_decay, bool) or not isinstance(demo_decay, (int, float, np.integer, np.floating)) or not 0 < demo_decay <= 1:
            raise ValueError(f"demo_decay must be a number in (0, 1] (the demonstration weight's factor per update), got {demo_decay!r}")
        self.demo_decay = float(demo_decay)
        self.demonstrations = demonstrations  # checked against the env's spaces in _setup_model
        self._demo_digest: Optional[str] = None
        self.cost_constraints = cost_constraints  # checked against the env's agents in _setup_model
        self.lagrange_multipliers: Optional[Dict[str, float]] = None  # set in _setup_model; load() brings the saved ones
        self.n_updates_done = 0  # k of Eq. (24): completed updates
        self.view_spec = view_spec_of(self.env)  # a single-agent view (baselines): evaluation rebuilds it
        self.env_options = self._read_env_options()  # what the model depends on beyond its spaces: evaluation's defaults
        if _init_setup_model:
            self._setup_model()

    # ==========================================================================================
    def _setup_model(self) -> None:
        sizes = (("n_steps", self.n_steps), ("batch_size", self.batch_size))
        sizes += (("n_epochs", self.n_epochs),) if self.gradient_steps is None else ()
        for name, v in sizes:
            check_int(name, v, minimum=1)
        if self.env is not None and self.batch_size > self.n_steps * self.n_envs:
            raise ValueError(
                f"batch_size ({self.batch_size}) must not exceed the buffer n_steps * n_envs ({self.n_steps * self.n_envs})"
            )
        self._setup_lr_schedule()
        self.critic_lr_schedule = FloatSchedule(self.critic_learning_rate)
        self.clip_range_schedule = FloatSchedule(self.clip_range)
        self.set_random_seed(self.seed)
        self._fill_net_arch()
        self.policy = self.policy_class(
            self.observation_space,
            self.action_space,
            self.lr_schedule,
            critic_lr_schedule=self.critic_lr_schedule,
            **self.policy_kwargs,
        ).to(self.device)
        self.agents = self.policy.agents
        self.cost_constraints = _check_cost_constraints(self.cost_constraints, self.agents)
        if self.cost_constraints is None:
            self.lagrange_multipliers = None
        elif getattr(self, "lagrange_multipliers", None) is None:
            self.lagrange_multipliers = {c: spec["init"] for c, spec in self.cost_constraints.items()}
        elif set(self.lagrange_multipliers) != set(self.cost_constraints):
            raise ValueError(f"lagrange_multipliers {sorted(self.lagrange_multipliers)} do not match cost_constraints "
                             f"{sorted(self.cost_constraints)}")
        self._sigma_plan = _sigma_plans(self.sigma_schedule, self.agents)
        if self._sigma_plan:
            kwargs = self.policy_kwargs or {}
            own = {a for a in self._sigma_plan if "log_std_init" in (kwargs.get("agent_kwargs") or {}).get(a, {})}
            if own or ("log_std_init" in kwargs and set(self._sigma_plan) == set(self.agents)):
                raise ValueError(f"sigma_schedule sets the σ of {sorted(own or self._sigma_plan)} from the first update on, so "
                                 "their log_std_init would have no effect: give one of them")
            for agent in self._sigma_plan:
                policy = self.policy.policies[agent]
                if not hasattr(policy, "log_std"):
                    raise ValueError("sigma_schedule needs agents with a state-independent Gaussian log-std (SB3's DiagGaussian), "
                                     f"{agent!r} has none")
                policy.log_std.requires_grad_(False)  # set by the schedule, not learned (Adam skips it)
            self._apply_sigma_schedule(self.n_updates_done)
        self.rollout_buffer = {
            a: RolloutBuffer(  # what the agent's networks read: its observation, or the joint one for a central critic
                self.n_steps, self.policy.input_space(a) if hasattr(self.policy, "input_space") else self.observation_space[a],
                self.action_space[a], device=self.device,
                gamma=self.gamma, gae_lambda=self.gae_lambda, n_envs=self.n_envs,
            )
            for a in self.agents
        }
        self.guidance = Guidance(
            self.guidance_mode, GuidanceSchedule(self.k_g, self.guidance_p0, self.guidance_span), self.guidance_agents
        )
        if self.guidance_mode != "none" and self.expert_config is None and self._expert_instance is None:
            raise ValueError(f"guidance={self.guidance_mode!r} needs an expert (expert=...), or use guidance='none'")
        self.expert: Optional[ExpertPolicy] = None
        if self.guidance_mode != "none":
            inst = self._expert_instance
            if inst is not None:
                self.expert_config = inst.to_config()
            try:
                self.expert = inst if inst is not None and inst.n_envs == self.n_envs else make_expert(self.expert_config, self.n_envs)
            except ValueError as e:
                if not getattr(self, "_lenient_expert", False):
                    raise
                # load(): a model can predict and evaluate without its expert (e.g. one defined in
                # a user's script); guided learning asks for it (load(..., expert=...)).
                warnings.warn(f"the saved expert could not be rebuilt ({e}); pass load(..., expert=...) to continue guided learning")
                self.expert = None
            unknown = [a for a in (self.expert.agents if self.expert is not None else ()) if a not in self.agents]
            if unknown:
                raise ValueError(f"the expert acts for {unknown}, which the env's action space does not have")
        self.residual_expert: Optional[ExpertPolicy] = None
        if getattr(self, "residual_config", None) is not None:
            inst = getattr(self, "_residual_instance", None)
            self.residual_expert = inst if inst is not None and inst.n_envs == self.n_envs else make_expert(self.residual_config, self.n_envs)
            unknown = [a for a in self.residual_expert.agents if a not in self.agents]
            if unknown:
                raise ValueError(f"the residual's prior acts for {unknown}, which the env's action space does not have")
        if getattr(self, "_guidance_rng", None) is None:  # load() brings the saved generator
            self._guidance_rng = np.random.default_rng(self.seed)
        self._expert_infos: Optional[List[Dict[str, Any]]] = None
        # envs whose running episode began without an expert reset (the update it began in was
        # not guided, or it began on a guided rollout's last step before an unguided update): a
        # guided rollout resets the expert there first
        self._expert_stale: Optional[np.ndarray] = None
        self.relabeller = self._make_relabeller()
        self._her_data: Optional[Dict[str, th.Tensor]] = None
        self._bc = self._resolve_bc_coef()
        self._demos = self._resolve_demonstrations()
        self._expert_steps: Optional[np.ndarray] = None  # (n_steps, n_envs): the rollout's expert-executed steps
        if self.reward_scaling and getattr(self, "reward_rms", None) is None:  # load() brings the saved ones
            self.reward_rms = {a: RunningMeanStd(shape=()) for a in self.agents}
        self._set_precision()

    def _weights_by_agent(self, name: str, weight, default_agents: Sequence[str]) -> Dict[str, float]:
        """A weight given as one number (for ``default_agents``) or ``{agent: number}``, as
        ``{agent: weight > 0}``; agents the env lacks are refused."""
        if isinstance(weight, dict):
            unknown = [a for a in weight if a not in self.agents]
            if unknown:
                raise ValueError(f"{name} names agents {unknown}; this env's agents are {list(self.agents)}")
            return {a: v for a, v in weight.items() if v > 0}
        return {a: weight for a in default_agents} if weight > 0 else {}

    def _resolve_bc_coef(self) -> Dict[str, float]:
        """``{agent: coefficient > 0}`` of the imitation term, checked against the agents and the guidance."""
        bc = getattr(self, "bc_coef", 0.0)  # a model saved before the option loads without it
        guided = tuple(self.guidance.agents or (self.expert.agents if self.expert is not None else self.agents))
        chosen = self._weights_by_agent("bc_coef", bc, guided)
        if chosen and self.guidance_mode != "tesg":
            raise ValueError(f"bc_coef imitates the actions the expert executed, which only TESG switching stores (guidance='tesg'); "
                             f"guidance is {self.guidance_mode!r}: set bc_coef=0")
        unguided = [a for a in chosen if a not in guided]
        if unguided:
            raise ValueError(f"bc_coef names {unguided}, for which the expert does not act (guided agents: {list(guided)})")
        return chosen

    def _wants_demos(self) -> bool:
        coef = getattr(self, "demo_coef", 0.0)
        return any(v > 0 for v in coef.values()) if isinstance(coef, dict) else coef > 0

    def _resolve_demonstrations(self) -> Optional[Dict[str, Any]]:
        """``{"observations": {agent: tensor} for every agent, "actions": {agent: (tensor, demo_coef)}}``
        for the agents with a demonstration weight, or None where the model has none; checks the
        set against the env's spaces and, for a loaded model, against the digest of the set it was
        trained with."""
        from .demonstrations import check_demonstrations, digest, load_demonstrations

        coef = getattr(self, "demo_coef", 0.0)  # a model saved before the option loads without it
        demos = getattr(self, "demonstrations", None)
        if isinstance(demos, (str, os.PathLike)):
            demos = load_demonstrations(demos)
        if demos is None:
            self._weights_by_agent("demo_coef", coef, ())  # names only this env's agents
            if self._wants_demos() and getattr(self, "_demo_digest", None) is None:
                raise ValueError("demo_coef > 0 needs demonstrations: DualPPO(..., demonstrations={agent: {'observations', "
                                 "'actions'}} or a .npz path; sb3_dacmp.dual_ppo.demonstrations.collect_demonstrations makes one)")
            return None  # a loaded model predicts without them; learn() asks for them (_demos_or_fail)
        demos = check_demonstrations(demos, self.observation_space.spaces, self.action_space.spaces)
        chosen = self._weights_by_agent("demo_coef", coef, tuple(demos["actions"]))
        missing = [a for a in chosen if a not in demos["actions"]]
        if missing:
            raise ValueError(f"demo_coef weighs {missing}, for which the demonstrations hold no actions (they hold {sorted(demos['actions'])})")
        saved = getattr(self, "_demo_digest", None)
        got = digest(demos)
        if saved is not None and saved != got:
            raise ValueError("these demonstrations are not the set this model was trained with (their digest differs); "
                             "pass the run's own set, e.g. runs/NAME/demonstrations.npz")
        self._demo_digest = got
        self.demonstrations = None  # not pickled into the model's zip: its digest is
        return {"observations": {a: th.as_tensor(x, device=self.device) for a, x in demos["observations"].items()},
                "actions": {a: (th.as_tensor(demos["actions"][a], device=self.device), chosen[a]) for a in chosen}}

    def _set_precision(self) -> None:
        """Resolve ``train_precision`` for this model's device, and say which was chosen."""
        chosen = resolve_train_precision(self.train_precision, self.device)
        self._train_dtype = th.bfloat16 if chosen == "bf16" else None
        if self.train_precision != "auto":
            why = "as asked"
        else:
            why = "auto: this device runs bf16 matrix products natively" if chosen == "bf16" else "auto: no native bf16 on this device"
        message = (f"DualPPO gradient steps in {chosen} ({why})"
                   + ("; master weights, optimiser state, losses, ratios, advantages and targets in fp32" if chosen == "bf16" else ""))
        logging.getLogger("sb3_dacmp").info(message)
        if self.verbose >= 1:
            print(message)

    def _autocast(self):
        """The context of a gradient step's forward pass: bf16 autocast, or nothing (fp32)."""
        if self._train_dtype is None:
            return contextlib.nullcontext()
        return th.autocast(device_type=self.device.type, dtype=self._train_dtype)

    @th.no_grad()
    def _old_log_prob(self, agent: str, observations: th.Tensor, actions: th.Tensor, chunk: int) -> th.Tensor:
        """The log-probabilities of ``actions`` under the current (rollout) policy, computed as a
        gradient step computes them. With bf16 the stored rollout log-probabilities (fp32
        inference) differ from the training precision's by more than PPO's clip cares to see, so
        the ratio of the first gradient step would not be 1; recomputing them in the training
        precision from the same parameters is the same π_old, in the same numerics."""
        out = []
        for start in range(0, len(actions), chunk):
            with self._autocast():
                _, log_prob, _ = self.policy.evaluate_actions(agent, observations[start:start + chunk], actions[start:start + chunk])
            out.append(log_prob.float())
        return th.cat(out)

    def reward_scale(self, agent: str) -> float:
        """The divisor of ``agent``'s rewards (1.0 without ``reward_scaling``): the running std of
        its discounted return."""
        if not self.reward_scaling:
            return 1.0
        return float(np.sqrt(self.reward_rms[agent].var + 1e-8))

    def _track_returns(self, rewards: Dict[str, np.ndarray], dones: np.ndarray) -> None:
        """Update each agent's running return statistic with one step of raw rewards (as
        VecNormalize does: R <- gamma R + r, the statistic updated, R zeroed at episode ends)."""
        if self._running_returns is None or len(next(iter(self._running_returns.values()))) != self.n_envs:
            self._running_returns = {a: np.zeros(self.n_envs) for a in self.agents}
        for a in self.agents:
            ret = self._running_returns[a] * self.gamma + rewards[a]
            self.reward_rms[a].update(ret)
            ret[dones] = 0.0
            self._running_returns[a] = ret

    def _aggregate_episodes(self):
        """The env's ``aggregate_metrics(episodes) -> {name: value}`` over its ``info["episode_metrics"]``
        records, or :func:`mean_episode_fields` for an env that defines none."""
        try:
            fn = self.env.get_attr("aggregate_metrics", indices=[0])[0]
        except AttributeError:
            fn = None
        return fn if callable(fn) else mean_episode_fields

    def _make_relabeller(self):
        arg = self._relabeller_arg
        if arg != "auto":
            rel = arg
        elif self.env is None:
            return None
        else:
            try:
                rel = self.env.get_attr("relabeller", indices=[0])[0]
            except AttributeError:
                rel = None
        if rel is not None and rel.agent not in self.agents:
            raise ValueError(f"the relabeller acts for agent {rel.agent!r}, which the env does not have")
        vn = unwrap_vec_normalize(self.env) if self.env is not None else None
        if rel is not None and vn is not None and vn.norm_obs and self.her_updates > 0:
            raise ValueError(
                "hindsight relabelling needs raw observations, which VecNormalize(norm_obs=True) hides; use "
                "VecNormalize(norm_obs=False) (DualAgentPolicy normalises each agent's observations itself), "
                "or turn relabelling off with relabeller=None or her_updates=0")
        return rel

    def _check_scalar_reward(self, env_rewards, infos) -> None:
        """Once per model: the env's scalar reward should be the sum of the agents' rewards (as
        ``SpaceManipulator-v0`` returns it). If it is not, something — typically a reward wrapper —
        changed it, and that change has no effect here: DualPPO trains on ``info["rewards"]``."""
        self._reward_checked = True
        try:
            total = np.array([sum(info["rewards"].values()) for info in infos], dtype=np.float64)
        except (KeyError, AttributeError, TypeError):
            raise ValueError("DualPPO needs each agent's reward in info['rewards'] = {agent: float}; the env's infos lack it") from None
        if not np.allclose(np.asarray(env_rewards, np.float64), total, rtol=1e-4, atol=1e-4):
            warnings.warn("the env's scalar reward differs from the sum of info['rewards'] (a reward wrapper?): DualPPO "
                          "trains each agent on its own info['rewards'][agent], so a change to the scalar reward has no effect")

    def _check_env(self, env) -> None:
        """Refuse wrappers whose effect DualPPO would silently bypass."""
        vn = unwrap_vec_normalize(env) if env is not None else None
        if vn is not None and vn.norm_reward:
            raise ValueError(
                "DualPPO trains each agent on its own reward from info['rewards'], so VecNormalize(norm_reward=True) "
                "would have no effect; use VecNormalize(norm_reward=False) (each agent's critic fits its own reward scale)")

    def set_env(self, env, force_reset: bool = True) -> None:
        self._check_env(env)
        if isinstance(env, VecEnv) and not is_vecenv_wrapped(env, VecMonitor):
            env = VecMonitor(env)  # as __init__ does: rollout/ep_* need episode infos
        spec = view_spec_of(env)
        if spec != getattr(self, "view_spec", None):
            raise ValueError(f"the env's view {spec} differs from the one this model was trained on ({getattr(self, 'view_spec', None)})")
        super().set_env(env, force_reset)
        self.relabeller = self._make_relabeller()

    # ==========================================================================================
    # Exact resume
    # ==========================================================================================
    def _vec_monitor(self) -> Optional[VecMonitor]:
        """The VecMonitor layer of the env (``__init__`` and ``set_env`` add one), or None."""
        layer = self.env
        while layer is not None and not isinstance(layer, VecMonitor):
            layer = getattr(layer, "venv", None)
        return layer

    def _in_flight_state(self) -> Dict[str, Any]:
        """What a run holds between updates besides its parameters: the random streams (torch,
        NumPy, guidance), the episodes in flight (last observations, the expert's plans and
        integrators, the env's own state where the env can give it, VecMonitor's counters)."""
        base = self._base_env() if self.env is not None else None
        env_state = base.get_state() if base is not None and hasattr(base, "get_state") else None
        mon = None
        layer = self._vec_monitor()
        if layer is not None:
            mon = {k: np.copy(getattr(layer, k)) for k in ("episode_returns", "episode_lengths")}
            mon["episode_count"] = layer.episode_count
        return {
            "torch_rng": th.get_rng_state(),
            "numpy_rng": np.random.get_state(),
            "last_obs": self._last_obs,
            "last_episode_starts": self._last_episode_starts,
            "expert_infos": self._expert_infos,
            "expert_stale": None if self._expert_stale is None else self._expert_stale.copy(),
            "expert": self.expert.get_state() if self.expert is not None else None,
            "residual": self.residual_expert.get_state() if getattr(self, "residual_expert", None) is not None else None,
            "env": env_state,
            "monitor": mon,
        }

    def save(self, path, exclude=None, include=None) -> None:
        """SB3's ``save``, with the in-flight state of the run added (``_in_flight_state``) so
        that ``DualPPO.load(path, env, resume=True)`` continues it exactly."""
        self._resume_state = self._in_flight_state()
        try:
            raw = io.BytesIO()
            super().save(raw, exclude=exclude, include=include)
        finally:
            del self._resume_state
        _write_deflated(raw, path)

    def _resume(self) -> None:
        state = self.__dict__.pop("_resume_state", None)
        if state is None:
            raise ValueError("this file holds no in-flight state (saved before resumable checkpoints); load without resume=True")
        if self.env is None:
            raise ValueError("resume=True needs the env to continue on: DualPPO.load(path, env=..., resume=True)")
        if state["env"] is None:
            raise ValueError("the run was saved on an env without get_state(), so its episodes in flight cannot be "
                             "restored; load without resume=True (the env is reset)")
        base = self._base_env()
        if not hasattr(base, "set_state"):
            raise ValueError(f"{type(base).__name__} has no set_state(); resume needs the env type the run was saved on")
        base.set_state(state["env"])
        layer = self._vec_monitor()
        if state["monitor"] is not None and layer is not None:
            layer.episode_returns, layer.episode_lengths = state["monitor"]["episode_returns"], state["monitor"]["episode_lengths"]
            layer.episode_count = state["monitor"]["episode_count"]
        self._last_obs = state["last_obs"]
        self._last_episode_starts = state["last_episode_starts"]
        self._expert_infos = state["expert_infos"]
        stale = state.get("expert_stale")  # absent from runs saved before it existed: they reset while guided
        self._expert_stale = (np.zeros(self.n_envs, bool) if self._expert_infos is not None else None) if stale is None else stale.copy()
        if self.expert is not None and state["expert"] is not None:
            self.expert.set_state(state["expert"])
        if self.residual_expert is not None:
            if state.get("residual") is None:
                raise ValueError("this model has a residual prior but its checkpoint holds no prior state to resume")
            self.residual_expert.set_state(state["residual"])
        th.set_rng_state(state["torch_rng"])
        np.random.set_state(state["numpy_rng"])

    def _excluded_save_params(self) -> List[str]:
        # Saved besides SB3's: _guidance_rng (its draws continue after load), _relabeller_arg
        # (None stays None, a custom relabeller is pickled), _resume_state (``save``).
        return super()._excluded_save_params() + ["expert", "_expert_instance", "guidance", "_expert_infos", "_expert_stale", "timings", "_reward_checked",
                                                      "relabeller", "_her_data", "_lenient_expert", "rollout_stats",
                                                      "_train_dtype", "_legacy_options", "_sigma_plan", "_bc", "_expert_steps",
                                                      "demonstrations", "_demos", "residual_expert", "_residual_instance"]

    def _get_torch_save_params(self) -> Tuple[List[str], List[str]]:
        return ["policy"] + [f"policy.policies.{a}.optimizer" for a in self.policy.agents], []

    def _update_learning_rate(self, optimizers) -> None:
        actor, critic = self.lr_schedule(self._current_progress_remaining), self.critic_lr_schedule(self._current_progress_remaining)
        self.logger.record("train/learning_rate", actor)
        self.logger.record("train/critic_lr", critic)
        for opt in optimizers:
            for group in opt.param_groups:
                group["lr"] = critic if group.get("name") == "critic" else actor

    # ==========================================================================================
    def _read_env_options(self) -> Optional[Dict[str, Any]]:
        """The training env's ``model_options`` (the options a model depends on that its spaces do
        not show, e.g. ``SpaceManipulator-v0``'s ``goal_choice``), or None where the env has none."""
        if self.env is None:
            return None
        base = self._base_env()
        options = getattr(base, "model_options", None)
        if options is None and hasattr(base, "get_attr"):  # a DummyVecEnv / SubprocVecEnv of Gymnasium envs
            try:
                options = base.get_attr("model_options", [0])[0]
            except AttributeError:
                options = None
        return dict(options) if isinstance(options, Mapping) else None

    def _base_env(self) -> VecEnv:
        """The task's own vector env, found by interface: the outermost layer whose class defines
        ``get_state`` and ``set_state`` (the task's resumable state: ``SpaceManipulatorVecEnv``, or
        a view over it such as ``envs.wrappers.AgentView``), else the innermost vector env; its
        ``reset_infos`` are the task's. Generic wrappers (SB3's VecMonitor, VecNormalize, a
        user's) between it and the algorithm pass the actions and infos on."""
        layer = self.env
        while isinstance(layer, VecEnvWrapper) and not (_defines(layer, "get_state") and _defines(layer, "set_state")):
            layer = layer.venv
        return layer

    def _reset_expert(self, indices, infos) -> None:
        if self.expert is None:
            return
        for i in indices:
            self.expert.reset(int(i), infos[i])

    def sigma_at(self, k: int, agent: Optional[str] = None) -> Optional[float]:
        """The scheduled σ of ``agent`` before update ``k``; None where its σ is learned (no
        ``sigma_schedule``, or one that does not name it). ``agent`` may be left out when one
        schedule sets every agent's σ."""
        plan = self._sigma_plan
        if agent is None:
            if self.sigma_schedule is not None and set(self.sigma_schedule) != set(SIGMA_SCHEDULE_KEYS):
                raise ValueError(f"sigma_schedule is per agent ({sorted(self.sigma_schedule)}): name the agent")
            sched = next(iter(plan.values()), None)
        else:
            if agent not in self.agents:
                raise ValueError(f"agent must be one of {list(self.agents)}, got {agent!r}")
            sched = plan.get(agent)
        if sched is None:
            return None
        frac = min(k, sched["updates"]) / sched["updates"]
        return float(sched["start"] * (sched["end"] / sched["start"]) ** frac)

    def set_sigma(self, sigma: float, agents: Optional[Sequence[str]] = None) -> None:
        """Set the action σ (all joints) of ``agents`` (default: every agent) to ``sigma``."""
        if not (sigma > 0 and np.isfinite(sigma)):
            raise ValueError(f"sigma must be a finite value > 0, got {sigma!r}")
        with th.no_grad():
            for agent in (self.agents if agents is None else agents):
                self.policy.policies[agent].log_std.fill_(float(np.log(sigma)))

    def _apply_sigma_schedule(self, k: int) -> None:
        for agent in self._sigma_plan:
            self.set_sigma(self.sigma_at(k, agent), [agent])

    def collect_rollouts(self, env: VecEnv, callback: BaseCallback, rollout_buffer, n_rollout_steps: int) -> bool:
        assert self._last_obs is not None, "No previous observation was provided"
        self._apply_sigma_schedule(self.n_updates_done)  # the rollout and its update use one σ
        self.policy.set_training_mode(False)
        for buf in rollout_buffer.values():
            buf.reset()
        callback.on_rollout_start()
        k = self.n_updates_done
        guided = self.guidance_mode != "none" and self.guidance.active(k)
        if guided and self.expert is None:
            raise RuntimeError(
                f"guidance {self.guidance_mode!r} is active at update {k} but the expert {self.expert_config!r} "
                "could not be built; load the model with DualPPO.load(path, env, expert=<ExpertPolicy>)"
            )
        prior = self.residual_expert
        if self._expert_infos is None:  # first rollout after reset(): episodes just started
            self._expert_infos = [dict(i) for i in self._base_env().reset_infos]
            self._expert_stale = np.ones(self.n_envs, bool)
            if prior is not None:
                for i in range(self.n_envs):
                    prior.reset(i, self._expert_infos[i])
        if guided and self._expert_stale.any():  # an expert that plans at reset (RRT*, an optimiser) plans only where it will act
            stale = np.flatnonzero(self._expert_stale)
            self._reset_expert(stale, self._expert_infos)
            self._expert_stale[stale] = False
        # episodes that end on this rollout's last step begin in the next update: plan for them
        # only if that update is guided too
        guided_next = guided and self.guidance.active(k + 1)
        record = None
        if self.relabeller is not None and k < self.her_updates:
            agent = self.relabeller.agent
            central = agent in getattr(self.policy, "central_agents", ())  # its critic reads the others' observations too
            others = {a: self.observation_space[a].shape[0] for a in self.agents if a != agent} if central else None
            record = HindsightRecorder(self.relabeller, n_rollout_steps, self.n_envs, self.observation_space[agent].shape[0], others)
        self._her_data = None
        self._expert_steps = np.zeros((n_rollout_steps, self.n_envs), bool) if guided and self._bc else None
        expert_share, episodes, terms = [], [], {}
        shield_acted = 0
        scaling = self.reward_scaling
        constraints = self.cost_constraints
        cost_sums = {c: 0.0 for c in constraints or ()}
        penalties = {a: np.zeros((n_rollout_steps, self.n_envs), np.float32) for a in self.agents} if constraints else None
        # timeout bootstraps, in the critic's units: added to the rewards once they are scaled
        boot = {a: np.zeros((n_rollout_steps, self.n_envs), np.float32) for a in self.agents}
        timer = {"inference": 0.0, "expert": 0.0, "env": 0.0}
        # the task's env may take the batch of actions as arrays (the wrappers between pass them on)
        action_batch = getattr(self._base_env(), "accepts_action_batch", False) is True
        n_steps = 0
        while n_steps < n_rollout_steps:
            t0 = time.perf_counter()
            raw = self._last_obs
            self.policy.update_normalizers(raw)
            with th.no_grad():
                obs_t = self.policy.agent_obs(raw)
                actions_t, values, log_probs = self.policy(obs_t)
            actions = {a: v.cpu().numpy() for a, v in actions_t.items()}
            executed, share = actions, np.zeros(self.n_envs)
            t1 = time.perf_counter()
            timer["inference"] += t1 - t0
            if guided:
                proposal = self.expert.act(self._expert_infos)
                timer["expert"] += time.perf_counter() - t1
                executed, share = self.guidance.mix(k, actions, proposal, self._guidance_rng)
            if self.shield is not None:  # the shield says which agent it filters, at which info entry
                agent = self.shield.agent
                space = self.action_space[agent]
                state = np.stack([np.asarray(info[self.shield.state_key], float) for info in self._expert_infos])
                safe, acted = self.shield(state, np.clip(executed[agent], space.low, space.high))
                shield_acted += int(acted.sum())
                if acted.any():
                    executed = {**executed, agent: np.where(acted[:, None], safe, executed[agent]).astype(np.float32)}
            if self.guidance_mode != "linear":  # TESG and the shield train on the executed action
                with th.no_grad():  # its log-probability under the current policy
                    for a in executed:
                        if executed[a] is not actions[a]:
                            act_t = th.as_tensor(executed[a], device=self.device).float()
                            _, lp, _ = self.policy.evaluate_actions(a, obs_t[a], act_t)
                            log_probs[a] = lp
            expert_share.append(share.mean())
            if self._expert_steps is not None:
                self._expert_steps[n_steps] = share > 0  # TESG: 1 where the expert's action was executed
            sent = executed
            if prior is not None:  # residual: the prior's action added to the agent's
                t3 = time.perf_counter()
                sent = self.residual_actions(executed, self._expert_infos)
                timer["residual"] = timer.get("residual", 0.0) + time.perf_counter() - t3
            if action_batch:  # the env takes the arrays themselves
                env_actions = {a: np.clip(sent[a], self.action_space[a].low, self.action_space[a].high) for a in self.agents}
            else:  # SB3's form: one action dict per env
                env_actions = [{a: np.clip(sent[a][i], self.action_space[a].low, self.action_space[a].high) for a in self.agents}
                               for i in range(self.n_envs)]
            t2 = time.perf_counter()
            new_obs, env_rewards, dones, infos = env.step(env_actions)
            timer["env"] += time.perf_counter() - t2
            if not getattr(self, "_reward_checked", False):
                self._check_scalar_reward(env_rewards, infos)
            if record is not None:
                record.record(n_steps, raw, self._last_episode_starts, infos, dones)
            self.num_timesteps += self.n_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            n_steps += 1

            rewards = {a: np.array([info["rewards"][a] for info in infos], dtype=np.float32) for a in self.agents}
            if constraints:
                self._price_costs(infos, rewards, cost_sums, penalties, n_steps - 1)
            if scaling:
                self._track_returns(rewards, dones)
            for info in infos:
                for a, tt in info.get("reward_terms", {}).items():
                    for name, v in tt.items():
                        terms.setdefault(f"{a}/{name}", []).append(v)
            done_idx = np.flatnonzero(dones)
            for i in done_idx:
                info = infos[i]
                if "episode_metrics" in info:
                    episodes.append(info["episode_metrics"])
                if info.get("terminal_observation") is not None and info.get("TimeLimit.truncated", False):
                    term = self.policy.agent_obs({a: np.asarray(info["terminal_observation"][a])[None] for a in self.agents})
                    with th.no_grad():
                        for a in self.agents:
                            boot[a][n_steps - 1, i] += self.gamma * float(self.policy.predict_values(a, term[a])[0, 0])
            # TESG trains on the executed action (the agent's or the expert's, Eq. 23); linear
            # blending (Eq. 22) executes the blend but trains the agent on its own output a_theta.
            stored = actions if self.guidance_mode == "linear" else executed
            for a in self.agents:
                rollout_buffer[a].add(obs_t[a].cpu().numpy(), stored[a], rewards[a], self._last_episode_starts, values[a], log_probs[a])
            self._last_obs = new_obs
            self._last_episode_starts = dones
            # the expert sees the latest info; new episodes start from their reset info
            self._expert_infos = list(infos)
            if len(done_idx):
                resets = self._base_env().reset_infos
                for i in done_idx:
                    self._expert_infos[i] = resets[i]
                    if prior is not None:
                        prior.reset(int(i), resets[i])
                if guided if n_steps < n_rollout_steps else guided_next:  # once guidance has ended the expert rests
                    t3 = time.perf_counter()
                    self._reset_expert(done_idx, self._expert_infos)
                    timer["expert"] += time.perf_counter() - t3
                else:
                    self._expert_stale[done_idx] = True

        scales = {a: self.reward_scale(a) for a in self.agents}  # one per rollout (1.0 without scaling)
        for a in self.agents:  # in float32, as adding the bootstrap at each step was
            buf = rollout_buffer[a]
            buf.rewards[:] = (buf.rewards / np.float32(scales[a]) + boot[a]).astype(np.float32)
            if scaling:
                self.logger.record(f"train/{a}/reward_scale", scales[a])
        with th.no_grad():
            last = self.policy.agent_obs(new_obs)
            for a in self.agents:
                rollout_buffer[a].compute_returns_and_advantage(last_values=self.policy.predict_values(a, last[a]), dones=dones)
        if record is not None:
            t4 = time.perf_counter()
            agent = self.relabeller.agent
            replays = record.relabelled_episodes(rollout_buffer[agent].actions,
                                                 reward_offset=None if penalties is None else -penalties[agent])
            self._her_data = hindsight_samples(replays, self.policy, agent, self.gamma, self.gae_lambda, self.device,
                                               reward_scale=scales[agent])
            timer["relabel"] = time.perf_counter() - t4
        her = self._her_data or {"episodes": 0, "actions": ()}
        # the latest rollout's guidance and episode statistics, also after the logger has dumped them
        self.rollout_stats = {
            "update": k,
            "p": self.guidance.schedule(k) if self.guidance_mode != "none" else 1.0,
            "expert_fraction": float(np.mean(expert_share)),
            "episodes": len(episodes),
            "her_episodes": her["episodes"],
        }
        episode_stats = {}
        if episodes:  # the env's own aggregate of its episodes (the paper's metrics, for the spacecraft)
            episode_stats = {k: v for k, v in self._aggregate_episodes()(episodes).items() if k != "episodes"}
            self.rollout_stats.update(episode_stats)
        if record is not None:
            self.logger.record("her/episodes", her["episodes"])
            self.logger.record("her/transitions", len(her["actions"]))
        if self.shield is not None:
            self.rollout_stats["shield_fraction"] = shield_acted / (n_steps * self.n_envs)
            self.logger.record("rollout/shield_fraction", self.rollout_stats["shield_fraction"])
        if constraints:
            self._update_multipliers({c: v / (n_steps * self.n_envs) for c, v in cost_sums.items()})
        self.logger.record("guidance/p", self.rollout_stats["p"])
        self.logger.record("guidance/expert_fraction", self.rollout_stats["expert_fraction"])
        self.timings = {f"rollout_{k}_s": v for k, v in timer.items()}
        for name, v in timer.items():
            self.logger.record(f"time/{name}_s", v)
        for key, value in episode_stats.items():
            self.logger.record(f"rollout/{key}", value)
        for name, vals in terms.items():
            self.logger.record(f"reward/{name}", float(np.mean(vals)))
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    def _price_costs(self, infos, rewards: Dict[str, np.ndarray], cost_sums: Dict[str, float],
                     penalties: Dict[str, np.ndarray], t: int) -> None:
        """Step ``t``: read each constrained cost from the infos, subtract λ c from the named
        agents' rewards (in place), keep the penalty (for relabelled episodes) and the cost sum."""
        key = self.cost_info_key
        for c, spec in self.cost_constraints.items():
            try:
                cost = np.array([float(info[key][c]) for info in infos], dtype=np.float32)
            except (KeyError, TypeError):
                raise ValueError(f"cost_constraints names the cost {c!r}, but the env's infos have no info[{key!r}][{c!r}] "
                                 f"(a dict of per-step costs); set cost_info_key to the entry that holds them") from None
            cost_sums[c] += float(cost.sum())
            lam = np.float32(self.lagrange_multipliers[c])
            for a in spec["agents"]:
                rewards[a] -= lam * cost
                penalties[a][t] += lam * cost

    def _update_multipliers(self, mean_costs: Dict[str, float]) -> None:
        """The dual step after a rollout: λ_c ← max(0, λ_c + lr (J_c − limit))."""
        self.rollout_stats["lambdas"] = dict(self.lagrange_multipliers)  # the prices this rollout paid
        for c, j in mean_costs.items():
            spec = self.cost_constraints[c]
            self.logger.record(f"constraints/{c}_cost", j)
            self.logger.record(f"constraints/{c}_lambda", self.lagrange_multipliers[c])  # the price this rollout paid
            self.lagrange_multipliers[c] = max(0.0, self.lagrange_multipliers[c] + spec["lr"] * (j - spec["limit"]))
        self.rollout_stats["costs"] = dict(mean_costs)

    # ==========================================================================================
    def train(self) -> None:
        t0 = time.perf_counter()
        self.timings = dict(getattr(self, "timings", {}))
        self.policy.set_training_mode(True)
        self._update_learning_rate(list(self.policy.optimizers().values()))
        clip_range = self.clip_range_schedule(self._current_progress_remaining)
        if not clip_range > 0:
            raise ValueError(f"the clip_range schedule gave {clip_range!r} at progress {self._current_progress_remaining:.3f}; "
                             "PPO's clip epsilon must be > 0")
        for agent in self.agents:
            self._train_agent(agent, clip_range)
        self.n_updates_done += 1
        self._n_updates += self.gradient_steps or self.n_epochs
        self.logger.record("train/n_updates", self.n_updates_done, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)
        self.timings = dict(getattr(self, "timings", {}), update_s=time.perf_counter() - t0)
        self.logger.record("time/update_s", self.timings["update_s"])

    def _train_agent(self, agent: str, clip_range: float) -> None:
        buf: RolloutBuffer = self.rollout_buffer[agent]
        opt = self.policy.policies[agent].optimizer
        params = list(self.policy.policies[agent].parameters())
        # "separate": each parameter group (actor, critic) clipped on its own
        clip_sets = [g["params"] for g in opt.param_groups] if self.grad_clip == "separate" else [params]
        pg_losses, value_losses, entropy_losses, clip_fractions, kls = [], [], [], [], []
        grad_norms = {g.get("name", str(k)): [] for k, g in enumerate(opt.param_groups)}  # before clipping
        self.timings.pop(f"bc_loss_{agent}", None)
        self.timings.pop(f"demo_loss_{agent}", None)
        coef = self._bc.get(agent, 0.0) if self._expert_steps is not None else 0.0
        if coef:  # the imitation term needs the order of the shuffle SB3's get() draws next
            rng_state = np.random.get_state()
            order = np.random.permutation(buf.buffer_size * buf.n_envs)
            np.random.set_state(rng_state)
        data_all = next(buf.get(None))._asdict()  # the whole buffer, flattened and shuffled
        extra = self._her_data if self.relabeller is not None and agent == self.relabeller.agent else None
        if extra is not None:
            data_all = {key: th.cat([v, extra[key]]) for key, v in data_all.items()}
        # the imitation term's samples: the real rollout's expert-executed steps (never relabelled
        # ones: the expert acted for another goal), flattened as SB3's buffer flattens (env-major)
        # and in the order of the shuffle above
        demo = None
        if coef:
            flat = self._expert_steps.swapaxes(0, 1).reshape(-1)[order]
            if not np.array_equal(buf.actions[order], data_all["actions"][: len(order)].cpu().numpy()):
                raise RuntimeError("the rollout buffer's samples are not in the order bc_coef expects (SB3's RolloutBuffer.get changed?)")
            demo = th.as_tensor(flat, device=self.device)
            if extra is not None:
                demo = th.cat([demo, th.zeros(len(extra["actions"]), dtype=th.bool, device=self.device)])
        bc_losses, bc_terms = [], []
        demos = getattr(self, "_demos", None)
        demo_set = demos["actions"].get(agent) if demos else None  # (actions, demo_coef) where this agent imitates
        demo_weight = demo_set[1] * self.demo_decay ** self.n_updates_done if demo_set is not None else 0.0
        demo_losses: List[float] = []
        n = len(data_all["actions"])
        batch = self.batch_size
        if extra is not None and self.her_minibatches == "fixed":
            n_mini = -(-buf.buffer_size * buf.n_envs // self.batch_size)  # minibatches per epoch without HER
            batch = -(-n // n_mini)
        if self._train_dtype is not None:
            data_all["old_log_prob"] = self._old_log_prob(agent, data_all["observations"], data_all["actions"], batch)
        first_ratio_dev = None
        steps_left = self.gradient_steps or self.n_epochs * -(-n // batch)
        self.timings[f"gradient_steps_{agent}"] = steps_left  # with relabelled data: more than K
        self.timings[f"minibatch_{agent}"] = batch  # with relabelled data and "fixed": above batch_size
        while steps_left > 0:
            perm = th.as_tensor(np.random.permutation(n), device=self.device)
            for start in range(0, n, batch):
                if steps_left == 0:
                    break
                steps_left -= 1
                idx = perm[start : start + batch]
                data = RolloutBufferSamples(**{key: v[idx] for key, v in data_all.items()})
                with self._autocast():
                    values, log_prob, entropy = self.policy.evaluate_actions(agent, data.observations, data.actions)
                # the loss and everything PPO's clip reads in fp32 (casts are no-ops without autocast)
                values, log_prob = values.float().flatten(), log_prob.float()
                entropy = entropy.float() if entropy is not None else None
                adv = data.advantages
                if self.normalize_advantage and len(adv) > 1:
                    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                ratio = th.exp(log_prob - data.old_log_prob)
                if first_ratio_dev is None:  # parameters still the rollout's: ratio 1 up to rounding
                    first_ratio_dev = float(th.max(th.abs(ratio.detach() - 1)))
                policy_loss = -th.min(adv * ratio, adv * th.clamp(ratio, 1 - clip_range, 1 + clip_range)).mean()
                value_loss = F.mse_loss(data.returns, values)
                entropy_loss = -th.mean(entropy) if entropy is not None else -th.mean(-log_prob)
                loss = policy_loss + self.ent_coef * entropy_loss + self.vf_coef * value_loss
                if demo is not None:
                    mask = demo[idx]
                    if bool(mask.any()):  # squared distance of the actor's mean to the expert's action
                        with self._autocast():
                            mean = self.policy.policies[agent].get_distribution(data.observations[mask]).distribution.mean
                        sq = ((mean.float() - data.actions[mask]) ** 2).sum(dim=-1)
                        bc_term = sq.sum() / len(idx)  # per minibatch sample, as the expert's share of the batch
                        loss = loss + coef * bc_term
                        bc_losses.append(sq.mean().item())
                        bc_terms.append(bc_term.item())
                if demo_set is not None:  # DAPG's term: the actor's mean against a minibatch of demonstrations
                    pick = th.as_tensor(np.random.randint(0, len(demo_set[0]), size=len(idx)), device=self.device)
                    # the network's input as in a rollout: normalised with the current statistics, and
                    # the joint observation where this agent has a central critic
                    demo_in = self.policy.agent_obs({a: x[pick] for a, x in demos["observations"].items()})[agent]
                    with self._autocast():
                        mean = self.policy.policies[agent].get_distribution(demo_in).distribution.mean
                    demo_loss = ((mean.float() - demo_set[0][pick]) ** 2).sum(dim=-1).mean()
                    loss = loss + demo_weight * demo_loss
                    demo_losses.append(demo_loss.item())
                opt.zero_grad()
                loss.backward()
                for k, g in enumerate(opt.param_groups):
                    grads = [q.grad for q in g["params"] if q.grad is not None]
                    if grads:
                        grad_norms[g.get("name", str(k))].append(th.nn.utils.get_total_norm(grads).item())
                for group in clip_sets:
                    th.nn.utils.clip_grad_norm_(group, self.max_grad_norm)
                opt.step()
                with th.no_grad():
                    log_ratio = log_prob - data.old_log_prob
                    kls.append(th.mean((th.exp(log_ratio) - 1) - log_ratio).item())
                pg_losses.append(policy_loss.item())
                value_losses.append(value_loss.item())
                entropy_losses.append(entropy_loss.item())
                clip_fractions.append(th.mean((th.abs(ratio - 1) > clip_range).float()).item())
        ev = explained_variance(buf.values.flatten(), buf.returns.flatten())
        p = f"train/{agent}"
        self.timings[f"first_ratio_dev_{agent}"] = first_ratio_dev
        self.logger.record(f"{p}/first_ratio_dev", first_ratio_dev)
        self.logger.record(f"{p}/policy_loss", float(np.mean(pg_losses)))
        self.logger.record(f"{p}/value_loss", float(np.mean(value_losses)))
        self.logger.record(f"{p}/entropy", float(-np.mean(entropy_losses)))
        self.logger.record(f"{p}/approx_kl", float(np.mean(kls)))
        self.logger.record(f"{p}/clip_frac", float(np.mean(clip_fractions)))
        self.logger.record(f"{p}/explained_var", float(ev))
        if demo_losses:  # the mean squared distance to the demonstrations, and the weight of this update
            self.timings[f"demo_loss_{agent}"] = float(np.mean(demo_losses))
            self.logger.record(f"{p}/demo_loss", self.timings[f"demo_loss_{agent}"])
            self.timings[f"demo_weight_{agent}"] = demo_weight
            self.logger.record(f"{p}/demo_weight", demo_weight)
        if bc_losses:  # the mean squared distance on the expert's steps, and the term the loss carried
            self.timings[f"bc_loss_{agent}"] = float(np.mean(bc_losses))
            self.logger.record(f"{p}/bc_loss", self.timings[f"bc_loss_{agent}"])
            self.logger.record(f"{p}/bc_term", float(np.mean(bc_terms)))
        self.logger.record(f"{p}/gradient_steps", self.timings[f"gradient_steps_{agent}"])
        self.logger.record(f"{p}/minibatch", self.timings[f"minibatch_{agent}"])
        self.logger.record(f"{p}/std", float(th.exp(self.policy.policies[agent].log_std).mean().item()))
        for name, vals in grad_norms.items():  # e.g. train/base/actor_grad_norm: what the max_grad_norm clip acts on
            if vals:
                self.logger.record(f"{p}/{name}_grad_norm", float(np.mean(vals)))

    def _fill_net_arch(self) -> None:
        """Each agent's hidden layers into ``policy_kwargs["agent_kwargs"]`` where ``policy_kwargs``
        gives none, so that a saved model holds its sizes: those of a model saved before this
        (read from its parameters), else those registered for the env's id
        (:func:`sb3_dacmp.experts.registry.default_net_arch`); an agent neither names keeps the
        policy's default."""
        saved = self.__dict__.pop("_saved_net_arch", None)
        kw = dict(self.policy_kwargs or {})
        if kw.get("net_arch") is not None or "agent_kwargs" not in inspect.signature(self.policy_class.__init__).parameters:
            return
        agent_kwargs = {a: dict(v) for a, v in (kw.get("agent_kwargs") or {}).items()}
        missing = [a for a in self.action_space.spaces if "net_arch" not in agent_kwargs.get(a, {})]
        if not missing:
            return
        source = saved
        if not source and self.env is not None:
            from ..experts.registry import default_net_arch, env_id_of

            source = default_net_arch(env_id_of(self.env))
        found = [a for a in missing if a in (source or {})]
        if not found:
            return
        for agent in found:
            agent_kwargs.setdefault(agent, {})["net_arch"] = copy.deepcopy(source[agent])
        kw["agent_kwargs"] = agent_kwargs
        self.policy_kwargs = kw

    def residual_actions(self, actions: Dict[str, np.ndarray], infos: Sequence[Mapping[str, Any]],
                         prior: Optional[ExpertPolicy] = None) -> Dict[str, np.ndarray]:
        """The env actions of a residual model (``residual``): for each agent the prior acts for,
        ``clip(clip(a) + a_prior)`` in its action bounds, ``a_prior`` from ``prior.act(infos)``
        (default: the model's own prior, ``residual_expert``, as in training); the other agents'
        actions as given. ``actions`` is ``{agent: (n_envs, dim)}``; the caller resets ``prior`` at
        each episode start (``prior.reset(i, reset_info)``), as training does."""
        prior = self.residual_expert if prior is None else prior
        if prior is None:
            raise ValueError("this model has no residual prior (DualPPO(residual=...))")
        proposal = prior.act(infos)
        out = dict(actions)
        for a, base in proposal.items():
            space = self.action_space[a]
            own = np.clip(np.asarray(actions[a], np.float32), space.low, space.high)
            out[a] = np.clip(own + np.asarray(base, np.float32).reshape(own.shape), space.low, space.high).astype(np.float32)
        return out

    # ==========================================================================================
    def predict(self, observation, state=None, episode_start=None, deterministic: bool = False):
        """One action dict for one observation; a list of dicts for a batch. A residual model
        (``residual``) refuses: its actions need the prior, which needs the env's infos —
        ``sb3_dacmp.evaluation.ModelActor`` (what ``evaluate_model`` and the replay use) or
        :meth:`residual_actions` add it; ``model.policy.predict`` gives the corrections alone."""
        if getattr(self, "residual_config", None) is not None:
            raise ValueError("this is a residual model: predict() would return its corrections without the prior they "
                             "correct; use sb3_dacmp.evaluation.ModelActor(model, n_envs) with the env's infos (as "
                             "evaluate_model does), model.residual_actions(actions, infos), or model.policy.predict for "
                             "the corrections alone (SB3's EvalCallback: pass --eval-freq -1 to the zoo; the config's "
                             "PaperMetricsCallback evaluates with the prior)")
        return self.policy.predict(observation, state, episode_start, deterministic)

    @classmethod
    def load(cls, path, env=None, device="auto", custom_objects=None, print_system_info=False, force_reset=True,
             expert: Optional[ExpertPolicy] = None, resume: bool = False, residual: Optional[ExpertPolicy] = None, **kwargs):
        """SB3's ``load``; ``expert=`` supplies the expert (an ExpertPolicy) instead of rebuilding the
        saved one from its class path, and an expert that cannot be rebuilt only warns (prediction
        and evaluation do not need it).

        ``resume=True`` continues the saved run exactly: the env (built with the same arguments)
        is put back in the saved state, with its episodes in flight, and so are the expert's
        plans and the random streams (torch and NumPy global generators included); then
        ``model.learn(remaining, reset_num_timesteps=False)`` goes on as if the run had never
        stopped. Without it, the env is reset on the next ``learn`` (SB3's behaviour).
        ``residual=`` supplies a residual model's prior (an ExpertPolicy of the saved config's
        class) instead of rebuilding it from its class path."""
        if not isinstance(resume, bool):
            raise ValueError(f"resume must be True or False, got {resume!r}")
        kwargs["_lenient_expert"] = True
        kwargs["_saved_net_arch"] = _saved_net_arch(path)
        saved = _saved_keys(path)
        older = {k: v for k, v in BEFORE_THE_OPTION.items() if k not in saved and k not in kwargs}
        defaults = inspect.signature(cls.__init__).parameters
        changed = {k: v for k, v in older.items() if v != defaults[k].default}
        kwargs.update(older)
        # said when the loaded model trains (predicting is the same either way), where today's
        # default would have trained it differently
        kwargs["_legacy_options"] = {"path": str(path), "options": changed} if changed else None
        if expert is not None:
            if not isinstance(expert, ExpertPolicy):
                raise ValueError(f"expert must be an ExpertPolicy instance, got {type(expert).__name__}")
            kwargs["_expert_instance"] = expert
        if residual is not None:
            if not isinstance(residual, ExpertPolicy):
                raise ValueError(f"residual must be an ExpertPolicy instance, got {type(residual).__name__}")
            kwargs["_residual_instance"] = residual
        model = super().load(path, env=env, device=device, custom_objects=custom_objects,
                             print_system_info=print_system_info, force_reset=force_reset, **kwargs)
        if env is not None and view_spec_of(model.env) != getattr(model, "view_spec", None):
            raise ValueError(f"the env's view {view_spec_of(model.env)} differs from the one this model was trained on "
                             f"({getattr(model, 'view_spec', None)}); wrap the env in envs.wrappers.AgentView(venv, **model.view_spec)")
        if "env_options" not in saved:  # saved before DualPPO recorded them: unknown, not the env passed here
            model.env_options = None
        if resume:
            model._resume()
        else:
            model.__dict__.pop("_resume_state", None)
        return model

    def learn(self, total_timesteps: Optional[int] = None, callback=None, log_interval: int = 1, tb_log_name: str = "DualPPO",
              reset_num_timesteps: bool = True, progress_bar: bool = False):
        """SB3's ``learn``; ``total_timesteps`` defaults to the paper's budget, ``PAPER_UPDATES`` (150)
        updates of this model's buffer C = ``n_steps * n_envs`` (12 M steps for C = 80 000: the
        paper's M T = 2.4e5 episodes x 50 steps)."""
        if total_timesteps is None:
            total_timesteps = PAPER_UPDATES * self.n_steps * self.n_envs
        if self._wants_demos() and getattr(self, "_demos", None) is None:
            raise ValueError("this model trains with a demonstration term (demo_coef > 0) and was loaded without its "
                             "demonstrations: DualPPO.load(path, env=..., demonstrations=SET or its .npz path)")
        legacy = self.__dict__.pop("_legacy_options", None)
        if legacy:
            changed = legacy["options"]
            warnings.warn(f"{legacy['path']} was saved before DualPPO had {sorted(changed)}: it trains on as it was trained "
                          f"({', '.join(f'{k}={v!r}' for k, v in changed.items())}); pass DualPPO.load(..., "
                          f"{next(iter(changed))}=...) to change it")
        if reset_num_timesteps or self._last_obs is None:  # the env is reset: episodes start anew
            self._expert_infos = None
            self._expert_stale = None
        super().learn(total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar)
        if log_interval is not None and self.logger.name_to_value:  # SB3 dumps before train(): flush the last update's train/*
            self.logger.dump(step=self.num_timesteps)
        return self
