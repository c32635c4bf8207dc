"""The rollout's policy inference at batch 64, by torch thread count:
``python -m benchmarks.inference [--threads 2 1] [--calls 400]``.

Times, per vector-env step, what DualPPO's rollout does before the env steps: the observation
normalisers' update (``norm``), building the agents' network inputs (``obs``), the policies'
forward pass (actions, values, log-probabilities of both agents: ``fwd``, the rollout's path, under ``inference_mode``;
``sb3``: SB3's ``ActorCriticPolicy.forward`` per agent under ``no_grad``, what ``fwd`` replaced,
for the ratio; both include building the inputs), and all
three with the actions brought back to NumPy (``all``), on a fresh model of the default config (64 momentum envs,
the goal configuration observed, the paper's networks).
"""

from __future__ import annotations

import argparse
import time

import torch as th

from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp import DualPPO


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, nargs="+", default=[2, 1])
    parser.add_argument("--calls", type=int, default=400)
    args = parser.parse_args(argv)
    env = SpaceManipulatorVecEnv(64, goal_joint_obs=True)
    model = DualPPO("DualAgentPolicy", env, n_steps=16, batch_size=64 * 16, seed=0, guidance="none", her_updates=0)
    obs, policy = env.reset(), model.policy
    before = th.get_num_threads()
    try:
        for threads in args.threads:
            th.set_num_threads(threads)
            for part in ("norm", "obs", "fwd", "sb3", "all"):
                t0 = time.perf_counter()
                for _ in range(args.calls):
                    if part in ("norm", "all"):
                        policy.update_normalizers(obs)
                    # the rollout's inference runs under inference_mode; SB3's forward is timed as
                    # the rollout ran it before (under no_grad)
                    with th.no_grad() if part == "sb3" else th.inference_mode():
                        if part in ("obs", "fwd", "sb3", "all"):
                            inputs = policy.agent_obs(obs)
                        if part in ("fwd", "all"):
                            actions, _, _ = policy(inputs)
                        if part == "sb3":
                            for a in policy.agents:
                                policy.policies[a](inputs[a])
                    if part == "all":
                        {a: x.cpu().numpy() for a, x in actions.items()}
                print(f"threads {threads} {part:<5} {(time.perf_counter() - t0) / args.calls * 1e3:.3f} ms per step", flush=True)
    finally:
        th.set_num_threads(before)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
