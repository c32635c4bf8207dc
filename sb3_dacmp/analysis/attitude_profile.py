"""When does the bus turn? ``python -m sb3_dacmp.analysis.attitude_profile --model M [--episodes 256]``.

The success criterion reads the bus attitude only on the last 10 of the 50 steps, but the bus
turns while the arm moves: with zero total momentum its rotation is set by the arm's joint path,
and the bus torque (±0.1 N·m) can take back only about 0.03 rad per axis in a whole episode. This
command rolls a model out deterministically on the batched momentum env (the model's own env
keywords), records the attitude error of every step, and prints, per outcome class of the final
window (success, or the failure classes of ``python -m sb3_dacmp.analysis.failures``), the mean
attitude error at a few steps, the mean peak over the episode and the step it falls on, and the
fraction of episodes whose attitude crossed its threshold at some step. Where the attitude-alone
failures peak early and then recover too slowly, the arm's early motion is what fails them. The
last two columns count the steps over the threshold by more than the bus torque could still take
back (the env's ``attitude_unrecoverable`` cost).
"""

from __future__ import annotations

import argparse
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch as th

from .failures import CLASSES, failure_class

STEPS = (5, 10, 20, 30, 40, 50)  # 1-based steps the table shows


def attitude_profiles(model, episodes: int, seed: int, n_envs: int = 64,
                      env_kwargs: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    """``{"e_att", "e_pos", "e_ori": (episodes, steps) arrays, "records": [episode_metrics], "control_dt"}``
    from deterministic rollouts on ``SpaceManipulatorVecEnv(n_envs, **env_kwargs)`` seeded ``seed``."""
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv

    if episodes < 1 or n_envs < 1:
        raise ValueError(f"episodes and n_envs must be >= 1, got {episodes} and {n_envs}")
    env = SpaceManipulatorVecEnv(n_envs, **(env_kwargs or {}))
    env.seed(seed)
    obs = env.reset()
    running: List[Dict[str, List[float]]] = [{"e_att": [], "e_pos": [], "e_ori": []} for _ in range(n_envs)]
    done: List[Dict[str, List[float]]] = []
    records: List[Dict[str, float]] = []
    while len(done) < episodes:
        action, _ = model.predict(obs, deterministic=True)
        obs, _, dones, infos = env.step(action)
        for i, info in enumerate(infos):
            for k in running[i]:
                running[i][k].append(float(info[k]))
            if dones[i]:
                if len(done) < episodes:
                    done.append(running[i])
                    records.append(dict(info["episode_metrics"]))
                running[i] = {k: [] for k in running[i]}
    lengths = {len(d["e_att"]) for d in done}
    if len(lengths) != 1:
        raise ValueError(f"episodes of different lengths {sorted(lengths)}; profiles need one episode length")
    out = {k: np.array([d[k] for d in done]) for k in ("e_att", "e_pos", "e_ori")}
    out["records"] = records
    out["control_dt"] = float(env.core.control_dt)
    return out


def summary(profiles: Dict[str, Any], eps_att: float, steps: Sequence[int] = STEPS,
            margin: Optional[np.ndarray] = None) -> List[Dict[str, Any]]:
    """One row per outcome class present: episodes, mean attitude error at ``steps`` (1-based),
    mean peak, mean (1-based) step of the peak, fraction crossing ``eps_att`` at some step; with
    ``margin`` (one value per step, e.g. ``task.attitude_recovery_margin``), also the fraction of
    episodes and of steps over ``eps_att + margin`` (the env's ``attitude_unrecoverable`` cost)."""
    att = profiles["e_att"]
    if max(steps) > att.shape[1] or min(steps) < 1:
        raise ValueError(f"steps must lie in 1..{att.shape[1]}, got {list(steps)}")
    classes = np.array([failure_class(r) for r in profiles["records"]])
    rows = []
    for c in ["success", *CLASSES]:
        sel = classes == c
        if not sel.any():
            continue
        a = att[sel]
        rows.append({"class": c, "episodes": int(sel.sum()),
                     "at_step": {s: float(a[:, s - 1].mean()) for s in steps},
                     "peak": float(a.max(axis=1).mean()), "peak_step": float(a.argmax(axis=1).mean() + 1),
                     "crossed": float((a > eps_att).any(axis=1).mean())})
        if margin is not None:
            over = a > eps_att + np.asarray(margin, dtype=float)[None, :]
            rows[-1].update(unrecoverable_episodes=float(over.any(axis=1).mean()), unrecoverable_steps=float(over.mean()))
    return rows


def table(rows: List[Dict[str, Any]]) -> str:
    steps = list(rows[0]["at_step"]) if rows else list(STEPS)
    unrec = bool(rows) and "unrecoverable_episodes" in rows[0]
    extra = " unrecoverable: episodes | unrecoverable: steps |" if unrec else ""
    lines = ["| outcome | episodes | " + " | ".join(f"e_att at step {s}" for s in steps)
             + " | mean peak | peak at step | crossed the threshold |" + extra,
             "|---|---|" + "---|" * (len(steps) + 3 + 2 * unrec)]
    for r in rows:
        tail = f" {r['unrecoverable_episodes']:.2f} | {r['unrecoverable_steps']:.3f} |" if unrec else ""
        lines.append(f"| {r['class']} | {r['episodes']} | " + " | ".join(f"{r['at_step'][s]:.3f}" for s in steps)
                     + f" | {r['peak']:.3f} | {r['peak_step']:.1f} | {r['crossed']:.2f} |" + tail)
    return "\n".join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    from envs.space_manipulator import model as robot
    from envs.space_manipulator.task import DEFAULT_REWARD, attitude_recovery_margin
    from ..evaluation import load_model, model_env_kwargs

    parser = argparse.ArgumentParser(prog="python -m sb3_dacmp.analysis.attitude_profile",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="a saved DualPPO model, or 'reference'")
    parser.add_argument("--episodes", type=int, default=256)
    parser.add_argument("--seed", type=int, default=777, help="the episodes (default 777: the training curves' episodes)")
    parser.add_argument("--n-envs", type=int, default=64)
    args = parser.parse_args(argv)
    th.set_num_threads(1)
    try:
        model = load_model(args.model)
        kw = {k: v for k, v in model_env_kwargs(model).items() if k != "backend"}
        prof = attitude_profiles(model, args.episodes, args.seed, args.n_envs, kw)
        n = prof["e_att"].shape[1]
        margin = attitude_recovery_margin(n - np.arange(1, n + 1), prof["control_dt"], robot.BUS_TORQUE_LIMIT,
                                          robot.BUS_INERTIA)
        rows = summary(prof, DEFAULT_REWARD.eps_att, margin=margin)
    except ValueError as e:
        parser.error(str(e))
    print(f"{args.model}: {args.episodes} momentum episodes, seed {args.seed}, deterministic")
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
