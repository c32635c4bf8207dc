"""Where a plan pool's plans end, against the goal configuration the arm observes:
``python -m benchmarks.pool_goals --pool POOL.npz [--episodes 4]``.

With ``goal_joint_obs`` the arm agent observes ``q_goal - q``, the offset to the env's goal
configuration (the nearest collision-free IK solution). A teacher whose plans end in another IK
branch would contradict that observation. This draws the env's first episodes from the pool (as
guided training does), integrates each matched plan's joint velocities and prints the largest
joint difference between its final configuration and the env's goal configuration.
"""

from __future__ import annotations

import argparse

import numpy as np

from envs.space_manipulator.kinematics import quat_to_matrix
from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp.experts.plan_pool import PlanPool
from sb3_dacmp.experts.trajopt import _joint_path, state_from_info


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pool", required=True)
    parser.add_argument("--episodes", type=int, default=4, help="episodes per env (64 envs)")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    pool = PlanPool.load(args.pool)
    env = SpaceManipulatorVecEnv(64, goal_joint_obs=True, target_pool=args.pool, target_pool_episodes=args.episodes)
    env.seed(0)
    env.reset()
    gaps, unmatched = [], 0
    for _ in range(args.episodes):
        infos = env.reset_infos
        for i in range(env.num_envs):
            x0, com0 = state_from_info(infos[i])
            row = pool.lookup(np.asarray(infos[i]["observed_target_pos"]), quat_to_matrix(np.asarray(infos[i]["observed_target_quat"])),
                              x0, com0)
            if row is None:
                unmatched += 1
                continue
            q_end = _joint_path(x0[:6], pool.controls[row])[-1]
            gaps.append(float(np.abs(q_end - env.core.goal[i]).max()))
        for _ in range(env.core.episode_steps):
            env.step({"manipulator": np.zeros((64, 6)), "base": np.zeros((64, 3))})
    g = np.array(gaps)
    print(f"{args.pool}: {len(g)} episodes matched a plan, {unmatched} did not")
    print("largest joint gap |q_end - q_goal| [rad]: percentiles 10/25/50/75/90 "
          + " / ".join(f"{v:.3f}" for v in np.percentile(g, [10, 25, 50, 75, 90]))
          + f"; over 0.3 rad: {np.mean(g > 0.3):.3f}, over 1 rad: {np.mean(g > 1.0):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
