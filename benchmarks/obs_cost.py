"""What an observation option costs the batched env's step, measured side by side:
``python -m benchmarks.obs_cost [--option forecast_grad_obs] [--rounds 5] [--batch 64]``.

Two vec envs at ``--batch``, both with the forecast run's options (goal offset, bus state and
forecast observed, the team config's reward with ``k_forecast`` 20), one also with ``--option``;
random actions, resets included. Each round times 200 steps of one, then of the other, and prints
the ratio, so a slow spell of the machine hits both sides of each ratio; then the median.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv

BASE = dict(goal_joint_obs=True, bus_obs=True, forecast_obs=True,
            reward_config={"k_arm_attitude": 0.5, "k_collision": 0.5, "k_team": 0.2, "k_forecast": 20.0})
OPTIONS = ("forecast_grad_obs", "base_forecast_obs", "coupling_obs")


def step_ms(venv, actions) -> float:
    t0 = time.perf_counter()
    for a in actions:
        venv.step(a)
    return (time.perf_counter() - t0) / len(actions) * 1e3


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--option", default="forecast_grad_obs", choices=OPTIONS)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--steps", type=int, default=200, help="steps per env per round")
    args = parser.parse_args(argv)
    if args.rounds < 1 or args.batch < 1 or args.steps < 1:
        parser.error("--rounds, --batch and --steps must be >= 1")
    envs = {"without": SpaceManipulatorVecEnv(args.batch, **BASE), "with": SpaceManipulatorVecEnv(args.batch, **BASE, **{args.option: True})}
    rng = np.random.default_rng(0)
    actions = [{"manipulator": rng.uniform(-1, 1, (args.batch, 6)).astype(np.float32),
                "base": rng.uniform(-1, 1, (args.batch, 3)).astype(np.float32)} for _ in range(args.steps)]
    for venv in envs.values():
        venv.seed(0)
        venv.reset()
        step_ms(venv, actions[:20])  # kernels loaded, caches warm
    ratios = []
    for r in range(args.rounds):
        without, with_ = step_ms(envs["without"], actions), step_ms(envs["with"], actions)
        ratios.append(with_ / without)
        print(f"round {r + 1}: {without:.2f} ms without, {with_:.2f} ms with {args.option}, ratio {ratios[-1]:.3f}", flush=True)
    print(f"median ratio over {args.rounds} rounds: {np.median(ratios):.3f} (range {min(ratios):.3f}-{max(ratios):.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
