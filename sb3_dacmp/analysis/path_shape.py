"""How far the arm's joint path bends, and how much bus rotation the bend saves:
``python -m sb3_dacmp.analysis.path_shape [--model M ...] [--pool POOL.npz]``.

With zero angular momentum and no bus torque a free-floating arm leaves its bus turned by an angle
that depends on the joint-space path alone (``envs.space_manipulator.momentum``). Two paths with the
same end points can leave very different rotations: a straight one, and one that bends so that its
segments' rotations cancel. This command measures which kind a policy moves along. For every
episode it takes the joint path q(0..T) (deterministic rollouts of a model on the batched momentum
env with the model's own env keywords, or the plans of a trajectory-optimisation plan pool) and
computes

* the *chord rotation*: what the straight path from q(0) to q(T) would leave (``momentum.straight_path_attitude``);
* the *path rotation*: what the path actually taken leaves (``momentum.path_attitude``: the arm's share of
  the bus rotation, without the bus torque);
* the *bend*: the path's largest distance from the chord, over the chord's length.

It prints, per bin of the chord rotation, the episodes, their mean bend, chord and path rotation
and (models) the success rate. A path rotation well below the chord rotation in the upper bins is
a path that bends to cancel its own rotation — what the optimiser's plans do; a path rotation
near the chord rotation is a near-straight path.
"""

from __future__ import annotations

import argparse
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch as th

from envs.space_manipulator.momentum import path_attitude

BINS = (0.0, 0.03, 0.05, 0.08, np.inf)  # rad, as in goal_attitude


def bend(paths: np.ndarray) -> np.ndarray:
    """Each path's largest distance (joint space, rad) from the straight segment between its end
    points, over that segment's length (0 for a straight path; NaN where the ends coincide)."""
    p = np.asarray(paths, float)
    a, b = p[:, :1], p[:, -1:]
    chord = b - a
    length = np.linalg.norm(chord[:, 0], axis=1)
    t = np.clip(np.einsum("btj,bsj->bt", p - a, chord) / np.maximum(length, 1e-12)[:, None] ** 2, 0.0, 1.0)
    dist = np.linalg.norm(p - (a + t[..., None] * chord), axis=2).max(axis=1)
    return np.where(length > 1e-9, dist / np.where(length > 1e-9, length, 1.0), np.nan)


def shape(paths: np.ndarray) -> Dict[str, np.ndarray]:
    """``chord_attitude``, ``path_attitude`` and ``bend`` (each (B,)) of joint paths (B, T + 1, 6)."""
    p = np.asarray(paths, float)
    s = np.linspace(0.0, 1.0, p.shape[1])[None, :, None]  # the chord, cut into as many segments as the path
    chord = path_attitude(p[:, :1] + s * (p[:, -1:] - p[:, :1]))
    return {"chord_attitude": chord, "path_attitude": path_attitude(p), "bend": bend(p)}


