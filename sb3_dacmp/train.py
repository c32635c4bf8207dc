"""Train DualPPO on ``SpaceManipulator-v0`` as the project's results were trained:
``python -m sb3_dacmp.train --name NAME [--iterations 150] [options] [--resume]``.

The paper's hyperparameters (C = 80 000 transitions from 64 momentum-backend envs, minibatch
8 000, 9 epochs, gamma 0.96, lambda 0.95, clip 0.1, the paper's networks and learning rates, TESG
with k_g = 15 and the RRT*+PID prior) for ``--iterations`` updates, with the options beyond the
paper as flags (``--help``). A run lives in ``runs/NAME/`` (``--runs-dir``): a checkpoint after
every update (``--resume`` continues exactly — ``DualPPO.load(..., resume=True)`` — with the options
the run was started with, kept in ``run_config.json``) and its TensorBoard logs (``tb/``). The
learning curve (the rollout episodes' ASR, ABAE, APE, AOE per update, and every ``--eval-every``
updates a deterministic evaluation over ``--curve-episodes`` momentum episodes, seed 777) goes to
``RESULTS/NAME_curve.csv``, and the final deterministic evaluation over ``--eval-episodes``
PyBullet episodes (seed 0, 2 envs, with the per-episode records) to ``RESULTS/NAME_eval.json``;
``RESULTS`` is ``--results-dir`` (default: the run's folder). ``--from-model M`` fine-tunes a saved
model instead (``--k-collision 0.5``: with the opt-in collision penalty; ``--shield``: with the
clearance shield on the arm's executed actions, which every evaluation of the model then applies).

Through rl-zoo3 instead (hyperparameters from a YAML file, the zoo's flags):
``python -m sb3_dacmp.zoo --algo dualppo --env SpaceManipulator-v0 -conf zoo_configs/dualppo.yml``.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
from pathlib import Path
from typing import Any, Dict

from stable_baselines3.common.callbacks import BaseCallback

from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv

from .checks import goal_choice_arg
from .callbacks import CURVE_EPISODES, curve_evaluation
from .dual_ppo import DualPPO
from .dual_ppo.costs import check_cost_constraints
from .dual_ppo.imitation import check_bc_coef
from .dual_ppo.shielding import make_shield
from .evaluation import GOAL_READING_KINDS, evaluate_model


class CurveCallback(BaseCallback):
    """Per update: the rollout episodes' metrics (at the end of each rollout), then — once the
    update is done, i.e. at the start of the next rollout and at the end — a checkpoint, the
    periodic deterministic evaluation and the CSV."""

    def __init__(self, rows, args, ckpt: Path, curve_path: Path, t0: float):
        super().__init__()
        self.rows, self.args, self.ckpt, self.curve_path, self.t0 = rows, args, ckpt, curve_path, t0
        self.pending = None

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        stats = self.model.rollout_stats
        if stats["episodes"]:
            self.pending = {"update": self.model.n_updates_done, "timesteps": self.model.num_timesteps,
                            **{key: stats[key] for key in ("ASR", "ABAE", "APE", "AOE", "expert_fraction", "her_episodes")},
                            **{key: stats[key] for key in ("SSR", "collision_rate", "shield_fraction") if key in stats},
                            # exploration: each agent's mean action sigma during this rollout
                            **{f"std_{a}": float(self.model.policy.policies[a].log_std.detach().exp().mean()) for a in self.model.agents},
                            # constrained runs: each cost's mean per step and the price it paid in this rollout
                            **{f"cost_{c}": v for c, v in stats.get("costs", {}).items()},
                            **{f"lambda_{c}": v for c, v in (stats.get("lambdas") or {}).items()}}

    def _on_rollout_start(self) -> None:
        self._finish_update()

    def _on_training_end(self) -> None:
        self._finish_update()

    def _finish_update(self) -> None:
        row, self.pending = self.pending, None
        if row is None:
            return
        args, model = self.args, self.model
        timings = getattr(model, "timings", {})  # the update just trained: its imitation term, where it had one
        row.update({f"bc_loss_{a}": timings[f"bc_loss_{a}"] for a in model.agents if f"bc_loss_{a}" in timings})
        if args.eval_every and model.n_updates_done % args.eval_every == 0:
            ev = curve_evaluation(model, args.curve_episodes, env_kwargs={"backend": "momentum", "goal_choice": args.goal_choice})
            for key in ("ASR", "ABAE", "APE", "AOE", "joint_stop_end_rate"):
                if key in ev:  # the stop rate since the joint-stop diagnostic exists
                    row[f"eval_{key}"] = ev[key]
                    model.logger.record(f"eval/{key}", ev[key])
        self.rows.append(row)
        model.save(self.ckpt)  # after the evaluation: a resumed run does not repeat it
        with self.curve_path.open("w", newline="") as f:
            fields = list(dict.fromkeys(k for r in self.rows for k in r))
            w = csv.DictWriter(f, fieldnames=fields, restval="")
            w.writeheader()
            w.writerows(self.rows)
        ev = f" | eval ASR {row['eval_ASR']:.3f} APE {row['eval_APE']:.4f} AOE {row['eval_AOE']:.4f}" if "eval_ASR" in row else ""
        print(f"update {model.n_updates_done}: ASR {row['ASR']:.3f} ABAE {row['ABAE']:.4f} APE {row['APE']:.4f} "
              f"AOE {row['AOE']:.4f}{ev} ({time.time() - self.t0:.0f} s)", flush=True)


def reset_sigma(model: DualPPO, sigma: float) -> None:
    """Set every agent's action σ of ``model`` to ``sigma`` (it stays a learned parameter).

    Adam's moment estimates of log σ belong to the old value, so they are dropped for that
    parameter alone; every other parameter keeps its optimiser state.
    """
    model.set_sigma(sigma)
    for policy in model.policy.policies.values():
        policy.optimizer.state.pop(policy.log_std, None)


def _log_std_init(text: str):
    """``--log-std-init``: one number for every agent, or ``agent=number`` pairs."""
    if "=" not in text:
        value = float(text)
        if not math.isfinite(value):
            raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
        return value
    out = {}
    for part in text.split(","):
        agent, _, value = part.partition("=")
        if not agent or agent in out:
            raise argparse.ArgumentTypeError(f"give each agent at most once, as AGENT=X; got {text!r}")
        try:
            out[agent] = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{agent}'s value must be a number, got {value!r}") from None
        if not math.isfinite(out[agent]):
            raise argparse.ArgumentTypeError(f"{agent}'s value must be finite, got {value!r}")
    return out


def parse_sigma_schedule(items) -> dict:
    """``--sigma-schedule``'s values (a list, or one string as older run configs hold it) as
    DualPPO's ``sigma_schedule``: ``["1,0.05,150"]`` for every agent, ``["base=1,0.05,150", ...]``
    per agent."""
    items = [items] if isinstance(items, str) else list(items)
    form = "START,END,UPDATES (two numbers and an integer) or AGENT=START,END,UPDATES per agent"

    def one(text: str) -> dict:
        try:
            start, end, updates = text.split(",")
            return {"start": float(start), "end": float(end), "updates": int(updates)}
        except ValueError:
            raise ValueError(f"--sigma-schedule must be {form}, got {text!r}") from None

    if len(items) == 1 and "=" not in items[0]:
        return one(items[0])
    out = {}
    for item in items:
        agent, sep, rest = item.partition("=")
        if not sep or not agent:
            raise ValueError(f"--sigma-schedule with several values takes AGENT=START,END,UPDATES each, got {item!r}")
        if agent in out:
            raise ValueError(f"--sigma-schedule names {agent!r} twice")
        out[agent] = one(rest)
    return out


def parse_cost_constraints(items) -> dict:
    """``--cost-constraint``'s values as DualPPO's ``cost_constraints``: each
    ``COST=LIMIT[,LR[,AGENTS]]``, AGENTS ``all`` (default) or agents joined by ``+``."""
    form = "COST=LIMIT[,LR[,AGENTS]] (AGENTS: all, or agents joined by +), e.g. attitude=0.05,0.05,manipulator"
    out = {}
    for item in [items] if isinstance(items, str) else list(items):
        name, sep, rest = item.partition("=")
        parts = rest.split(",") if sep else []
        if not name or not 1 <= len(parts) <= 3 or name in out:
            raise ValueError(f"--cost-constraint takes {form}, each cost once; got {item!r}")
        try:
            spec = {"limit": float(parts[0])}
            if len(parts) > 1:
                spec["lr"] = float(parts[1])
        except ValueError:
            raise ValueError(f"--cost-constraint: LIMIT and LR must be numbers, got {item!r} ({form})") from None
        if len(parts) > 2:
            spec["agents"] = "all" if parts[2] == "all" else parts[2].split("+")
        out[name] = spec
    return out


def parse_bc_coef(text: str, flag: str = "--bc-coef"):
    """``--bc-coef``'s (or ``--demo-coef``'s) value as DualPPO's ``bc_coef``: a number (every
    guided agent) or ``AGENT=NUMBER`` items joined by commas."""
    form = "a number >= 0, or AGENT=NUMBER[,AGENT=NUMBER], e.g. 0.5 or manipulator=0.5"
    try:
        if "=" not in text:
            return float(text)
        out = {}
        for item in text.split(","):
            agent, _, value = item.partition("=")
            if not agent or agent in out:
                raise ValueError
            out[agent] = float(value)
        return out
    except ValueError:
        raise ValueError(f"{flag} takes {form}, each agent once; got {text!r}") from None


REWARD_FLAGS = ("k_collision", "k_joint_stop", "k_arm_attitude", "k_team")  # reward_config keys with their own flag


#: ``--randomize paper``: the ranges of the paper's robustness study as this package sweeps them
#: (``experiments/robustness.yml``: each sweep's first to last value; the wheels stay nominal),
#: a third of the episodes nominal
RANDOMIZE_PAPER = {"nominal": 1 / 3, "target_spin": (0.0, 0.2), "disturbance_torque": (0.0, 10.0), "obs_delay": (0.0, 0.5),
                   "action_delay": (0.0, 0.5), "base_efficiency_loss": (0.0, 0.5), "arm_efficiency_loss": (0.0, 0.5),
                   "base_mass_variation": (-0.5, 0.5), "target_pos_obs_error": (0.0, 0.24), "target_ori_obs_error": (0.0, 0.5)}


def parse_randomize(items) -> dict:
    """``--randomize``'s values: ``paper`` (:data:`RANDOMIZE_PAPER`) or items ``KEY=LOW,HIGH`` (a
    scenario keyword's range) and ``nominal=P``; the env checks the keywords and ranges."""
    items = list(items)
    if items == ["paper"]:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in RANDOMIZE_PAPER.items()}
    out = {}
    for item in items:
        key, sep, val = item.partition("=")
        if not sep:
            raise ValueError(f"--randomize takes 'paper' or KEY=LOW,HIGH items (and nominal=P), got {item!r}")
        try:
            nums = [float(v) for v in val.split(",")]
        except ValueError:
            raise ValueError(f"--randomize {item!r}: the value must be numbers, LOW,HIGH (or P for nominal)") from None
        if key == "nominal":
            if len(nums) != 1:
                raise ValueError(f"--randomize nominal=P takes one probability, got {val!r}")
            out[key] = nums[0]
        else:
            if len(nums) != 2:
                raise ValueError(f"--randomize {key}=LOW,HIGH takes two numbers, got {val!r}")
            out[key] = nums
    return out


