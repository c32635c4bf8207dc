"""Demo episode: ``python -m sb3_dacmp.demo [--steps 100] [--gif demo.gif] [--seed 0]``.

Drives the arm straight through joint space to the fixed-base inverse-kinematics solution of
the target (``info["goal_joint_angles"]``) at up to 2 rad/s with zero bus torque, prints the
per-step errors and writes a rendered GIF. On the free-floating bus this naive plan leaves an
attitude error and a pose error: the problem the learning agents solve.
"""

from __future__ import annotations

import argparse

import numpy as np

import envs  # noqa: F401  (registers the ids)
from envs.space_manipulator import SpaceManipulatorEnv
from envs.space_manipulator.rendering import record_episode


def joint_space_policy(obs, info):
    q, goal = info["joint_angles"], info["goal_joint_angles"]
    qdot = np.clip((goal - q) / 0.1, -2.0, 2.0)  # reach the goal as fast as the limit allows
    return {"manipulator": qdot / 2.0, "base": np.zeros(3)}


def print_episode(infos) -> None:
    """The per-step errors of one recorded episode and its metrics, as a table on stdout."""
    print(f"{'step':>4} {'e_pos [m]':>10} {'e_ori [rad]':>11} {'e_att [rad]':>11} {'success':>7} {'collision':>9}")
    for info in infos:
        print(
            f"{info['step']:>4} {info['e_pos']:>10.4f} {info['e_ori']:>11.4f} {info['e_att']:>11.4f} "
            f"{str(info['is_success']):>7} {str(info['collision']):>9}"
        )
    m = infos[-1]["episode_metrics"]
    print(f"episode: success={bool(m['success'])} APE={m['ape']:.4f} m AOE={m['aoe']:.4f} rad ABAE={m['abae']:.4f} rad")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=50, help="episode length (default 50)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--gif", default="demo.gif", help="output GIF path (default demo.gif)")
    args = parser.parse_args(argv)
    env = SpaceManipulatorEnv(render_mode="rgb_array", episode_steps=args.steps)
    infos = record_episode(env, joint_space_policy, args.gif, seed=args.seed)
    print_episode(infos)
    print(f"wrote {args.gif}")
    env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
