"""How much the goal configuration's straight path turns the bus, against how the episodes ended:
``python -m sb3_dacmp.analysis.goal_attitude EVAL.json [EVAL.json ...]``.

A free-floating arm that moves with zero angular momentum leaves the bus turned by an angle that
depends on the joint-space path it takes, not on its speed; the bus torque (±0.1 N·m) can take
back only about 0.03 rad per axis in an episode. For each episode of an evaluation this command
regenerates its target (the evaluation's seed and number of envs give every model the same
targets: env i is seeded seed + i and runs a fixed share of the episodes), takes the goal
configuration the env picked at reset (``goal_choice``, the evaluation's own) and computes the bus
rotation a straight joint-space motion from the start to it would leave
(``envs.space_manipulator.momentum.straight_path_attitude``), and the same for the least-turning
collision-free IK solution of the target. It prints, per bin of the goal's straight-path
rotation, the episodes, their success rate and the rate of failures on the bus attitude alone
(pose within its thresholds, attitude not, no contact), and how the episodes would spread over the
bins with the least-turning goal.

``--pair NEAREST.json ATTITUDE.json`` compares two evaluations of the same episodes, one of a
model trained and evaluated with ``goal_choice="nearest"``, one with ``"attitude"``: their
success where the two rules pick the same goal and where they differ, and, for a rule "the nearest
goal unless its straight path turns the bus by at least T", the episodes it would switch and a
*mixed* success rate (the nearest-rule model's outcome where the rule keeps the nearest goal, the
attitude-rule model's where it switches) — an estimate from two models trained on different goal
distributions, a guide to which T to train, not a result.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Dict, List, Sequence

import numpy as np

from ..evaluation import _quota  # the evaluation's own split of episodes over envs
from .failures import THRESHOLDS, read_evaluation

BINS = (0.0, 0.03, 0.05, 0.08, np.inf)  # rad: below the torque's reach, the threshold, and beyond
NOMINAL_KEYS = {"backend", "episode_steps", "goal_choice", "observation", "goal_joint_obs", "bus_obs", "coupling_obs", "forecast_obs", "base_forecast_obs", "forecast_grad_obs"}  # options that do not change the draws


def episode_goals(episodes: int, seed: int, n_envs: int, goal_choice: str = "nearest", backend: str = "pybullet") -> Dict[str, np.ndarray]:
    """The targets and goal configurations of an evaluation's episodes, in its record order
    (by env, then episode): ``start`` (E, 6), ``goal`` (E, 6; NaN where none), ``target_pos`` (E, 3),
    ``target_rot`` (E, 3, 3), and the straight-path rotation of the goal (``goal_attitude``) and of the
    least-turning collision-free solution (``best`` (E, 6), ``best_attitude``)."""
    from envs.space_manipulator.env import SpaceManipulatorEnv
    from envs.space_manipulator.momentum import attitude_costs

    out: Dict[str, list] = {k: [] for k in ("start", "goal", "best", "target_pos", "target_rot", "goal_attitude", "best_attitude")}
    for i, quota in enumerate(_quota(episodes, n_envs)):
        env = SpaceManipulatorEnv(backend=backend, goal_choice=goal_choice)  # the evaluation's collision checks
        att = SpaceManipulatorEnv(backend=backend, goal_choice="attitude")  # the same draws, the least-turning goal
        try:
            for e in range(quota):
                env.reset(seed=seed + i if e == 0 else None)
                att.reset(seed=seed + i if e == 0 else None)
                core = env.unwrapped.core
                q0 = core.initial_joint_angles
                out["start"].append(q0.copy())
                out["goal"].append(core.goal[0].copy())
                out["target_pos"].append(core.target_pos0[0].copy())
                out["target_rot"].append(core.target_rot0[0].copy())
                has = not np.isnan(core.goal[0]).any()
                out["goal_attitude"].append(attitude_costs(q0, core.goal[0])[0] if has else np.nan)
                best = att.unwrapped.core.goal[0]
                out["best"].append(best.copy())
                out["best_attitude"].append(attitude_costs(q0, best)[0] if has else np.nan)
        finally:
            env.close()
            att.close()
    return {k: np.asarray(v) for k, v in out.items()}


def attitude_only_failures(records: Sequence[dict]) -> np.ndarray:
    """Per episode: failed, without contact, pose means within their thresholds, attitude mean not."""
    (pos_key, pos_eps), (ori_key, ori_eps), (att_key, att_eps) = THRESHOLDS["pos"], THRESHOLDS["ori"], THRESHOLDS["att"]
    return np.array([not r["success"] and not r.get("collision", 0) and r[pos_key] <= pos_eps and r[ori_key] <= ori_eps
                     and r[att_key] > att_eps for r in records])


def binned(goal_attitude: np.ndarray, best_attitude: np.ndarray, records: Sequence[dict]) -> List[Dict[str, Any]]:
    """One row per bin of ``BINS``: episodes, success rate, attitude-alone failure rate, and the
    episodes whose least-turning goal falls in the bin."""
    success = np.array([bool(r["success"]) for r in records])
    att_only = attitude_only_failures(records)
    rows = []
    for lo, hi in zip(BINS[:-1], BINS[1:]):
        m = (goal_attitude >= lo) & (goal_attitude < hi)
        rows.append({"bin": (lo, hi), "episodes": int(m.sum()), "success": float(success[m].mean()) if m.any() else float("nan"),
                     "attitude_alone": float(att_only[m].mean()) if m.any() else float("nan"),
                     "least_turning_episodes": int(((best_attitude >= lo) & (best_attitude < hi)).sum())})
    return rows


def table(name: str, rows: List[Dict[str, Any]], asr: float) -> str:
    lines = [f"{name} (ASR {asr:.3f})", "| goal's straight-path bus rotation [rad] | episodes | success | fail: attitude alone "
             "| episodes with the least-turning goal |", "|---|---|---|---|---|"]
    for r in rows:
        lo, hi = r["bin"]
        label = f"≥ {lo:g}" if np.isinf(hi) else f"{lo:g} – {hi:g}"
        lines.append(f"| {label} | {r['episodes']} | {r['success']:.3f} | {r['attitude_alone']:.3f} | {r['least_turning_episodes']} |")
    return "\n".join(lines)


PAIR_THRESHOLDS = (0.03, 0.05, 0.06, 0.08)  # rad


def paired_rules(goals: Dict[str, np.ndarray], nearest: Sequence[dict], attitude: Sequence[dict],
                 thresholds: Sequence[float] = PAIR_THRESHOLDS) -> Dict[str, Any]:
    """``--pair``'s numbers (see the module docstring) from ``episode_goals`` of the nearest rule
    and the two evaluations' per-episode records, in the same order."""
    if len(nearest) != len(attitude) or len(nearest) != len(goals["goal"]):
        raise ValueError(f"the evaluations hold {len(nearest)} and {len(attitude)} episodes, the goals {len(goals['goal'])}")
    s_n = np.array([bool(r["success"]) for r in nearest])
    s_a = np.array([bool(r["success"]) for r in attitude])
    same = np.all(np.abs(goals["goal"] - goals["best"]) <= 1e-9, axis=1)
    out: Dict[str, Any] = {"same_goal": {"episodes": int(same.sum()), "nearest": float(s_n[same].mean()), "attitude": float(s_a[same].mean())},
                           "other_goal": {"episodes": int((~same).sum()), "nearest": float(s_n[~same].mean()),
                                          "attitude": float(s_a[~same].mean())}, "rules": []}
    for t in thresholds:
        switch = ~same & (goals["goal_attitude"] >= t)
        out["rules"].append({"threshold": float(t), "switched": int(switch.sum()),
                             "nearest_on_switched": float(s_n[switch].mean()) if switch.any() else float("nan"),
                             "attitude_on_switched": float(s_a[switch].mean()) if switch.any() else float("nan"),
                             "mixed": float(np.where(switch, s_a, s_n).mean())})
    return out