def model_paths(model, episodes: int, seed: int, n_envs: int = 64,
                env_kwargs: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    """Joint paths (E, T + 1, 6) of deterministic rollouts on ``SpaceManipulatorVecEnv(n_envs,
    **env_kwargs)`` seeded ``seed``, with each episode's ``episode_metrics`` (``records``)."""
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from ..evaluation import ModelActor

    if episodes < 1 or n_envs < 1:
        raise ValueError(f"episodes and n_envs must be >= 1, got {episodes} and {n_envs}")
    env = SpaceManipulatorVecEnv(n_envs, **(env_kwargs or {}))
    env.seed(seed)
    obs = env.reset()
    actor = ModelActor(model, n_envs, True)  # a residual model's prior added, as in training
    actor.start(env)
    # each episode's start: the state its reset left (VecEnv.reset_infos, refreshed at every auto-reset)
    running: List[List[np.ndarray]] = [[np.asarray(env.reset_infos[i]["joint_angles"], float).copy()] for i in range(n_envs)]
    paths, records = [], []
    while len(paths) < episodes:
        obs, _, dones, infos = env.step(actor(obs))
        actor.observe(env, dones, infos)
        for i, info in enumerate(infos):
            running[i].append(np.asarray(info["joint_angles"], float).copy())  # the terminal step's state at a done
            if dones[i]:
                if len(paths) < episodes:
                    paths.append(np.stack(running[i]))
                    records.append(dict(info["episode_metrics"]))
                running[i] = [np.asarray(env.reset_infos[i]["joint_angles"], float).copy()]
    lengths = {len(p) for p in paths}
    if len(lengths) != 1:
        raise ValueError(f"episodes of different lengths {sorted(lengths)}")
    return {"paths": np.stack(paths), "records": records}


def pool_paths(pool_path: str) -> Dict[str, Any]:
    """Joint paths (P, T + 1, 6) of a plan pool's feasible plans (``python -m
    sb3_dacmp.experts.plan_pool``): the plan's joint velocities integrated over its control steps."""
    from ..experts.trajopt import _joint_path

    with np.load(pool_path, allow_pickle=False) as z:
        keep = z["done"] & z["feasible"]
        x0, controls = z["x0"][keep], z["controls"][keep]
    if not len(x0):
        raise ValueError(f"{pool_path} holds no feasible plan")
    return {"paths": np.stack([_joint_path(x[:6], u) for x, u in zip(x0, controls)]), "records": None}


def binned(sh: Dict[str, np.ndarray], records: Optional[Sequence[dict]] = None) -> List[Dict[str, Any]]:
    """One row per bin of the chord rotation: episodes, mean bend, chord and path rotation, and the
    success rate where ``records`` are given."""
    rows = []
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        sel = (sh["chord_attitude"] >= lo) & (sh["chord_attitude"] < hi)
        row: Dict[str, Any] = {"bin": (lo, hi), "episodes": int(sel.sum())}
        if sel.any():
            row.update({k: float(np.nanmean(sh[k][sel])) for k in ("bend", "chord_attitude", "path_attitude")})
            if records is not None:
                row["success"] = float(np.mean([bool(records[i]["success"]) for i in np.flatnonzero(sel)]))
        rows.append(row)
    return rows


def table(name: str, rows: List[Dict[str, Any]]) -> str:
    lines = [name, "| chord rotation [rad] | episodes | success | bend | chord rotation | path rotation |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        lo, hi = r["bin"]
        label = f"≥ {lo:g}" if np.isinf(hi) else f"{lo:g} – {hi:g}"
        if not r["episodes"]:
            lines.append(f"| {label} | 0 | | | | |")
            continue
        succ = f"{r['success']:.3f}" if "success" in r else "–"
        lines.append(f"| {label} | {r['episodes']} | {succ} | {r['bend']:.3f} | {r['chord_attitude']:.4f} | {r['path_attitude']:.4f} |")
    return "\n".join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    from ..evaluation import load_model, model_env_kwargs

    parser = argparse.ArgumentParser(prog="python -m sb3_dacmp.analysis.path_shape", description=__doc__.splitlines()[0])
    parser.add_argument("--model", nargs="*", default=[], help="saved DualPPO models (or 'reference')")
    parser.add_argument("--pool", nargs="*", default=[], help="plan pools (.npz) whose plans to measure")
    parser.add_argument("--episodes", type=int, default=256, help="momentum episodes per model")
    parser.add_argument("--seed", type=int, default=777, help="the episodes (default 777: the training curves' episodes)")
    parser.add_argument("--n-envs", type=int, default=64)
    args = parser.parse_args(argv)
    if not args.model and not args.pool:
        parser.error("give --model M ... and/or --pool POOL.npz ...")
    th.set_num_threads(1)
    out = []
    try:
        for m in args.model:
            model = load_model(m)
            kw = {k: v for k, v in model_env_kwargs(model).items() if k != "backend"}
            got = model_paths(model, args.episodes, args.seed, args.n_envs, kw)
            out.append(table(f"{m}: {args.episodes} momentum episodes, seed {args.seed}, deterministic",
                             binned(shape(got["paths"]), got["records"])))
        for p in args.pool:
            got = pool_paths(p)
            out.append(table(f"{p}: {len(got['paths'])} feasible plans", binned(shape(got["paths"]))))
    except ValueError as e:
        parser.error(str(e))
    print("\n\n".join(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
