"""Evaluate a policy on ``SpaceManipulator-v0`` with the paper's metrics (section 4.1).

``python -m sb3_dacmp.evaluate --expert | --model run.zip | --folder logs [--episodes 1000] [--seed 0]
[--n-envs 2] [--backend pybullet] [--json out.json] [scenario flags]`` evaluates the non-learning
RRT*+PID baseline (the paper's prior policy), a saved DualPPO model, or the latest model of an
rl-zoo3 log folder, and prints ASR, APE, AOE, ABAE, collision rate and mean time to first success as a table. Every
robustness scenario of the env is a flag (``--target-spin 0.1``, ``--wheel-capacity 3`` ...).
The run is deterministic for a given seed and number of envs (environment i is seeded with
seed + i; each env runs a fixed share of the episodes), up to RRT* paths planned under a time
budget.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from dataclasses import fields
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np

from envs.space_manipulator import SpaceManipulatorEnv, Scenario, aggregate_metrics

METRIC_ROWS = (
    ("ASR", "ASR", ""),
    ("safe success rate (SSR)", "SSR", ""),
    ("APE", "APE", "m"),
    ("AOE", "AOE", "rad"),
    ("ABAE", "ABAE", "rad"),
    ("collision rate", "collision_rate", ""),
    ("mean first success step", "mean_first_success_step", "step"),
)


def _make_env(env_kwargs: Dict[str, Any]):
    return lambda: SpaceManipulatorEnv(**env_kwargs)


def make_vec_env(n_envs: int, env_kwargs: Dict[str, Any]):
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    if env_kwargs.get("backend") == "momentum":  # one batched env; env i seeded like SpaceManipulatorEnv(seed + i)
        from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv

        return SpaceManipulatorVecEnv(n_envs, **env_kwargs)
    fns = [_make_env(env_kwargs) for _ in range(n_envs)]
    return DummyVecEnv(fns) if n_envs == 1 else SubprocVecEnv(fns, start_method="fork")


def _run_episodes(venv, episodes: int, n_envs: int, act, on_reset, on_done, progress: bool) -> List[Dict[str, Any]]:
    """Step ``venv`` until each env has finished its share of ``episodes``; per-episode metrics."""
    quota = [episodes // n_envs + (i < episodes % n_envs) for i in range(n_envs)]
    per_env: List[List[Dict[str, Any]]] = [[] for _ in range(n_envs)]
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, unit="ep", file=sys.stderr)
    try:
        obs = venv.reset()
        infos = list(venv.reset_infos)
        for i in range(n_envs):
            on_reset(i, infos[i])
        while any(len(per_env[i]) < quota[i] for i in range(n_envs)):
            obs, _, dones, step_infos = venv.step(act(obs, infos))
            infos = list(step_infos)
            for i in np.flatnonzero(dones):
                if len(per_env[i]) < quota[i]:
                    per_env[i].append(on_done(i, step_infos[i]))
                    if bar is not None:
                        bar.update(1)
                infos[i] = venv.reset_infos[i]
                on_reset(i, infos[i])
    finally:
        if bar is not None:
            bar.close()
    return [r for rows in per_env for r in rows]


def _metrics(i: int, info: Dict[str, Any]) -> Dict[str, Any]:
    return dict(info["episode_metrics"])


EXPERT_KINDS = {"rrt": "RRT*+PID", "gjm": "GJM+PID"}


def gjm_failure_cause(record: Dict[str, Any], info: Dict[str, Any], counts: Dict[str, int]) -> str:
    """Why a generalized-Jacobian episode failed, from its final step and the limits that acted:
    ``success``; ``collision`` (a contact happened); ``bus_drift`` (the flange ended within the pose
    thresholds but the bus attitude did not); else the first limit that acted — ``collision_avoid``,
    ``joint_limit``, ``singular`` (damping on) — or ``slow`` (none did: not converged in time)."""
    from envs.space_manipulator.task import DEFAULT_REWARD as cfg

    if record["success"]:
        return "success"
    if record["collision"]:
        return "collision"
    if info["e_pos"] <= cfg.eps_pos and info["e_ori"] <= cfg.eps_ori:
        return "bus_drift"
    for k in ("collision_avoid", "joint_limit", "singular"):
        if counts[k]:
            return k
    return "slow"


def evaluate_expert(
    episodes: int = 1000,
    seed: int = 0,
    n_envs: int = 1,
    env_kwargs: Optional[Dict[str, Any]] = None,
    expert_kwargs: Optional[Dict[str, Any]] = None,
    progress: bool = False,
    kind: str = "rrt",
) -> Dict[str, Any]:
    """Run a model-based baseline for ``episodes`` episodes; return aggregate and per-episode
    metrics. ``kind``: ``"rrt"`` — the paper's RRT*+PID prior; ``"gjm"`` — the generalized-
    Jacobian servo with the PID (``sb3_dacmp/experts/gjm.py``), each episode with its failure
    cause (``failure_causes`` counts them)."""
    from sb3_dacmp.experts import paper_prior
    from sb3_dacmp.experts.gjm import gjm_prior

    if kind not in EXPERT_KINDS:
        raise ValueError(f"kind must be one of {tuple(EXPERT_KINDS)}, got {kind!r}")
    if episodes < 1 or n_envs < 1:
        raise ValueError(f"episodes and n_envs must be >= 1, got {episodes}, {n_envs}")
    env_kwargs = dict(env_kwargs or {})
    venv = make_vec_env(n_envs, env_kwargs)
    expert = (paper_prior if kind == "rrt" else gjm_prior)(n_envs, **dict(expert_kwargs or {}))
    status: List[Dict[str, Any]] = [{} for _ in range(n_envs)]

    def on_reset(i, info):
        expert.reset(i, info)
        status[i] = dict(expert.status[i]["manipulator"])

    def act(obs, infos):
        proposal = expert.act(infos)
        return [{k: v[i] for k, v in proposal.items()} for i in range(n_envs)]

    def with_plan(i, info):
        record = _metrics(i, info)
        record["planning_status"] = status[i]["status"]
        record["planning_time"] = status[i]["planning_time"]
        if kind == "gjm":
            counts = dict(expert.parts["manipulator"].counts[i])
            record.update({f"{k}_steps": v for k, v in counts.items() if k != "steps"})
            record["failure_cause"] = gjm_failure_cause(record, info, counts)
        return record

    try:
        venv.seed(seed)
        records = _run_episodes(venv, episodes, n_envs, act, on_reset, with_plan, progress)
    finally:
        venv.close()
        expert.close()
    result = aggregate_metrics(records)
    times = np.array([r["planning_time"] for r in records])
    statuses = [r["planning_status"] for r in records]
    result["planning"] = {
        "status_counts": {s: statuses.count(s) for s in sorted(set(statuses))},
        "median_time_s": float(np.median(times)),
        "p95_time_s": float(np.percentile(times, 95)),
    }
    if kind == "gjm":
        causes = [r["failure_cause"] for r in records]
        result["failure_causes"] = {c: causes.count(c) for c in sorted(set(causes))}
    result["config"] = {"policy": EXPERT_KINDS[kind], "episodes": episodes, "seed": seed, "n_envs": n_envs, "env_kwargs": env_kwargs,
                        "expert_kwargs": dict(expert_kwargs or {})}
    result["per_episode"] = records
    return result


def load_model(path: Path):
    """A saved model of an algorithm this package provides (DualPPO and the baselines on it, or
    SplitTD3), with a clear error."""
    from sb3_dacmp import DualPPO
    from sb3_dacmp.baselines import SplitTD3

    path = Path(path)
    if not path.exists():
        raise ValueError(f"--model {path}: no such file")
    errors = []
    for cls in (DualPPO, SplitTD3):
        try:
            return cls.load(path, device="cpu")
        except Exception as e:  # SB3 raises many kinds for a foreign or damaged zip
            errors.append(f"{cls.__name__}: {type(e).__name__}: {e}")
    raise ValueError(f"--model {path}: not a model saved by this package ({'; '.join(errors)})")


def find_zoo_model(folder: Path, algo: str, env_id: str, exp_id: Optional[int] = None) -> Path:
    """``folder/algo/env_id_<exp_id>/env_id.zip`` as rl-zoo3 writes it; the latest experiment if
    ``exp_id`` is None."""
    base = Path(folder) / algo
    pattern = re.compile(rf"^{re.escape(env_id)}_(\d+)$")
    runs = sorted((int(m.group(1)), p) for p in base.glob(f"{env_id}_*") if (m := pattern.match(p.name)))
    if exp_id is not None:
        runs = [r for r in runs if r[0] == exp_id]
    if not runs:
        what = f"experiment {exp_id}" if exp_id is not None else "experiment"
        raise ValueError(f"--folder {folder}: no {what} of {algo} on {env_id} under {base}")
    path = runs[-1][1] / f"{env_id}.zip"
    if not path.exists():
        raise ValueError(f"--folder {folder}: {path} does not exist (did the run finish?)")
    return path


def evaluate_model(
    model, episodes: int = 1000, seed: int = 0, n_envs: int = 1, env_kwargs: Optional[Dict[str, Any]] = None,
    deterministic: bool = True, progress: bool = False, threads: Optional[int] = None,
) -> Dict[str, Any]:
    """Evaluate a trained dual-agent model (its ``predict``) with the paper's metrics.

    :param threads: torch threads of this process while it evaluates (restored after); None:
        1 when the envs run in worker processes (PyBullet, ``n_envs`` > 1), whose cores torch's
        own threads would otherwise compete for, else unchanged; 0: unchanged
    """
    import torch as th

    env_kwargs = dict(env_kwargs or {})
    if threads is None:
        threads = 1 if n_envs > 1 and env_kwargs.get("backend", "pybullet") != "momentum" else 0
    if isinstance(threads, bool) or not isinstance(threads, int) or threads < 0:
        raise ValueError(f"threads must be an integer >= 0 (0: leave torch's setting), got {threads!r}")
    before = th.get_num_threads()
    venv = make_vec_env(n_envs, env_kwargs)
    spec = getattr(model, "view_spec", None)  # a baseline trained on a single-agent view: the same view here
    if spec is not None:
        from envs.wrappers import AgentView

        venv = AgentView(venv, **spec)
    try:
        if threads:
            th.set_num_threads(threads)
        venv.seed(seed)
        records = _run_episodes(
            venv, episodes, n_envs, lambda obs, infos: model.predict(obs, deterministic=deterministic)[0],
            lambda i, info: None, _metrics, progress,
        )
    finally:
        th.set_num_threads(before)
        venv.close()
    result = aggregate_metrics(records)
    result["config"] = {"policy": type(model).__name__, "episodes": episodes, "seed": seed, "n_envs": n_envs,
                        "env_kwargs": env_kwargs, "deterministic": deterministic, "view": spec}
    result["per_episode"] = records
    return result


def format_table(result: Dict[str, Any], title: str) -> str:
    lines = [title, f"{'metric':<26}{'value':>12}  unit"]
    for label, key, unit in METRIC_ROWS:
        lines.append(f"{label:<26}{result[key]:>12.4f}  {unit}")
    if "planning" in result:
        p = result["planning"]
        lines.append(f"{'planning median / p95':<26}{p['median_time_s']:>7.3f} / {p['p95_time_s']:.3f}  s")
        lines.append(f"{'planning outcomes':<26}{json.dumps(p['status_counts'])}")
    if "failure_causes" in result:
        lines.append(f"{'episodes by outcome':<26}{json.dumps(result['failure_causes'])}")
    return "\n".join(lines)


def _scenario_flags(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("robustness scenarios (see envs/space_manipulator/scenario.py)")
    for f in fields(Scenario):
        flag = f"--{f.name.replace('_', '-')}"
        if f.name == "wheel_model":
            group.add_argument(flag, choices=("physical", "budget"), default=None, dest=f.name, help=f"default {f.default}")
            continue
        kind = int if f.name in ("disturbance_step", "obs_error_steps") else float
        group.add_argument(flag, type=kind, default=None, dest=f.name, help=f"default {f.default}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sb3_dacmp.evaluate", description=__doc__.split("\n\n")[0])
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--expert", nargs="?", const="rrt", choices=tuple(EXPERT_KINDS),
                      help="evaluate a model-based baseline: rrt (default; RRT*+PID, the paper's prior) or gjm "
                           "(generalized-Jacobian servo + PID)")
    what.add_argument("--model", type=Path, help="evaluate a saved model (DualPPO .zip)")
    what.add_argument("--folder", type=Path, help="evaluate the model of an rl-zoo3 log folder (with --algo, --env, --exp-id)")
    parser.add_argument("--algo", default="dualppo")
    parser.add_argument("--env", default="SpaceManipulator-v0")
    parser.add_argument("--exp-id", type=int, default=None, help="rl-zoo3 experiment number (default: the latest)")
    parser.add_argument("--episodes", type=int, default=1000, help="evaluation episodes (default 1000, the paper's N_e)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-envs", type=int, default=1, help="parallel environments (subprocesses when > 1)")
    parser.add_argument("--episode-steps", type=int, default=50)
    parser.add_argument("--planning-time", type=float, default=0.5, help="RRT* time budget per episode (s)")
    parser.add_argument("--backend", choices=("pybullet", "momentum"), default="pybullet", help="physics of the evaluation env")
    parser.add_argument("--stochastic", action="store_true", help="sample model actions instead of the mean")
    parser.add_argument("--json", type=Path, default=None, help="also write the results (with per-episode rows) as JSON")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    _scenario_flags(parser)
    args = parser.parse_args(argv)
    env_kwargs: Dict[str, Any] = {"episode_steps": args.episode_steps, "backend": args.backend}
    env_kwargs.update({f.name: getattr(args, f.name) for f in fields(Scenario) if getattr(args, f.name) is not None})
    try:
        SpaceManipulatorEnv(**env_kwargs).close()  # validate flags before starting workers
        if args.expert:
            kwargs = {"planning_time": args.planning_time, "seed": args.seed} if args.expert == "rrt" else {}
            result = evaluate_expert(args.episodes, args.seed, args.n_envs, env_kwargs, kwargs,
                                     progress=not args.no_progress, kind=args.expert)
            title = EXPERT_KINDS[args.expert]
        else:
            if args.folder is not None:
                args.model = find_zoo_model(args.folder, args.algo, args.env, args.exp_id)
            model = load_model(args.model)
            result = evaluate_model(model, args.episodes, args.seed, args.n_envs, env_kwargs,
                                    deterministic=not args.stochastic, progress=not args.no_progress)
            title = f"{args.model}"
    except ValueError as e:
        parser.error(str(e))
    print(format_table(result, f"{title} over {args.episodes} episodes (seed {args.seed}, {args.backend} physics)"))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2, default=float))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
