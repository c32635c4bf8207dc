"""Plug your own prior policy into DualPPO: any ExpertPolicy works in place of RRT*+PID.

    python examples/custom_expert.py --timesteps 160000

The expert below is deliberately simple: the arm moves straight through joint space to the
fixed-base inverse-kinematics solution of the target (``info["goal_joint_angles"]``) and the
bus torque is a PD law on the attitude. It sees only ``info`` (the env's privileged state), so
it works with any vector env, and it proposes actions in the env's normalised units.
"""

import argparse

import numpy as np

from envs.space_manipulator.kinematics import quat_to_matrix, rotation_log
from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp import DualPPO
from sb3_dacmp.experts import ExpertPolicy


class StraightLinePD(ExpertPolicy):
    """Joint-space straight line to the IK goal + attitude PD, for both agents."""

    agents = ("manipulator", "base")

    def __init__(self, n_envs=1, kp=1.0, kd=20.0, speed=1.0):
        super().__init__(n_envs, kp=kp, kd=kd, speed=speed)  # the kwargs make to_config() round-trip
        self.kp, self.kd, self.speed = kp, kd, speed
        self.goal = [None] * n_envs

    def _reset(self, env_index, info):
        self.goal[env_index] = info["goal_joint_angles"]  # None when the target has no IK solution

    def _act(self, infos):
        manip, base = np.zeros((self.n_envs, 6)), np.zeros((self.n_envs, 3))
        for i, info in enumerate(infos):
            if self.goal[i] is not None:
                qdot = (self.goal[i] - info["joint_angles"]) / 0.1  # reach it within one step if allowed
                manip[i] = np.clip(qdot / 2.0, -self.speed, self.speed)  # normalised: 1 = 2 rad/s
            rot = quat_to_matrix(info["base_quat"])
            err = rotation_log(rot)  # bus attitude w.r.t. its initial attitude, inertial frame
            torque = -(self.kp * err + self.kd * info["base_ang_vel"])  # N m, inertial frame
            base[i] = np.clip(rot.T @ torque / 0.1, -1.0, 1.0)  # bus frame, normalised: 1 = 0.1 N m
        return {"manipulator": manip, "base": base}


parser = argparse.ArgumentParser()
parser.add_argument("--timesteps", type=int, default=160_000)
parser.add_argument("--n-envs", type=int, default=64)
parser.add_argument("--n-steps", type=int, default=1250)
parser.add_argument("--batch-size", type=int, default=8000)
parser.add_argument("--save", default="dacmp_custom_expert.zip")
args = parser.parse_args()

env = SpaceManipulatorVecEnv(num_envs=args.n_envs)
expert = StraightLinePD(n_envs=args.n_envs)
model = DualPPO("DualAgentPolicy", env, n_steps=args.n_steps, batch_size=args.batch_size,
                guidance="tesg", expert=expert, seed=0, verbose=0)
model.learn(total_timesteps=args.timesteps)
print(f"expert-executed share of the last rollout: {model.rollout_stats['expert_fraction']:.3f}")
model.save(args.save)
# The saved model names the expert by class path; outside this script pass it back explicitly:
again = DualPPO.load(args.save, env=env, expert=StraightLinePD(n_envs=args.n_envs))
again.learn(total_timesteps=args.n_envs * args.n_steps, reset_num_timesteps=False)
print(f"continued to {again.num_timesteps} steps, {again.n_updates_done} updates")
