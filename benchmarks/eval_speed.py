"""Evaluation speed: ``python -m benchmarks.eval_speed --model runs/dacmp/model.zip [--episodes 100]``.

Times ``evaluate_model`` over the same PyBullet episodes, side by side in one run:

* ``workers`` (the default since this release): one forked process per env, each with its own
  copy of the policy on one torch thread, so no env waits for inference meant for another;
* ``vecenv`` (before): SB3's ``SubprocVecEnv`` with the policy in the main process, which steps
  the envs, waits for both, then runs inference while the envs wait;
* the bare physics: the same number of env steps with zero actions in ``n_envs`` processes at
  once (no policy) — the floor an evaluation on these cores can approach.

Prints episodes per second and the projected time of 1000 episodes for each, and the ratios.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import time

import numpy as np

from sb3_dacmp import evaluate as ev


def _bare(steps: int, seed: int, episode_steps: int) -> None:
    from envs.space_manipulator import SpaceManipulatorEnv

    env = SpaceManipulatorEnv(episode_steps=episode_steps)
    env.reset(seed=seed)
    zero = {k: np.zeros(s.shape, dtype=s.dtype) for k, s in env.action_space.spaces.items()}
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(zero)
        if term or trunc:
            env.reset()
    env.close()


def bare_physics_s(episodes: int, n_envs: int, episode_steps: int = 50) -> float:
    """Wall clock of ``episodes`` x ``episode_steps`` zero-action PyBullet steps split over ``n_envs`` processes."""
    ctx = mp.get_context("fork")
    share = [episodes // n_envs + (i < episodes % n_envs) for i in range(n_envs)]
    t0 = time.perf_counter()
    procs = [ctx.Process(target=_bare, args=(k * episode_steps, i, episode_steps)) for i, k in enumerate(share)]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
    return time.perf_counter() - t0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--n-envs", type=int, default=2)
    args = parser.parse_args(argv)
    model = ev.load_model(args.model)
    print(f"{args.episodes} PyBullet episodes, {args.n_envs} envs, the same seed for every mode:")
    times = {}
    for mode, workers in (("workers", True), ("vecenv", False)):
        t0 = time.perf_counter()
        res = ev.evaluate_model(model, args.episodes, seed=0, n_envs=args.n_envs, env_kwargs={"backend": "pybullet"},
                                workers=workers)
        times[mode] = time.perf_counter() - t0
        print(f"  {mode:<8} {times[mode]:7.1f} s ({args.episodes / times[mode]:.2f} episodes/s) -> 1000 episodes in "
              f"{1000 * times[mode] / args.episodes:.0f} s; ASR {res['ASR']:.3f}")
    times["bare"] = bare_physics_s(args.episodes, args.n_envs)
    print(f"  {'physics':<8} {times['bare']:7.1f} s (zero actions, no policy: the floor) -> 1000 episodes in "
          f"{1000 * times['bare'] / args.episodes:.0f} s")
    print(f"ratios: vecenv / workers {times['vecenv'] / times['workers']:.2f}x; workers / physics "
          f"{times['workers'] / times['bare']:.2f}x; vecenv / physics {times['vecenv'] / times['bare']:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