def parse_reward(items) -> dict:
    """``--reward``'s values as part of the env's ``reward_config``: each ``KEY=VALUE``, KEY a
    ``RewardConfig`` field without a flag of its own (the env checks the values)."""
    from envs.space_manipulator.task import RewardConfig

    fields_ = RewardConfig.__dataclass_fields__
    out = {}
    for item in [items] if isinstance(items, str) else list(items):
        key, sep, value = item.partition("=")
        if not sep or not value or key in out:
            raise ValueError(f"--reward takes KEY=VALUE items, each key once (e.g. k_ori=0.25); got {item!r}")
        if key in REWARD_FLAGS:
            raise ValueError(f"--reward {key}: give it as --{key.replace('_', '-')}")
        if key.startswith("eps_"):  # the evaluations judge every run by the paper's thresholds
            raise ValueError(f"--reward {key}: the success thresholds define what the evaluation measures and stay the paper's")
        if key not in fields_:
            raise ValueError(f"--reward: {key!r} is not a reward_config key; accepted: "
                             f"{sorted(k for k in fields_ if k not in REWARD_FLAGS and not k.startswith('eps_'))}")
        if fields_[key].type in (bool, "bool"):
            if value not in ("true", "false"):
                raise ValueError(f"--reward {key} takes true or false, got {value!r}")
            out[key] = value == "true"
        else:
            try:
                out[key] = float(value)
            except ValueError:
                raise ValueError(f"--reward {key} takes a number, got {value!r}") from None
    return out


