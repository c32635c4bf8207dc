"""The rollout loop as DualPPO runs it — the policy's inference and the batched env's step taking
turns — timed part by part: ``python -m benchmarks.rollout_loop [--threads 2 1] [--steps 300]``.

``benchmarks.inference`` times the forward passes alone, back to back; in a rollout each one
follows a numba-threaded env step, and thread pools that spin after their work (torch's OpenMP
pool, numba's) can cost the part that follows. This loop measures that case: per vector-env step,
the inference (normalisers, network inputs, forward pass of both agents, actions to NumPy) and the
env step (64 momentum envs with contacts) of a fresh model of the default config (the goal
configuration and the bus observed, central critics). Run it under different thread settings
(``OMP_WAIT_POLICY``, ``NUMBA_NUM_THREADS``) as separate processes, side by side.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch as th

from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp import DualPPO


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[2, 1], help="torch intra-op threads, in turn")
    parser.add_argument("--steps", type=int, default=300, help="vector-env steps per setting (after 20 warm-up steps)")
    args = parser.parse_args(argv)
    if args.steps < 1 or any(t < 1 for t in args.threads):
        parser.error("--steps and --threads must be >= 1")
    env = SpaceManipulatorVecEnv(64, goal_joint_obs=True, bus_obs=True)
    model = DualPPO("DualAgentPolicy", env, n_steps=16, batch_size=64 * 16, seed=0, guidance="none", her_updates=0,
                    policy_kwargs={"central_critic": True})
    policy = model.policy
    env_vars = {k: os.environ.get(k, "-") for k in ("OMP_WAIT_POLICY", "NUMBA_NUM_THREADS", "OMP_NUM_THREADS")}
    before = th.get_num_threads()
    try:
        for threads in args.threads:
            th.set_num_threads(threads)
            obs = env.reset()
            t_inf = t_env = 0.0
            for i in range(20 + args.steps):
                t0 = time.perf_counter()
                policy.update_normalizers(obs)
                with th.no_grad():
                    actions, _, _ = policy(policy.agent_obs(obs))
                act = {a: np.clip(x.cpu().numpy(), -1, 1) for a, x in actions.items()}
                t1 = time.perf_counter()
                obs, _, _, _ = env.step(act)
                t2 = time.perf_counter()
                if i >= 20:
                    t_inf += t1 - t0
                    t_env += t2 - t1
            print(f"{env_vars} torch threads {threads}: inference {t_inf / args.steps * 1e3:.2f} ms, "
                  f"env step {t_env / args.steps * 1e3:.2f} ms per step", flush=True)
    finally:
        th.set_num_threads(before)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
