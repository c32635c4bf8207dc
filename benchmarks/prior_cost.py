"""What a residual model's prior costs a training step, measured side by side:
``python -m benchmarks.prior_cost [--expert descent-clear] [--rounds 5] [--steps 100] [--batch 64]``.

One vec env at ``--batch`` with the default config's options (goal offset, bus state and
forecast observed, ``goal_choice="attitude:0.06"``) stepped by the prior itself; each round times
``--steps`` steps, splitting the prior's ``act`` from the env's ``step`` (resets included, the
prior reset at each episode start as training does), and prints both and their ratio; then the
medians.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp.experts.base import make_expert
from sb3_dacmp.train import RESIDUAL_KINDS, _priors

ENV = dict(goal_joint_obs=True, bus_obs=True, forecast_obs=True, goal_choice="attitude:0.06")


def one_round(venv, prior, steps: int):
    """(prior ms, env ms) per batched step over ``steps`` steps."""
    infos = [dict(i) for i in venv.reset_infos]
    t_prior = t_env = 0.0
    for _ in range(steps):
        t0 = time.perf_counter()
        proposal = prior.act(infos)
        t1 = time.perf_counter()
        _, _, dones, infos = venv.step({a: np.clip(v, -1, 1).astype(np.float32) for a, v in proposal.items()})
        t_env += time.perf_counter() - t1
        t_prior += t1 - t0
        infos = list(infos)
        for i in np.flatnonzero(dones):
            infos[i] = venv.reset_infos[i]
            t2 = time.perf_counter()
            prior.reset(int(i), infos[i])
            t_prior += time.perf_counter() - t2
    return t_prior / steps * 1e3, t_env / steps * 1e3


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--expert", choices=RESIDUAL_KINDS, default="descent-clear")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--batch", type=int, default=64)
    args = parser.parse_args(argv)
    venv = SpaceManipulatorVecEnv(args.batch, **ENV)
    venv.seed(0)
    venv.reset()
    prior = make_expert(_priors(None)[args.expert], args.batch)
    for i, info in enumerate(venv.reset_infos):
        prior.reset(i, info)
    rows = []
    for r in range(args.rounds):
        p, e = one_round(venv, prior, args.steps)
        rows.append((p, e))
        print(f"round {r}: prior {p:.1f} ms, env {e:.1f} ms per batched step of {args.batch} (prior / env {p / e:.2f})", flush=True)
    p, e = np.median(np.array(rows), axis=0)
    print(f"median: prior {p:.1f} ms, env {e:.1f} ms (prior / env {p / e:.2f}); --expert {args.expert}, batch {args.batch}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