def _sigma_policy_kwargs(log_std_init) -> dict:
    """DualAgentPolicy keywords for ``--log-std-init`` (None: SB3's 0 for every agent)."""
    if isinstance(log_std_init, dict):
        return {"agent_kwargs": {a: {"log_std_init": v} for a, v in log_std_init.items()}}
    return {"log_std_init": log_std_init or 0.0}


def _observation(args):
    """The env's one observation config from the command's observation flags."""
    from envs.space_manipulator.layout import ObservationConfig

    return ObservationConfig.from_flags(goal_joint_obs=args.goal_joints, bus_obs=args.bus_obs, coupling_obs=args.coupling_obs,
                                        forecast_obs=args.forecast_obs, base_forecast_obs=args.base_forecast_obs,
                                        forecast_grad_obs=args.forecast_grad_obs)


def _env_kwargs(args, reward_extra, pool_episodes):
    """The training env's keywords (its reward and observation options, the target pool)."""
    return dict(reward_config={"k_collision": args.k_collision, "k_joint_stop": args.k_joint_stop,
                               "k_arm_attitude": args.k_arm_attitude, "k_team": args.k_team, **reward_extra},
                observation=_observation(args).to_list(), goal_choice=args.goal_choice,
                target_pool=args.target_pool, target_pool_episodes=pool_episodes,
                **({} if args.randomize is None else {"randomize": parse_randomize(args.randomize)}))


def _collect_demos(args, expert_spec, venv, reward_extra, path: Path):
    """``--demo-episodes``: the demonstrating expert alone on a twin of the training env (the same
    reward and observation options; its targets from ``--demo-pool`` where there is one), its
    successful episodes kept and written to ``path``."""
    from .dual_ppo.demonstrations import collect_demonstrations, save_demonstrations
    from .experts.base import make_expert

    pool = args.demo_pool
    kwargs = _env_kwargs(args, reward_extra, None if pool is None else args.demo_episodes) | {"target_pool": pool}
    twin = SpaceManipulatorVecEnv(venv.num_envs, **kwargs)
    twin.seed(args.seed + 10_000)  # other draws than the training env's
    t0 = time.time()
    demos = collect_demonstrations(make_expert(expert_spec, venv.num_envs), twin, args.demo_episodes,
                                   keep=lambda info: bool(info["episode_metrics"]["success"]))
    save_demonstrations(path, demos)
    n = {a: len(x) for a, x in demos["actions"].items()}
    print(f"demonstrations: {args.demo_episodes} episodes of --demo-expert {args.demo_expert}"
          f"{'' if pool is None else ' on ' + str(pool)}, kept steps {n} ({time.time() - t0:.0f} s) -> {path}", flush=True)
    return demos


