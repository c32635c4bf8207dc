"""A scripted arm that bends its joint path down the attitude forecast's slope, against the
straight path, on an evaluation's targets: ``python -m benchmarks.forecast_descent [--episodes 400]
[--steps 30] [--bend 0.4]``.

Kinematic and free-floating with zero angular momentum and no bus torque (the bus attitude a path
leaves is a property of the path: ``momentum.path_rotation``), the rule of the forecast-descent
expert (``sb3_dacmp.experts.descent.descent_step``): each of ``--steps`` steps goes 1/k of the
way to the goal configuration (k steps left) and then sideways down the slope of the forecast
there (``task.attitude_forecast_gradient``), by the one of the sizes 0, 1/8, 1/4, 1/2 and 1 of
``--bend`` times three straight steps that leaves the lowest forecast; the last step lands on the
goal. It asks whether the slope the arm may observe (``forecast_grad_obs``) points
to paths the bus can hold: per bin of the straight path's bus rotation it prints the share of
targets each path leaves within the 0.05 rad threshold (before any bus torque, which takes back
~0.03 rad per axis in an episode) and how much longer the bent path is.
"""

from __future__ import annotations

import argparse

import numpy as np

from envs.space_manipulator import momentum
from envs.space_manipulator.kinematics import quat_to_matrix, rotation_angle
from sb3_dacmp.analysis.goal_attitude import BINS, episode_goals
from sb3_dacmp.experts.descent import descent_step, segment_rotation


def descend(q0: np.ndarray, goal: np.ndarray, steps: int, bend: float):
    """The bus attitude angle (B,) the descending paths from ``q0`` to ``goal`` (both (B, 6))
    leave, and their joint-space lengths (B,)."""
    q, rot, length = q0.copy(), np.tile(np.eye(3), (len(q0), 1, 1)), np.zeros(len(q0))
    for k in range(steps, 0, -1):
        nxt = descent_step(q, goal, rot, np.full(len(q), k), bend)
        length += np.linalg.norm(nxt - q, axis=1)
        rot = rot @ segment_rotation(q, nxt)
        q = nxt
    return rotation_angle(rot), length


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=400, help="targets of the evaluation (seed 0, 2 envs)")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--bend", type=float, nargs="+", default=[0.4, 1.6],
                        help="largest sideways step, in units of three straight steps (one table each)")
    args = parser.parse_args(argv)
    if args.episodes < 1 or args.steps < 2 or min(args.bend) < 0:
        parser.error("--episodes must be >= 1, --steps >= 2, --bend >= 0")
    g = episode_goals(args.episodes, 0, 2, backend="momentum")
    ok = ~np.isnan(g["goal_attitude"])
    q0, goal = g["start"][ok], g["goal"][ok]
    straight = rotation_angle(quat_to_matrix(momentum.straight_path_rotation(q0, goal, args.steps)))
    for bend in args.bend:
        final, length = descend(q0, goal, args.steps, bend)
        ratio = length / np.linalg.norm(goal - q0, axis=1)
        print(f"--bend {bend:g} ({ok.sum()} targets with a goal, {args.steps} steps)")
        print("| straight path's bus rotation [rad] | targets | straight: within 0.05 | descent: within 0.05 | descent: within 0.08 | length ratio (median) |")
        print("|---|---|---|---|---|---|")
        for lo, hi in zip(BINS[:-1], BINS[1:]):
            m = (g["goal_attitude"][ok] >= lo) & (g["goal_attitude"][ok] < hi)
            if m.any():
                label = f"≥ {lo:g}" if np.isinf(hi) else f"{lo:g} – {hi:g}"
                print(f"| {label} | {m.sum()} | {(straight[m] < 0.05).mean():.2f} | {(final[m] < 0.05).mean():.2f} | "
                      f"{(final[m] < 0.08).mean():.2f} | {np.median(ratio[m]):.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
