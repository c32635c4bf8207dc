"""What a deployed decision costs: the learned system per control step against the optimiser per episode.
``python -m benchmarks.decision_cost [--model reference] [--episodes 20] [--seed 1]``.

One PyBullet env, one torch thread (an evaluation worker's setting): each step times the model's
decision alone (``ModelActor``: the residual's prior and the policy's forward pass, from the
observation and info the env returned) apart from the env's step; the optimiser's time is its
planning time per handed-over episode, read from fallback evaluations' records (``--fallback-json``).
Prints medians and the 95th percentiles.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", default="reference")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--fallback-json", type=Path, nargs="*", default=[],
                        help="evaluations with --fallback-gate whose handed-over episodes' planning times to summarise")
    args = parser.parse_args(argv)
    import torch as th

    from sb3_dacmp.evaluation import ModelActor, load_model, make_vec_env, model_env_kwargs

    th.set_num_threads(1)
    model = load_model(Path(args.model))
    venv = make_vec_env(1, model_env_kwargs(model, {"backend": "pybullet"}))
    venv.seed(args.seed)
    actor = ModelActor(model, 1)
    decide, step = [], []
    obs = venv.reset()
    actor.start(venv)
    done = 0
    while done < args.episodes:
        t0 = time.perf_counter()
        act = actor(obs)
        t1 = time.perf_counter()
        obs, _, dones, infos = venv.step(act)
        t2 = time.perf_counter()
        actor.observe(venv, dones, infos)
        decide.append(t1 - t0)
        step.append(t2 - t1)
        done += int(dones[0])
    venv.close()
    actor.close()
    d, s = np.array(decide) * 1e3, np.array(step) * 1e3
    print(f"{args.model}: {len(d)} control steps of {args.episodes} PyBullet episodes (seed {args.seed}), one thread")
    print(f"  the learned system's decision: median {np.median(d):.2f} ms, p95 {np.percentile(d, 95):.2f} ms per step "
          f"({np.median(d) * 50 / 1e3:.3f} s per 50-step episode)")
    print(f"  the PyBullet step beside it:   median {np.median(s):.2f} ms")
    for path in args.fallback_json:
        rows = [r for r in json.loads(path.read_text())["per_episode"] if r.get("fallback")]
        t = np.array([r["fallback_planning_time"] for r in rows])
        if len(t):
            print(f"  the optimiser ({path.name}): {len(t)} handed-over episodes, planning median {np.median(t):.1f} s, "
                  f"p95 {np.percentile(t, 95):.1f} s per episode")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