def _priors(pool) -> Dict[str, Dict[str, Any]]:
    """The experts ``--expert`` and ``--demo-expert`` name, as ``make_expert`` specs (the
    trajectory optimiser reads its plans from ``pool`` where there is one)."""
    from .experts.descent import CLEAR

    return {"rrt": {"class": "sb3_dacmp.experts.paper_prior", "kwargs": {"checker": "geometry"}},
            "gjm": {"class": "sb3_dacmp.experts.gjm_prior"},
            "descent": {"class": "sb3_dacmp.experts.descent_prior"},
            "descent-clear": {"class": "sb3_dacmp.experts.descent_prior", "kwargs": dict(CLEAR)},
            "rrt-closed": {"class": "sb3_dacmp.experts.paper_prior", "kwargs": {"checker": "geometry", "replan_frame": "bus"}},
            "trajopt": {"class": "sb3_dacmp.experts.trajopt_prior",  # tracks its joint path, as the RRT* prior does
                        "kwargs": {"track_joints": True} | ({} if pool is None else {"plan_pool": pool})}}


RESIDUAL_KINDS = ("gjm", "descent", "descent-clear")  # the closed-loop priors --residual takes (no planning per episode)
# options that configure a new model (refused with --from-model, whose model keeps its own)
FROM_SCRATCH_ONLY = ("residual", "guidance", "k_g", "her_updates", "n_steps", "batch_size", "seed", "log_std_init", "her_minibatches",
                     "grad_clip", "expert", "sigma_schedule", "reward_scaling", "squash_mean", "train_precision", "central_critic",
                     "cost_constraint", "bc_coef", "demo_episodes", "demo_expert", "demo_pool", "demo_coef", "demo_decay")
# options that shape the training env (its reward and observation); a checkpoint does not hold them
ENV_OPTIONS = ("k_collision", "k_joint_stop", "k_arm_attitude", "k_team", "reward", "goal_joints", "bus_obs", "coupling_obs", "forecast_obs", "base_forecast_obs",
               "forecast_grad_obs", "goal_choice", "target_pool", "target_pool_episodes", "randomize")
RUN_CONFIG = "run_config.json"  # in runs/<name>/: the options the run was started with


def _adopt_run_config(parser: argparse.ArgumentParser, args, run_dir: Path) -> None:
    """``--resume`` of a run with a checkpoint: take the options of ``runs/<name>/run_config.json``.

    An option left at its default takes the run's own value (so ``--resume`` alone continues the
    run as it was started); one given with another value than the run's is refused, since the
    loaded model (or its env) would not follow it. A run started before this file existed keeps
    the command's options as given.
    """
    path = run_dir / RUN_CONFIG
    if not (args.resume and (run_dir / "model.zip").exists() and path.exists()):
        return
    saved = json.loads(path.read_text())
    for dest in FROM_SCRATCH_ONLY + ENV_OPTIONS:
        if dest not in saved:
            continue
        given, default = getattr(args, dest), parser.get_default(dest)
        if given != default and given != saved[dest]:
            parser.error(f"--{dest.replace('_', '-')} {given!r} contradicts the run being resumed ({path}: {saved[dest]!r}); "
                         "drop it, or start a run of another --name")
        setattr(args, dest, saved[dest])


