"""Evaluation speed: ``python -m benchmarks.eval_speed --model runs/dacmp/model.zip [--episodes 100]``.

Times ``evaluate_model`` over PyBullet episodes with ``--n-envs`` worker processes, split into
the time the main process waits for the envs (``venv.step``) and the time it spends in the
policy (``predict``), for the torch thread settings given (``--threads``, e.g. ``0 1``: 0 keeps
torch's default). Prints episodes per second and the projected time of 1000 episodes.
"""

from __future__ import annotations

import argparse
import time

import torch as th

from sb3_dacmp import DualPPO
from sb3_dacmp import evaluate as ev


def timed_evaluation(model, episodes: int, n_envs: int, threads: int) -> dict:
    before = th.get_num_threads()
    split = {"step": 0.0, "predict": 0.0}
    real_make = ev.make_vec_env

    def make(n, kwargs):
        venv = real_make(n, kwargs)
        step = venv.step

        def timed_step(actions):
            t0 = time.perf_counter()
            out = step(actions)
            split["step"] += time.perf_counter() - t0
            return out
        venv.step = timed_step
        return venv

    predict = model.predict

    def timed_predict(*a, **k):
        t0 = time.perf_counter()
        out = predict(*a, **k)
        split["predict"] += time.perf_counter() - t0
        return out

    ev.make_vec_env, model.predict = make, timed_predict
    try:
        t0 = time.perf_counter()
        res = ev.evaluate_model(model, episodes, seed=0, n_envs=n_envs, env_kwargs={"backend": "pybullet"}, threads=threads)
        total = time.perf_counter() - t0
    finally:
        ev.make_vec_env, model.predict = real_make, predict
        th.set_num_threads(before)
    return {"total_s": total, **{f"{k}_s": v for k, v in split.items()}, "ASR": res["ASR"]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--n-envs", type=int, default=2)
    parser.add_argument("--threads", type=int, nargs="+", default=[0, 1], help="torch threads in the main process (0: torch's default)")
    args = parser.parse_args(argv)
    model = DualPPO.load(args.model, device="cpu")
    print(f"{args.episodes} PyBullet episodes, {args.n_envs} env processes (torch default threads: {th.get_num_threads()})")
    for threads in args.threads:
        r = timed_evaluation(model, args.episodes, args.n_envs, threads)
        other = r["total_s"] - r["step_s"] - r["predict_s"]
        print(f"  torch threads {threads or 'default'}: {r['total_s']:.1f} s ({args.episodes / r['total_s']:.2f} episodes/s; "
              f"envs {r['step_s']:.1f} s, policy {r['predict_s']:.1f} s, other {other:.1f} s) -> 1000 episodes in "
              f"{1000 * r['total_s'] / args.episodes:.0f} s; ASR {r['ASR']:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