def _print_pair(names: Sequence[str], res: Dict[str, Any]) -> None:
    print(f"nearest rule: {names[0]}; attitude rule: {names[1]}")
    print("| episodes | count | success, nearest rule | success, attitude rule |\n|---|---|---|---|")
    for key, label in (("same_goal", "both rules pick the same goal"), ("other_goal", "the rules differ")):
        r = res[key]
        print(f"| {label} | {r['episodes']} | {r['nearest']:.3f} | {r['attitude']:.3f} |")
    print("\n| switch where the nearest goal turns the bus ≥ [rad] | switched | success there, nearest | … attitude "
          "| mixed (estimate) |\n|---|---|---|---|---|")
    for r in res["rules"]:
        print(f"| {r['threshold']:g} | {r['switched']} | {r['nearest_on_switched']:.3f} | {r['attitude_on_switched']:.3f} | {r['mixed']:.3f} |")


def main(argv: List[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sb3_dacmp.analysis.goal_attitude", description=__doc__.splitlines()[0])
    parser.add_argument("evaluations", nargs="*", type=Path, help="evaluation JSONs with per-episode records")
    parser.add_argument("--pair", nargs=2, type=Path, metavar=("NEAREST.json", "ATTITUDE.json"), default=None,
                        help="two evaluations of the same episodes, goal_choice nearest and attitude: see the module docstring")
    args = parser.parse_args(argv)
    if not args.evaluations and args.pair is None:
        parser.error("give evaluation JSONs, or --pair NEAREST.json ATTITUDE.json")
    cache: Dict[tuple, Dict[str, np.ndarray]] = {}
    if args.pair is not None:
        pair = []
        for path, rule in zip(args.pair, ("nearest", "attitude")):
            try:
                data = read_evaluation(path)
            except ValueError as e:
                parser.error(str(e))
            got = (data["config"].get("env_kwargs") or {}).get("goal_choice", "nearest")
            if got != rule:
                parser.error(f"--pair: {path} was evaluated with goal_choice={got!r}; its place takes {rule!r}")
            pair.append(data)
        cfgs = [(len(d["per_episode"]), int(d["config"]["seed"]), int(d["config"]["n_envs"])) for d in pair]
        if cfgs[0] != cfgs[1]:
            parser.error(f"--pair: the evaluations ran other episodes (episodes, seed, n_envs): {cfgs[0]} and {cfgs[1]}")
        goals = episode_goals(*cfgs[0])
        _print_pair([p.stem for p in args.pair], paired_rules(goals, pair[0]["per_episode"], pair[1]["per_episode"]))
        print()
    for path in args.evaluations:
        try:
            data = read_evaluation(path)
        except ValueError as e:
            parser.error(str(e))
        cfg = data["config"]
        env_kwargs = cfg.get("env_kwargs") or {}
        other = sorted(k for k, v in env_kwargs.items() if k not in NOMINAL_KEYS and v not in (None, False, 0, 0.0))
        if other:
            parser.error(f"{path}: evaluated under {other}; this command regenerates nominal episodes only")
        key = (len(data["per_episode"]), int(cfg["seed"]), int(cfg["n_envs"]), env_kwargs.get("goal_choice", "nearest"),
               env_kwargs.get("backend", "pybullet"))
        if key not in cache:
            cache[key] = episode_goals(*key)
        goals = cache[key]
        print(table(path.stem, binned(goals["goal_attitude"], goals["best_attitude"], data["per_episode"]), float(data["ASR"])))
        reach = {k: np.nanmedian(np.abs(goals[k] - goals["start"]).max(1)) for k in ("goal", "best")}
        print(f"median largest joint displacement from the start: the goal {reach['goal']:.2f} rad, "
              f"the least-turning solution {reach['best']:.2f} rad")
        print()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