def main(argv=None, results_dir: Path = None) -> int:
    """The command; ``results_dir`` is ``--results-dir``'s default (None: the run's folder)."""
    parser = argparse.ArgumentParser(prog="python -m sb3_dacmp.train", description=__doc__.split("\n\n")[0].replace("\n", " "))
    parser.add_argument("--name", required=True, help="the run's name: runs/NAME/, NAME_curve.csv, NAME_eval.json")
    parser.add_argument("--runs-dir", type=Path, default=Path("runs"), help="where the run's folder is (default runs/)")
    parser.add_argument("--results-dir", type=Path, default=results_dir,
                        help="where NAME_curve.csv and NAME_eval.json go (default: the run's folder)")
    parser.add_argument("--iterations", type=int, default=40, help="updates (each C = 80 000 transitions)")
    parser.add_argument("--guidance", choices=("tesg", "linear", "none"), default="tesg")
    parser.add_argument("--k-g", type=int, default=15, help="DualPPO k_g: the guidance updates (paper 15)")
    parser.add_argument("--her-updates", type=int, default=70, help="updates with hindsight relabelling (paper 70)")
    parser.add_argument("--k-collision", type=float, default=0.0, help="collision penalty of the manipulator reward (0: the paper's reward)")
    parser.add_argument("--k-joint-stop", type=float, default=0.0,
                        help="penalty of the manipulator reward on the commanded speed a joint stop cuts off (0: the paper's reward)")
    parser.add_argument("--k-arm-attitude", type=float, default=0.0,
                        help="reward_config k_arm_attitude (not in the paper): the arm's reward also penalises the bus attitude error")
    parser.add_argument("--k-team", type=float, default=0.0,
                        help="team reward of both agents on each step that meets all three thresholds (0: the paper's reward)")
    parser.add_argument("--from-model", type=Path, default=None, help="start from this saved model (fine-tuning) instead of from scratch")
    parser.add_argument("--n-envs", type=int, default=64)
    parser.add_argument("--n-steps", type=int, default=None, help="steps per env per update (default 80 000 / n-envs)")
    parser.add_argument("--batch-size", type=int, default=8000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-episodes", type=int, default=1000)
    parser.add_argument("--eval-every", type=int, default=5, help="deterministic evaluation every N updates (0: never)")
    parser.add_argument("--curve-episodes", type=int, default=CURVE_EPISODES, help="episodes of each periodic evaluation (momentum backend)")
    parser.add_argument("--log-std-init", type=_log_std_init, default=None, metavar="X | AGENT=X,...",
                        help="initial log sigma of both agents' actions, or per agent (manipulator=-1,base=0; an agent "
                             "not named keeps SB3's 0); default: SB3's 0")
    parser.add_argument("--her-minibatches", choices=("extra", "fixed"), default="fixed", help="DualPPO her_minibatches (default fixed: K = 90)")
    parser.add_argument("--grad-clip", choices=("joint", "separate"), default="joint", help="DualPPO grad_clip")
    parser.add_argument("--expert", choices=("rrt", "gjm", "rrt-closed", "trajopt", "descent", "descent-clear"), default="rrt",
                        help="the prior TESG executes: RRT*+PID (the paper's), the generalized-Jacobian servo + PID, "
                             "RRT*+PID re-planning as the bus turns under the arm (replan_frame='bus'; beyond the paper), or "
                             "the trajectory optimiser's plans (TrajOptExpert, its joint path tracked from the measured angles "
                             "as the RRT* prior tracks its path; with --target-pool the plans are the pool's, else each guided "
                             "episode is solved at reset, ~8 s each), or the forecast-descent arm + PID (beyond the paper: "
                             "bends its path down the attitude forecast's slope, sb3_dacmp.experts.descent; descent-clear: wider bends "
                             "kept 15 mm from contacts)")
    parser.add_argument("--target-pool", default=None, metavar="POOL.npz",
                        help="env target_pool (beyond the paper): the guided episodes draw their targets from this pool "
                             "(a plan pool of python -m sb3_dacmp.experts.plan_pool); --expert trajopt reads its plans from it")
    parser.add_argument("--target-pool-episodes", type=int, default=None, metavar="N",
                        help="env target_pool_episodes: each env's first N episodes draw from --target-pool (default: the "
                             "guided updates' episodes, (k_g + 1) x n_steps / 50)")
    parser.add_argument("--shield", action="store_true",
                        help="train (and evaluate) with the clearance shield on the arm's executed actions (DualPPO shield=True); "
                             "with --from-model the fine-tuning turns it on for the loaded model")
    parser.add_argument("--reset-sigma", type=float, default=None,
                        help="with --from-model: set every agent's action σ to this value (> 0) before fine-tuning "
                             "(it stays learned from there); default: keep the model's own σ")
    parser.add_argument("--sigma-schedule", default=None, nargs="+", metavar="[AGENT=]START,END,UPDATES",
                        help="DualPPO sigma_schedule: σ not learned but set log-linearly from START to END over UPDATES "
                             "updates (then constant); START,END,UPDATES for every agent, or AGENT=START,END,UPDATES for "
                             "each agent to schedule (the others' σ stays learned); default: learned σ")
    parser.add_argument("--reward-scaling", action="store_true",
                        help="DualPPO reward_scaling=True: each agent's rewards divided by its running return std")
    parser.add_argument("--squash-mean", action="store_true",
                        help="DualAgentPolicy squash_mean=True: each agent's action mean through tanh into its bounds "
                             "(the predecessor's actor); default: SB3's unbounded mean")
    parser.add_argument("--goal-joints", action="store_true",
                        help="env goal_joint_obs=True (beyond the paper): the arm also observes q_goal - q, the offset to the "
                             "target's IK solution picked at reset (47-D); --resume takes it from the run, --from-model needs it given")
    parser.add_argument("--train-precision", choices=("fp32", "bf16", "auto"), default="auto",
                        help="DualPPO train_precision: the numerics of the gradient steps (bf16: mixed precision); "
                             "with --from-model it replaces the loaded model's")
    parser.add_argument("--goal-choice", type=goal_choice_arg, default="nearest", metavar="nearest | attitude | attitude:T",
                        help="env goal_choice (beyond the paper): the goal configuration (the prior's goal, the --goal-joints "
                             "offset) is the target's nearest collision-free IK solution, or the one whose straight joint path "
                             "turns the bus least, or (attitude:T) the nearest unless its straight path turns the bus by T rad or "
                             "more; the prior tries the solutions in the same order")
    parser.add_argument("--bus-obs", action="store_true",
                        help="env bus_obs=True (beyond the paper): the arm also observes the bus attitude error, its "
                             "angular velocity and e_att (7 more entries)")
    parser.add_argument("--coupling-obs", action="store_true",
                        help="env coupling_obs=True (beyond the paper): the arm also observes what each joint's motion does "
                             "to the bus, the momentum model's coupling term -I^-1 H (18 more entries)")
    parser.add_argument("--forecast-obs", action="store_true",
                        help="env forecast_obs=True (beyond the paper; needs --bus-obs): the arm also observes the attitude "
                             "forecast, the bus attitude error a straight joint path to its goal would leave (3 more entries)")
    parser.add_argument("--forecast-grad-obs", action="store_true",
                        help="env forecast_grad_obs=True (beyond the paper; needs --goal-joints and --forecast-obs): the arm "
                             "also observes the forecast's slope along each joint, which way a bend of its path lowers the "
                             "attitude the bus is left with (6 more entries)")
    parser.add_argument("--base-forecast-obs", action="store_true",
                        help="env base_forecast_obs=True (beyond the paper): the base agent observes the same forecast (3 more "
                             "entries), so its torque can act against the attitude error the arm's motion is about to make")
    parser.add_argument("--central-critic", default=None, metavar="all | AGENT,...",
                        help="DualAgentPolicy central_critic (beyond the paper; MAPPO's centralised value function): these "
                             "agents' critics see every agent's observation, their actors their own; default: none")
    parser.add_argument("--cost-constraint", default=None, nargs="+", metavar="COST=LIMIT[,LR[,AGENTS]]",
                        help="DualPPO cost_constraints (beyond the paper; PPO-Lagrangian): the env's per-step cost COST "
                             "(attitude: bus attitude above its threshold; contact) kept at a mean of LIMIT per step by a "
                             "learned price (dual step size LR, default 0.05) on the rewards of AGENTS (all, or a+b)")
    parser.add_argument("--reward", default=None, nargs="+", metavar="KEY=VALUE",
                        help="more of the env's reward_config (RewardConfig fields other than the success thresholds, e.g. "
                             "k_ori=0.25 k_aln=0.3); default: the paper's values")
    parser.add_argument("--randomize", default=None, nargs="+", metavar="paper | KEY=LOW,HIGH",
                        help="domain randomisation of the training env: per episode, nominal with probability nominal=P, else one "
                             "of the named scenario keywords drawn uniformly in its range ('paper': the robustness suite's ranges, "
                             "a third nominal); the periodic and final evaluations stay nominal")
    parser.add_argument("--eval-seed", type=int, default=0,
                        help="evaluation seed of the final PyBullet evaluation (default 0; report on a seed no choice was made on)")
    parser.add_argument("--bc-coef", default=None, metavar="X | AGENT=X,...",
                        help="DualPPO bc_coef (beyond the paper; TESG only): weight of the squared distance of the actor's "
                             "mean to the expert's action on the steps the expert executed, for every guided agent or those named")
    parser.add_argument("--demo-episodes", type=int, default=None, metavar="N",
                        help="before training, run the --demo-expert alone for N episodes on a twin of the run's env (with "
                             "--demo-pool, on its targets) and keep the successful ones as demonstrations (runs/NAME/demonstrations.npz) for "
                             "--demo-coef")
    parser.add_argument("--demo-expert", choices=("rrt", "gjm", "rrt-closed", "trajopt", "descent", "descent-clear"), default=None,
                        help="the expert --demo-episodes runs (default: --expert), e.g. the trajectory optimiser's plans as "
                             "demonstrations while RRT*+PID is TESG's prior")
    parser.add_argument("--residual", choices=RESIDUAL_KINDS, default=None,
                        help="DualPPO residual (beyond the paper): on every step the agents' actions are added to this "
                             "prior's (the forecast-descent or GJM arm with the attitude PID) and they learn the correction; "
                             "needs --guidance none --her-updates 0 (the prior acts on every step; a relabelled goal would change its action)")
    parser.add_argument("--demo-pool", default=None, metavar="POOL.npz",
                        help="the targets (and, for --demo-expert trajopt, the plans) of the --demo-episodes, from a plan pool "
                             "(default: --target-pool; without either, the env's own targets)")
    parser.add_argument("--demo-coef", default=None, metavar="X | AGENT=X,...",
                        help="DualPPO demo_coef (beyond the paper; DAPG): weight of the squared distance of the actor's mean to "
                             "the demonstrations' actions on every update, for every agent the expert acts for or those named")
    parser.add_argument("--demo-decay", type=float, default=1.0, help="DualPPO demo_decay: the weight's factor per update (default 1)")
    parser.add_argument("--resume", action="store_true")
    args = parser.parse_args(argv)
    if args.from_model is not None:  # these build a new model; a fine-tuning run keeps the loaded model's
        for dest in FROM_SCRATCH_ONLY:
            if dest == "train_precision":  # the machine's numerics, not the model's: the fine-tuning run's own
                continue
            if getattr(args, dest) != parser.get_default(dest):
                parser.error(f"--{dest.replace('_', '-')} applies to a run from scratch; a fine-tuning run (--from-model) "
                             "keeps its model's setting")
    if args.k_g != 15 and args.guidance == "none":
        parser.error("--k-g applies to a guided run; --guidance none executes no prior")
    if args.k_g < 1:
        parser.error(f"--k-g must be >= 1 update, got {args.k_g}")
    sigma_schedule = None
    if args.sigma_schedule is not None:
        try:
            sigma_schedule = parse_sigma_schedule(args.sigma_schedule)
        except ValueError as e:
            parser.error(str(e))
        if args.log_std_init is not None:
            parser.error("--sigma-schedule sets σ from the first update on; drop --log-std-init")
    cost_constraints = None
    if args.cost_constraint is not None:
        try:
            cost_constraints = parse_cost_constraints(args.cost_constraint)
        except ValueError as e:
            parser.error(str(e))
    bc_coef = 0.0
    if args.bc_coef is not None:
        try:
            bc_coef = parse_bc_coef(args.bc_coef)
            check_bc_coef(bc_coef)
        except ValueError as e:
            parser.error(str(e))
        if args.guidance != "tesg" and bc_coef:
            parser.error(f"--bc-coef imitates the expert's executed actions, which only --guidance tesg stores; got --guidance {args.guidance}")
    demo_coef = 0.0
    if args.demo_coef is not None:
        try:
            demo_coef = parse_bc_coef(args.demo_coef, "--demo-coef")
            check_bc_coef(demo_coef, "--demo-coef")
        except ValueError as e:
            parser.error(str(e))
    if (args.demo_episodes is None) != (args.demo_coef is None):
        parser.error("--demo-episodes and --demo-coef go together: the set to imitate and its weight")
    if args.demo_episodes is None and (args.demo_expert is not None or args.demo_pool is not None):
        parser.error("--demo-expert and --demo-pool choose how --demo-episodes are collected: give --demo-episodes and --demo-coef too")
    if args.demo_episodes is not None:  # resolved here so that run_config records what collected the set
        args.demo_expert = args.demo_expert or args.expert
        args.demo_pool = args.demo_pool if args.demo_pool is not None else args.target_pool
    if args.demo_episodes is not None and args.demo_episodes < 1:
        parser.error(f"--demo-episodes must be >= 1, got {args.demo_episodes}")
    if not 0 < args.demo_decay <= 1:
        parser.error(f"--demo-decay must lie in (0, 1], got {args.demo_decay}")
    if args.reset_sigma is not None:
        if args.from_model is None:
            parser.error("--reset-sigma applies to a fine-tuning run: give --from-model too")
        if not (args.reset_sigma > 0 and math.isfinite(args.reset_sigma)):
            parser.error(f"--reset-sigma must be a finite value > 0, got {args.reset_sigma}")
    if args.residual is not None and (args.guidance != "none" or args.her_updates != 0):
        parser.error(f"--residual {args.residual} needs --guidance none and --her-updates 0 (got --guidance {args.guidance}, "
                     f"--her-updates {args.her_updates}): the prior acts on every step, and a relabelled goal would change its action")
    if not args.name or "/" in args.name or args.name in (".", ".."):
        parser.error(f"--name must be a plain folder name, got {args.name!r}")
    run_dir = args.runs_dir / args.name
    results = args.results_dir if args.results_dir is not None else run_dir
    run_dir.mkdir(parents=True, exist_ok=True)
    results.mkdir(parents=True, exist_ok=True)
    _adopt_run_config(parser, args, run_dir)
    reward_extra = {}  # parsed after the run's own options are adopted: a resumed run's env gets its reward
    if args.reward is not None:
        try:
            reward_extra = parse_reward(args.reward)
        except ValueError as e:
            parser.error(str(e))
    n_steps = args.n_steps or 80_000 // args.n_envs
    pool_episodes = args.target_pool_episodes
    if pool_episodes is not None and args.target_pool is None:
        parser.error("--target-pool-episodes needs --target-pool")
    if args.target_pool is not None and pool_episodes is None:
        if args.guidance == "none":
            parser.error("--target-pool without guidance: give --target-pool-episodes (its default is the guided episodes)")
        pool_episodes = (args.k_g + 1) * n_steps // 50  # updates 0..k_g are guided (p(k) < 1)
    if args.expert == "trajopt" and args.target_pool is None:
        print("--expert trajopt without --target-pool: every guided episode is solved at reset (~8 s per plan)", flush=True)
    try:
        venv = SpaceManipulatorVecEnv(args.n_envs, **_env_kwargs(args, reward_extra, pool_episodes))
    except ValueError as e:
        parser.error(str(e))
    central = None
    if args.central_critic is not None:
        central = True if args.central_critic == "all" else [a for a in args.central_critic.split(",") if a]
        if central is not True and (not central or not set(central) <= set(venv.action_space.spaces)):
            parser.error(f"--central-critic takes 'all' or agents of this env {list(venv.action_space.spaces)}, got {args.central_critic!r}")
    if cost_constraints is not None:
        try:
            check_cost_constraints(cost_constraints, list(venv.action_space.spaces))
        except ValueError as e:
            parser.error(f"--cost-constraint: {e}")
    if isinstance(args.log_std_init, dict) and not set(args.log_std_init) <= set(venv.action_space.spaces):
        parser.error(f"--log-std-init names {sorted(args.log_std_init)}; this env's agents are {list(venv.action_space.spaces)}")
    ckpt = run_dir / "model.zip"
    curve_path = results / f"{args.name}_curve.csv"
    rows = []
    resuming = args.resume and ckpt.exists()
    demo_path = run_dir / "demonstrations.npz"
    demo_kwargs = {"demonstrations": str(demo_path)} if resuming and demo_path.exists() else {}
    if resuming:
        try:  # exact continuation: the env's episodes in flight and the random streams too
            model = DualPPO.load(ckpt, env=venv, device="cpu", resume=True, **demo_kwargs)
        except ValueError as e:  # a checkpoint written before resumable checkpoints existed
            if "demonstrations" in str(e):
                raise
            print(f"resuming with fresh episodes ({e})", flush=True)
            model = DualPPO.load(ckpt, env=venv, device="cpu", **demo_kwargs)
        if curve_path.exists():
            rows = list(csv.DictReader(curve_path.open()))
    elif args.from_model is not None:
        model = DualPPO.load(args.from_model, env=venv, device="cpu")
        # this run's --train-precision (default auto), not the loaded model's: a model trained in bf16
        # on a CPU with native bf16 would otherwise be fine-tuned in emulated bf16 (about 10x slower)
        model.train_precision = args.train_precision
        model._set_precision()
        if args.reset_sigma is not None:
            reset_sigma(model, args.reset_sigma)
        if args.shield:  # fine-tune (and evaluate) with the shield from here on; without the flag the model keeps its own
            model.shield = make_shield(True, venv)
        args.resume = True
        if curve_path.exists():
            rows = list(csv.DictReader(curve_path.open()))
    else:
        priors = _priors(args.target_pool)
        if args.guidance == "none" and args.expert != "rrt":
            parser.error("--expert needs guidance (tesg or linear); --guidance none executes no prior")
        expert = priors[args.expert] if args.guidance != "none" else None
        if expert is not None and args.goal_choice != "nearest" and "kwargs" in expert and "checker" in expert["kwargs"]:
            expert = {**expert, "kwargs": {**expert["kwargs"], "goal_choice": args.goal_choice}}  # the RRT* priors plan to the env's goal
        elif expert is not None and args.goal_choice != "nearest" and args.expert not in GOAL_READING_KINDS:
            parser.error(f"--goal-choice {args.goal_choice} applies to the RRT* priors (rrt, rrt-closed) and the descent experts "
                         f"(which walk to the env's goal configuration); --expert {args.expert} picks no goal")
        demonstrations = None
        if args.demo_episodes is not None:
            demo_expert = _priors(args.demo_pool)[args.demo_expert]
            if args.goal_choice != "nearest" and "checker" in demo_expert.get("kwargs", {}):
                demo_expert = {**demo_expert, "kwargs": {**demo_expert["kwargs"], "goal_choice": args.goal_choice}}
            demonstrations = _collect_demos(args, demo_expert, venv, reward_extra, demo_path)
        model = DualPPO("DualAgentPolicy", venv, n_steps=n_steps, batch_size=args.batch_size, n_epochs=9, guidance=args.guidance, k_g=args.k_g,
                        expert=expert, her_updates=args.her_updates, seed=args.seed, tensorboard_log=str(run_dir / "tb"),
                        her_minibatches=args.her_minibatches, grad_clip=args.grad_clip,
                        policy_kwargs=({} if sigma_schedule else _sigma_policy_kwargs(args.log_std_init))
                        | ({"squash_mean": True} if args.squash_mean else {}) | ({"central_critic": central} if central else {}),
                        shield=True if args.shield else None,
                        sigma_schedule=sigma_schedule, reward_scaling=args.reward_scaling,
                        train_precision=args.train_precision, cost_constraints=cost_constraints,
                        bc_coef=bc_coef, demonstrations=demonstrations, demo_coef=demo_coef, demo_decay=args.demo_decay,
                        residual=None if args.residual is None else priors[args.residual])
    print(f"gradient steps in {'bf16' if model._train_dtype is not None else 'fp32'} (train_precision={model.train_precision!r})",
          flush=True)
    if not resuming:  # a new run (from scratch or fine-tuning) records its options
        (run_dir / RUN_CONFIG).write_text(json.dumps({d: getattr(args, d) for d in FROM_SCRATCH_ONLY + ENV_OPTIONS}, indent=2))
    t0 = time.time()
    cb = CurveCallback(rows, args, ckpt, curve_path, t0)
    remaining = (args.iterations - model.n_updates_done) * model.n_steps * model.n_envs  # a loaded model's own n_steps
    if remaining > 0:  # one learn() call: SB3's logger and progress bookkeeping stay whole
        model.learn(remaining, callback=cb, reset_num_timesteps=not args.resume, tb_log_name="dualppo")
    if args.eval_episodes:
        t_eval = time.time()
        res = evaluate_model(model, args.eval_episodes, seed=args.eval_seed, n_envs=2,
                             env_kwargs={"backend": "pybullet", "goal_choice": args.goal_choice})
        fine_tuned = args.from_model is not None  # then the settings are the loaded model's, not this command's defaults
        expert = model.expert_config.get("class") if fine_tuned and isinstance(model.expert_config, dict) else args.expert
        res["config"].update(eval_wall_s=round(time.time() - t_eval, 1), name=args.name, guidance=model.guidance_mode,
                             updates=model.n_updates_done, timesteps=int(model.num_timesteps), expert=expert,
                             log_std_init=None if fine_tuned or sigma_schedule else (args.log_std_init or 0.0),
                             her_minibatches=model.her_minibatches, grad_clip=model.grad_clip,
                             sigma_schedule=getattr(model, "sigma_schedule", None),
                             reward_scaling=getattr(model, "reward_scaling", False),
                             train_precision=model.train_precision,
                             squash_mean=getattr(model.policy, "squash_mean", False),
                             central_critic=list(getattr(model.policy, "central_agents", ())),
                             cost_constraints=getattr(model, "cost_constraints", None),
                             lagrange_multipliers=getattr(model, "lagrange_multipliers", None),
                             bc_coef=getattr(model, "bc_coef", 0.0), demo_coef=getattr(model, "demo_coef", 0.0),
                             demo_decay=getattr(model, "demo_decay", 1.0), demo_episodes=args.demo_episodes,
                             demo_expert=args.demo_expert, demo_pool=args.demo_pool,
                             k_collision=args.k_collision, k_joint_stop=args.k_joint_stop, k_arm_attitude=args.k_arm_attitude, k_team=args.k_team, reward=reward_extra, k_g=model.k_g,
                             trained_with_shield=model.shield is not None, observation=_observation(args).to_list(),
                             goal_joint_obs=args.goal_joints, bus_obs=args.bus_obs, coupling_obs=args.coupling_obs, forecast_obs=args.forecast_obs,
                             base_forecast_obs=args.base_forecast_obs, forecast_grad_obs=args.forecast_grad_obs, goal_choice=args.goal_choice,
                             target_pool=args.target_pool, target_pool_episodes=pool_episodes,
                             randomize=None if args.randomize is None else parse_randomize(args.randomize),
                             from_model=None if args.from_model is None else str(args.from_model), reset_sigma=args.reset_sigma)
        (results / f"{args.name}_eval.json").write_text(json.dumps(res, indent=2))
        print(json.dumps({k: res[k] for k in ("ASR", "APE", "AOE", "ABAE", "collision_rate")}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
