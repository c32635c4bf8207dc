"""RRT* prior planning statistics: ``python -m benchmarks.planning [--targets 200] [--planning-time 0.5]``.

Samples targets as the environment does (seeded resets), plans from the home configuration
with :class:`sb3_dacmp.experts.RRTStarArmExpert` (IK goal, straight segment first, RRT* within the
budget) and prints the median and 95th-percentile planning time per episode and the planning
success rate (straight or RRT* path found), with the outcome counts.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from envs.space_manipulator import SpaceManipulatorEnv
from sb3_dacmp.experts import RRTStarArmExpert


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", type=int, default=200)
    parser.add_argument("--planning-time", type=float, default=0.5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--start", choices=("home", "random"), default="home",
        help="start configuration: the env's home pose, or a random collision-free one (exercises RRT*)",
    )
    args = parser.parse_args(argv)
    env = SpaceManipulatorEnv()
    expert = RRTStarArmExpert(planning_time=args.planning_time, seed=args.seed)
    times, outcomes = [], []
    rng = np.random.default_rng(args.seed)
    for k in range(args.targets):
        options = None
        if args.start == "random":
            while True:
                q = rng.uniform(-np.pi, np.pi, 6)
                if not expert.checker.valid(q):
                    continue
                options = {"joint_angles": q}
                break
        _, info = env.reset(seed=args.seed + k, options=options)
        t0 = time.perf_counter()
        expert.reset(0, info)  # IK goal + plan
        times.append(time.perf_counter() - t0)
        outcomes.append(expert.status[0]["status"])
    times = np.array(times)
    ok = np.isin(outcomes, ["straight", "rrtstar"])
    counts = {s: outcomes.count(s) for s in sorted(set(outcomes))}
    print(f"targets: {args.targets}, start: {args.start}, RRT* budget {args.planning_time} s")
    print(f"planning time per episode (IK + planning): median {np.median(times) * 1000:.1f} ms, "
          f"95th percentile {np.percentile(times, 95) * 1000:.1f} ms")
    print(f"planning success rate: {ok.mean():.3f}  outcomes: {counts}")
    expert.close()
    env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
