"""Evaluate a policy on ``SpaceManipulator-v0`` with the paper's metrics (section 4.1).

``python -m sb3_dacmp.evaluate --expert | --model run.zip|reference | --folder logs [--episodes 1000] [--seed 0]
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
from dataclasses import fields
from pathlib import Path
from typing import Any, Dict

from envs.space_manipulator import Scenario, SpaceManipulatorEnv

from .checks import goal_choice_arg
from .experts.fallback import add_fallback_flags, fallback_from_args

# the core's public names, so that ``from sb3_dacmp.evaluate import evaluate_model`` keeps working
from .evaluation import (  # noqa: F401
    EXPERT_KINDS,
    GOAL_READING_KINDS,
    METRIC_ROWS,
    METRICS,
    PLANNING_KINDS,
    TRAJOPT_KINDS,
    OneEnvVecEnv,
    evaluate_expert,
    evaluate_model,
    find_zoo_model,
    format_table,
    gjm_failure_cause,
    load_model,
    make_vec_env,
    model_env_kwargs,
    planner_kwargs,
)


def parse_settings(items, flag: str) -> Dict[str, Any]:
    """``KEY=VALUE`` items: VALUE ``true`` / ``false``, a number, or else a string."""
    out: Dict[str, Any] = {}
    for item in items:
        key, sep, val = item.partition("=")
        if not sep or not key:
            raise ValueError(f"{flag} takes KEY=VALUE items, got {item!r}")
        if val.lower() in ("true", "false"):
            out[key] = val.lower() == "true"
        else:
            try:
                out[key] = int(val) if val.lstrip("-").isdigit() else float(val)
            except ValueError:
                out[key] = val
    return out


def set_prior_kwargs(model, settings: Dict[str, Any]) -> None:
    """Change a residual model's prior keywords (``model.residual_config["kwargs"]``), checked by
    building the prior once; refused for a model without a prior."""
    from .experts.base import make_expert

    config = getattr(model, "residual_config", None)
    if config is None:
        raise ValueError("--prior-setting changes a residual model's prior; this model has none (it was not trained with --residual)")
    new = {**config, "kwargs": {**config.get("kwargs", {}), **settings}}
    try:
        make_expert(new, 1).close()
    except TypeError as e:
        raise ValueError(f"--prior-setting {sorted(settings)}: the prior {config['class']} does not take them ({e})") from None
    model.residual_config = new


def _scenario_flags(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("robustness scenarios (see envs/space_manipulator/scenario.py)")
    for f in fields(Scenario):
        flag = f"--{f.name.replace('_', '-')}"
        if f.name == "randomize":  # domain randomisation is a training option: evaluation is on fixed scenarios
            continue
        if f.name == "wheel_model":
            group.add_argument(flag, choices=("physical", "budget"), default=None, dest=f.name, help=f"default {f.default}")
            continue
        kind = int if f.name in ("disturbance_step", "obs_error_steps") else float
        group.add_argument(flag, type=kind, default=None, dest=f.name, help=f"default {f.default}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sb3_dacmp.evaluate", description=__doc__.split("\n\n")[0])
    what = parser.add_mutually_exclusive_group(required=True)
    what.add_argument("--expert", nargs="?", const="rrt", choices=tuple(EXPERT_KINDS),
                      help="evaluate a model-based baseline: rrt (default; RRT*+PID, the paper's prior), gjm "
                           "(generalized-Jacobian servo + PID) or rrt-closed (RRT*+PID re-planning as the bus turns; "
                           "beyond the paper)")
    what.add_argument("--model", type=Path, help="evaluate a saved model (.zip), or 'reference': the shipped reference policy")
    what.add_argument("--folder", type=Path, help="evaluate the model of an rl-zoo3 log folder (with --algo, --env, --exp-id)")
    parser.add_argument("--algo", default="dualppo")
    parser.add_argument("--env", default="SpaceManipulator-v0")
    parser.add_argument("--exp-id", type=int, default=None, help="rl-zoo3 experiment number (default: the latest)")
    parser.add_argument("--episodes", type=int, default=1000, help="evaluation episodes (default 1000, the paper's N_e)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--n-envs", type=int, default=1, help="parallel environments (subprocesses when > 1)")
    parser.add_argument("--episode-scheme", choices=("env", "index"), default="env",
                        help="'env' (default, every committed evaluation's): env i seeded with seed + i, so the episodes "
                             "depend on --n-envs; 'index': episode k seeded by (seed, k), the same episodes for any --n-envs")
    parser.add_argument("--episode-steps", type=int, default=50)
    parser.add_argument("--planning-time", type=float, default=0.5, help="RRT* time budget per episode (s)")
    parser.add_argument("--backend", choices=("pybullet", "momentum"), default="pybullet", help="physics of the evaluation env")
    parser.add_argument("--goal-choice", type=goal_choice_arg, default=None, metavar="nearest | attitude | attitude:T",
                        help="env goal_choice (default: the one a model recorded from its training env, else nearest)")
    parser.add_argument("--stochastic", action="store_true", help="sample model actions instead of the mean")
    on_off = parser.add_mutually_exclusive_group()
    on_off.add_argument("--shield", action="store_true",
                        help="pass the model's joint-velocity commands through the clearance shield (sb3_dacmp/shield.py)")
    on_off.add_argument("--no-shield", action="store_true", help="evaluate a model trained with the shield without it")
    parser.add_argument("--shield-stop-distance", type=float, default=0.01, help="the shield's stop distance (m)")
    parser.add_argument("--shield-watch-distance", type=float, default=0.3, help="the shield's watch distance (m)")
    parser.add_argument("--shield-guard-steps", type=int, default=1,
                        help="the shield's delay guard: keep each command clear for this many steps and from where the "
                             "preceding one, executed again, leaves the arm (1: none; 2 for an actuator that may run a "
                             "command a step late, e.g. --action-delay)")
    parser.add_argument("--prior-setting", nargs="+", default=None, metavar="KEY=VALUE",
                        help="a residual model's prior evaluated with these keywords changed (e.g. predict_stale=true): an "
                             "ablation of the prior under the learned corrections; refused for other models")
    add_fallback_flags(parser, "hand the episodes whose goal's straight joint path would turn the bus by RAD or more (the "
                           "rule's own forecast at reset) to the trajectory optimiser (sb3_dacmp/experts/fallback.py; "
                           "a deployment option of a model, needs the trajopt extra)")
    parser.add_argument("--json", type=Path, default=None, help="also write the results (with per-episode rows) as JSON")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    _scenario_flags(parser)
    args = parser.parse_args(argv)
    env_kwargs: Dict[str, Any] = {"episode_steps": args.episode_steps, "backend": args.backend}
    if args.goal_choice is not None:  # else the model's own (model_env_kwargs), or the env's default
        env_kwargs["goal_choice"] = args.goal_choice
    env_kwargs.update({f.name: getattr(args, f.name) for f in fields(Scenario) if getattr(args, f.name, None) is not None})
    try:
        SpaceManipulatorEnv(**env_kwargs).close()  # validate flags before starting workers
        shield = False if args.no_shield else None
        if args.shield:
            from sb3_dacmp.shield import ClearanceShield

            shield = ClearanceShield(args.shield_stop_distance, args.shield_watch_distance, guard_steps=args.shield_guard_steps)
        elif (args.shield_stop_distance, args.shield_watch_distance, args.shield_guard_steps) != (0.01, 0.3, 1):
            raise ValueError("--shield-stop-distance / --shield-watch-distance / --shield-guard-steps need --shield")
        if args.expert and args.prior_setting is not None:
            raise ValueError("--prior-setting changes a residual model's prior; --expert evaluates an expert alone")
        if args.expert and (args.shield or args.no_shield):
            raise ValueError("--shield filters a model's commands; the experts avoid collisions themselves (--expert refuses it)")

        fallback = fallback_from_args(args)
        if args.expert and fallback is not None:
            raise ValueError("--fallback-gate hands a model's hard episodes to the optimiser; --expert evaluates an expert alone")
        if args.expert:
            if args.expert not in PLANNING_KINDS and args.planning_time != 0.5:
                raise ValueError(f"--planning-time is RRT*'s time budget; --expert {args.expert} does not plan")
            kwargs = planner_kwargs(args.expert, args.seed, args.planning_time)
            if args.goal_choice not in (None, "nearest"):
                if args.expert in PLANNING_KINDS:
                    kwargs["goal_choice"] = args.goal_choice  # a descent expert reads the env's goal (env_kwargs)
                elif args.expert not in GOAL_READING_KINDS:
                    raise ValueError(f"--goal-choice {args.goal_choice} picks the goal an RRT* expert plans to or a descent "
                                     f"expert walks to; --expert {args.expert} does neither")
            result = evaluate_expert(args.episodes, args.seed, args.n_envs, env_kwargs, kwargs,
                                     progress=not args.no_progress, kind=args.expert, episode_scheme=args.episode_scheme)
            title = EXPERT_KINDS[args.expert]
        else:
            if args.folder is not None:
                args.model = find_zoo_model(args.folder, args.algo, args.env, args.exp_id)
            model = load_model(args.model)
            if args.prior_setting is not None:
                set_prior_kwargs(model, parse_settings(args.prior_setting, "--prior-setting"))
            if args.goal_choice not in (None, "nearest") and "goal_joints" not in (model_env_kwargs(model).get("observation") or ()):
                raise ValueError(f"--goal-choice {args.goal_choice} changes the goal configuration a model observes with "
                                 f"goal_joint_obs; {args.model} does not observe one")
            result = evaluate_model(model, args.episodes, args.seed, args.n_envs, env_kwargs,
                                    deterministic=not args.stochastic, progress=not args.no_progress, shield=shield,
                                    episode_scheme=args.episode_scheme, fallback=fallback)
            title = f"{args.model}" + (" + clearance shield" if result["config"]["shield"] else "")
            if fallback is not None:
                title += f" + optimiser fallback (gate {args.fallback_gate} rad)"
            if args.prior_setting is not None:
                result["config"]["prior_setting"] = parse_settings(args.prior_setting, "--prior-setting")
                title += f" (prior: {result['config']['prior_setting']})"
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
