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
back (the env's ``attitude_unrecoverable`` cost). The effort columns say how hard the bus torque
worked against the episode's final attitude error in three windows of the episode
(:func:`torque_effort`: 1 = the most the ±0.1 N·m box allows in that direction, 0 = none, −1 = the
most the other way): where the attitude-alone failures already show ~1 from the start, the bus
agent is doing what it can and the arm's path is what fails them.
"""

from __future__ import annotations

import argparse
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import torch as th

from .failures import CLASSES, failure_class

STEPS = (5, 10, 20, 30, 40, 50)  # 1-based steps the table shows
EFFORT_WINDOWS = ((1, 15), (16, 35), (36, 50))  # 1-based, inclusive: the arm's large motion, the middle, the hold


def torque_effort(torque: np.ndarray, bus_rot: np.ndarray, final_rotvec: np.ndarray, limit: float) -> np.ndarray:
    """Per step, how much of the bus torque's reach pushes against the final attitude error:
    (τ/limit)·(−d) / ‖d‖₁ with d = R^T u the final error's direction u (unit rotation vector, inertial
    frame) in the bus frame of that step, τ (T, 3) the delivered torque in the bus frame and R (T,
    3, 3) the bus rotation. Over the box |τ_i| <= limit the largest value is 1 (τ = −limit sign(d)),
    the smallest −1; 0 where there is no torque or no final error."""
    torque, bus_rot, final_rotvec = (np.asarray(x, dtype=float) for x in (torque, bus_rot, final_rotvec))
    norm = np.linalg.norm(final_rotvec)
    if norm == 0:
        return np.zeros(len(torque))
    d = np.einsum("tji,j->ti", bus_rot, final_rotvec / norm)  # R^T u per step
    return -np.sum(torque / limit * d, axis=1) / np.abs(d).sum(axis=1)


def attitude_profiles(model, episodes: int, seed: int, n_envs: int = 64,
                      env_kwargs: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    """``{"e_att", "e_pos", "e_ori": (episodes, steps) arrays, "records": [episode_metrics], "control_dt"}``
    from deterministic rollouts on ``SpaceManipulatorVecEnv(n_envs, **env_kwargs)`` seeded ``seed``."""
    from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
    from ..evaluation import ModelActor

    if episodes < 1 or n_envs < 1:
        raise ValueError(f"episodes and n_envs must be >= 1, got {episodes} and {n_envs}")
    env = SpaceManipulatorVecEnv(n_envs, **(env_kwargs or {}))
    env.seed(seed)
    obs = env.reset()
    actor = ModelActor(model, n_envs, True)  # a residual model's prior added, as in training
    actor.start(env)
    from envs.space_manipulator import model as robot
    from envs.space_manipulator.kinematics import quat_to_matrix, rotation_log

    keys = ("e_att", "e_pos", "e_ori")
    running: List[Dict[str, List[Any]]] = [{k: [] for k in keys + ("torque", "quat")} for _ in range(n_envs)]
    done: List[Dict[str, List[Any]]] = []
    records: List[Dict[str, float]] = []
    while len(done) < episodes:
        obs, _, dones, infos = env.step(actor(obs))
        actor.observe(env, dones, infos)
        for i, info in enumerate(infos):
            for k in keys:
                running[i][k].append(float(info[k]))
            running[i]["torque"].append(np.asarray(info["bus_torque"], float))
            running[i]["quat"].append(np.asarray(info["base_quat"], float))
            if dones[i]:
                if len(done) < episodes:
                    done.append(running[i])
                    records.append(dict(info["episode_metrics"]))
                running[i] = {k: [] for k in running[i]}
    lengths = {len(d["e_att"]) for d in done}
    if len(lengths) != 1:
        raise ValueError(f"episodes of different lengths {sorted(lengths)}; profiles need one episode length")
    out = {k: np.array([d[k] for d in done]) for k in keys}
    # the bus torque's effort against each episode's final error; the rotation *before* each step
    # is the frame its torque acted in (the preceding step's, the initial attitude at step 1)
    effort = []
    for d in done:
        rot = quat_to_matrix(np.array(d["quat"]))
        before = np.concatenate([np.eye(3)[None], rot[:-1]])
        effort.append(torque_effort(np.array(d["torque"]), before, rotation_log(rot[-1]), robot.BUS_TORQUE_LIMIT))
    out["effort"] = np.array(effort)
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
        if "effort" in profiles:
            e = profiles["effort"][sel]
            rows[-1]["effort"] = {w: float(e[:, w[0] - 1:w[1]].mean()) for w in EFFORT_WINDOWS if w[1] <= e.shape[1]}
        if margin is not None:
            over = a > eps_att + np.asarray(margin, dtype=float)[None, :]
            rows[-1].update(unrecoverable_episodes=float(over.any(axis=1).mean()), unrecoverable_steps=float(over.mean()))
    return rows


def table(rows: List[Dict[str, Any]]) -> str:
    steps = list(rows[0]["at_step"]) if rows else list(STEPS)
    unrec = bool(rows) and "unrecoverable_episodes" in rows[0]
    extra = " unrecoverable: episodes | unrecoverable: steps |" if unrec else ""
    windows = list(rows[0].get("effort", {})) if rows else []
    extra += "".join(f" effort, steps {a}–{b} |" for a, b in windows)
    lines = ["| outcome | episodes | " + " | ".join(f"e_att at step {s}" for s in steps)
             + " | mean peak | peak at step | crossed the threshold |" + extra,
             "|---|---|" + "---|" * (len(steps) + 3 + 2 * unrec + len(windows))]
    for r in rows:
        tail = f" {r['unrecoverable_episodes']:.2f} | {r['unrecoverable_steps']:.3f} |" if unrec else ""
        tail += "".join(f" {r['effort'][w]:+.2f} |" for w in windows)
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
