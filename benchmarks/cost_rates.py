"""How often a trained model's steps incur the env's costs — the numbers a cost limit is chosen
against: ``python -m benchmarks.cost_rates --model M [--episodes 256] [--seed 777]``.

DualPPO's cost constraints (``cost_constraints={cost: {"limit": ...}}``) compare the rollout's
mean per-step cost ``info["costs"][cost]`` with the limit. This rolls the model out on the batched
momentum env (its own env keywords), deterministic and sampling, and prints each cost's mean per
step and the fraction of episodes with any step incurring it.
"""

from __future__ import annotations

import argparse
from typing import Dict, List

import numpy as np
import torch as th


def cost_rates(model, episodes: int, seed: int, deterministic: bool, n_envs: int = 64) -> Dict[str, Dict[str, float]]:
    """``{cost: {"per_step": mean, "episodes_with_any": fraction}}`` over ``episodes`` episodes."""
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from sb3_dacmp.evaluation import ModelActor, model_env_kwargs

    kw = {k: v for k, v in model_env_kwargs(model).items() if k != "backend"}
    env = SpaceManipulatorVecEnv(n_envs, **kw)
    env.seed(seed)
    th.manual_seed(seed)
    obs = env.reset()
    actor = ModelActor(model, n_envs, deterministic)  # a residual model's prior added, as in training
    actor.start(env)
    current: List[Dict[str, List[float]]] = [{} for _ in range(n_envs)]  # the running episode's costs
    done_eps: List[Dict[str, List[float]]] = []
    while len(done_eps) < episodes:
        obs, _, dones, infos = env.step(actor(obs))
        actor.observe(env, dones, infos)
        for i, info in enumerate(infos):
            costs = info.get("costs")
            if costs is None:
                raise ValueError("the env publishes no info['costs']; nothing to measure")
            for k, v in costs.items():
                current[i].setdefault(k, []).append(float(v))
            if dones[i]:
                if len(done_eps) < episodes:
                    done_eps.append(current[i])
                current[i] = {}
    names = sorted(done_eps[0])
    return {k: {"per_step": float(np.mean(np.concatenate([e[k] for e in done_eps]))),
                "episodes_with_any": float(np.mean([max(e[k]) > 0 for e in done_eps]))} for k in names}


def main(argv=None) -> int:
    from sb3_dacmp.evaluation import load_model

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="a saved DualPPO model, or 'reference'")
    parser.add_argument("--episodes", type=int, default=256)
    parser.add_argument("--seed", type=int, default=777)
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    th.set_num_threads(1)
    model = load_model(args.model)
    print(f"{args.model}: {args.episodes} momentum episodes, seed {args.seed}")
    print("| actions | cost | mean per step | episodes with any |")
    print("|---|---|---|---|")
    for det in (True, False):
        for k, r in cost_rates(model, args.episodes, args.seed, det).items():
            print(f"| {'deterministic' if det else 'sampled'} | {k} | {r['per_step']:.4f} | {r['episodes_with_any']:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
