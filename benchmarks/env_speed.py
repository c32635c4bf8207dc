"""Environment speed and memory: ``python -m benchmarks.env_speed [--steps 2000]``.

Measures, side by side in one process, env steps per second of ``SpaceManipulator-v0`` under
random actions (resets included, one per 50 steps) for several physics steps, the time of one
reset (target sampling with inverse kinematics and collision checks), and the peak resident
memory of the process.
"""

from __future__ import annotations

import argparse
import resource
import time


from envs.space_manipulator import SpaceManipulatorEnv


def steps_per_second(physics_dt: float, steps: int, seed: int = 0) -> tuple:
    env = SpaceManipulatorEnv(physics_dt=physics_dt)
    env.action_space.seed(seed)
    env.reset(seed=seed)
    resets, reset_time = 0, 0.0
    t0 = time.perf_counter()
    for _ in range(steps):
        *_, truncated, _ = env.step(env.action_space.sample())
        if truncated:
            r0 = time.perf_counter()
            env.reset()
            reset_time += time.perf_counter() - r0
            resets += 1
    elapsed = time.perf_counter() - t0
    env.close()
    return steps / elapsed, reset_time / max(resets, 1)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000)
    args = parser.parse_args(argv)
    print(f"{'physics step':>14} {'substeps':>8} {'env steps/s':>12} {'reset [ms]':>10}")
    for dt in (1 / 1000, 1 / 240):
        sps, reset = steps_per_second(dt, args.steps)
        label = f"{dt * 1000:.3g} ms" + (" (default)" if dt == 1 / 1000 else "")
        print(f"{label:>14} {round(0.1 / dt):>8} {sps:>12.0f} {reset * 1000:>10.1f}")
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"peak resident memory of this process: {peak_mib:.0f} MiB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
