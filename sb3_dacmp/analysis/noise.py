"""Whose exploration noise costs the successes? ``python -m sb3_dacmp.analysis.noise --model M``.

PPO trains on stochastic rollouts, the paper evaluates the deterministic policy; where the two
differ much, the agents rarely see their own successes while training. This command evaluates
one model with every subset of its agents sampling their actions (the others act with their mean
action: their σ is set to ~0 for the evaluation and restored after), on the same episodes and
the same torch noise stream for every subset, and prints the paper's metrics per subset. The
subset that takes the success rate down is the one a σ schedule (``DualPPO(sigma_schedule=...)``)
should act on.

``--sigma AGENT=V1,V2,...`` asks the next question, how small that agent's σ must be for its
rollouts to succeed: one row per value, only that agent sampling, with every component of its σ
set to the value (the learned one restored after).
"""

from __future__ import annotations

import argparse
import itertools
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch as th

METRICS = ("ASR", "SSR", "collision_rate", "APE", "AOE", "ABAE")
SILENT_LOG_STD = -30.0  # σ = 9e-14: a sample is the mean action to float precision


def noise_probe(model, episodes: int, seed: int, n_envs: int, env_kwargs: Optional[Dict[str, Any]] = None,
                subsets: Optional[Sequence[Sequence[str]]] = None) -> List[Dict[str, Any]]:
    """One row per subset of agents that sample (default: every subset, the empty one first):
    ``{"noisy": [...], "sigma": {agent: mean σ}, **metrics}``."""
    from ..evaluation import evaluate_model

    agents = list(model.agents)
    policies = model.policy.policies
    missing = [a for a in agents if not hasattr(policies[a], "log_std")]
    if missing:
        raise ValueError(f"agents {missing} have no state-independent Gaussian log-std (SB3's DiagGaussian) to silence")
    if subsets is None:
        subsets = [list(c) for r in range(len(agents) + 1) for c in itertools.combinations(agents, r)]
    for s in subsets:
        unknown = [a for a in s if a not in agents]
        if unknown:
            raise ValueError(f"subset {list(s)} names agents {unknown}; the model's agents are {agents}")
    saved = {a: policies[a].log_std.data.clone() for a in agents}
    sigma = {a: float(saved[a].exp().mean()) for a in agents}
    rows = []
    try:
        for subset in subsets:
            for a in agents:
                policies[a].log_std.data.copy_(saved[a] if a in subset else th.full_like(saved[a], SILENT_LOG_STD))
            th.manual_seed(seed)  # the same noise stream for every subset
            res = evaluate_model(model, episodes, seed=seed, n_envs=n_envs, env_kwargs=env_kwargs, deterministic=False)
            rows.append({"noisy": list(subset), "sigma": sigma, **{k: res[k] for k in METRICS if k in res}})
    finally:
        for a in agents:
            policies[a].log_std.data.copy_(saved[a])
    return rows


def sigma_sweep(model, agent: str, values: Sequence[float], episodes: int, seed: int, n_envs: int,
                env_kwargs: Optional[Dict[str, Any]] = None) -> List[Dict[str, Any]]:
    """One row per σ in ``values``: ``agent`` samples with every component of its σ set to it, the
    other agents act with their mean action; the same episodes and noise stream for every row.
    Rows are ``{"noisy": [agent], "sigma": {agent: value}, **metrics}``."""
    from ..evaluation import evaluate_model

    agents = list(model.agents)
    if agent not in agents:
        raise ValueError(f"--sigma names agent {agent!r}; the model's agents are {agents}")
    bad = [v for v in values if not (v > 0 and v == v and v != float("inf"))]
    if bad or not values:
        raise ValueError(f"--sigma values must be positive finite numbers, got {list(values)}")
    policies = model.policy.policies
    if not hasattr(policies[agent], "log_std"):
        raise ValueError(f"agent {agent!r} has no state-independent Gaussian log-std (SB3's DiagGaussian) to set")
    saved = {a: policies[a].log_std.data.clone() for a in agents if hasattr(policies[a], "log_std")}
    rows = []
    try:
        for value in values:
            for a in saved:
                fill = float(np.log(value)) if a == agent else SILENT_LOG_STD
                policies[a].log_std.data.copy_(th.full_like(saved[a], fill))
            th.manual_seed(seed)
            res = evaluate_model(model, episodes, seed=seed, n_envs=n_envs, env_kwargs=env_kwargs, deterministic=False)
            rows.append({"noisy": [agent], "sigma": {agent: float(value)}, **{k: res[k] for k in METRICS if k in res}})
    finally:
        for a, v in saved.items():
            policies[a].log_std.data.copy_(v)
    return rows


def table(rows: List[Dict[str, Any]]) -> str:
    lines = ["| agents sampling (σ) | " + " | ".join(k for k in METRICS if k in rows[0]) + " |",
             "|---|" + "---|" * sum(k in rows[0] for k in METRICS)]
    for r in rows:
        who = ", ".join(f"{a} ({r['sigma'][a]:.3f})" for a in r["noisy"]) or "none (the deterministic policy)"
        lines.append(f"| {who} | " + " | ".join(f"{r[k]:.4f}" for k in METRICS if k in r) + " |")
    return "\n".join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    from ..evaluation import load_model, model_env_kwargs

    parser = argparse.ArgumentParser(prog="python -m sb3_dacmp.analysis.noise", description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="a saved DualPPO model, or 'reference'")
    parser.add_argument("--episodes", type=int, default=512)
    parser.add_argument("--seed", type=int, default=777, help="episodes and noise stream (default 777: the training curves' episodes)")
    parser.add_argument("--n-envs", type=int, default=64)
    parser.add_argument("--backend", choices=("momentum", "pybullet"), default="momentum")
    parser.add_argument("--sigma", default=None, metavar="AGENT=V1,V2,...",
                        help="instead of the subsets: AGENT alone samples, with its σ set to each value in turn")
    args = parser.parse_args(argv)
    sweep = None
    if args.sigma is not None:
        agent, sep, values = args.sigma.partition("=")
        try:
            sweep = (agent, [float(v) for v in values.split(",")])
        except ValueError:
            sweep = None
        if not sep or not agent or sweep is None:
            parser.error(f"--sigma must be AGENT=V1,V2,... (e.g. manipulator=0.02,0.05), got {args.sigma!r}")
    for name in ("episodes", "n_envs"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    try:
        model = load_model(args.model)
        kw = {**model_env_kwargs(model), "backend": args.backend}
        if sweep is None:
            rows = noise_probe(model, args.episodes, args.seed, args.n_envs, kw)
        else:
            rows = sigma_sweep(model, sweep[0], sweep[1], args.episodes, args.seed, args.n_envs, kw)
    except ValueError as e:
        parser.error(str(e))
    print(f"{args.model}: {args.episodes} {args.backend} episodes, seed {args.seed}")
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
