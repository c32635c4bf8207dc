"""The paper's robustness points for one model, on one evaluation seed:
``python -m benchmarks.robust_points --model M [--seed S] [--episodes 200] [--n-envs 2] [--prior-setting K=V ...]
[--goal-choice G] [--shield [--shield-guard-steps N]] [--fallback-gate RAD [--fallback-replan-every K] [--fallback-target-tolerance TOL [--fallback-on-target-motion hand_back|replan|replan_turn]] [--fallback-watch-step K]] --json OUT.json``.

The nominal world and one point of each of the paper's perturbations (section 4.4, Figs. 9-13),
each on the same PyBullet episodes of evaluation seed ``--seed`` (the scenarios keep the nominal
targets), beside the value the paper states or shows at that point (read off its text and
figures, as ``experiments/robustness.yml`` holds them). Writes every point's metrics to ``--json``
and prints a markdown table. The whole sweeps are ``python -m sb3_dacmp.experiments sweeps``;
this is the issue-sized table of the points the paper names.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from sb3_dacmp.checks import goal_choice_arg
from sb3_dacmp.experts.fallback import add_fallback_flags, fallback_from_args

#: (label, scenario keywords, the paper's ASR at that point: a number, or its words)
POINTS = (
    ("nominal", {}, 0.908),
    ("arm efficiency loss 50 %", {"arm_efficiency_loss": 0.5}, 0.55),
    ("base mass -50 %", {"base_mass_variation": -0.5}, 0.79),
    ("target spin 0.2 rad/s", {"target_spin": 0.2}, 0.70),
    ("base efficiency loss 50 %", {"base_efficiency_loss": 0.5}, 0.85),
    ("wheels 3 N m s fully saturated (physical)", {"wheel_capacity": 3.0, "wheel_saturation": 1.0, "wheel_model": "physical"}, 0.75),
    ("target position observation error 0.21 m", {"target_pos_obs_error": 0.21}, "below 0.70"),
    ("observation delay p = 0.5", {"obs_delay": 0.5}, "about nominal"),
    ("disturbance 10 N m, one 0.1 s pulse", {"disturbance_torque": 10.0}, 0.66),
)


def select_points(only=None):
    """The points ``--only`` names: by a label's first word (``target``: both target points), a beginning
    of whole words (``"target spin"``) or the whole label; None: all."""
    return [p for p in POINTS if only is None or any(p[0] == o or p[0].split()[0] == o or p[0].startswith(o + " ") for o in only)]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", required=True, help="a saved model (.zip), or 'reference'")
    parser.add_argument("--seed", type=int, default=0, help="evaluation seed (report on one no choice was made on)")
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--n-envs", type=int, default=2)
    parser.add_argument("--only", nargs="+", default=None, help="only these points: labels' first words (nominal arm) or beginnings ('target spin')")
    parser.add_argument("--prior-setting", nargs="+", default=None, metavar="KEY=VALUE",
                        help="change a residual model's prior keywords, as for sb3_dacmp.evaluate (e.g. estimate_speed=true)")
    parser.add_argument("--goal-choice", type=goal_choice_arg, default=None, metavar="nearest | attitude | attitude:T[:R]",
                        help="the env's goal_choice at every point (default: the one the model recorded from its training env)")
    parser.add_argument("--shield", action="store_true", help="the model's arm commands through the clearance shield")
    parser.add_argument("--shield-guard-steps", type=int, default=1, help="the shield's delay guard (sb3_dacmp.shield.ClearanceShield)")
    add_fallback_flags(parser, "the optimiser fallback's gate at every point, as for sb3_dacmp.evaluate (sb3_dacmp/experts/fallback.py)")
    parser.add_argument("--json", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    from sb3_dacmp.evaluate import parse_settings, set_prior_kwargs
    from sb3_dacmp.evaluation import evaluate_model, load_model

    settings, shield = None, None
    try:
        if args.shield:
            from sb3_dacmp.shield import ClearanceShield

            shield = ClearanceShield(guard_steps=args.shield_guard_steps)
        elif args.shield_guard_steps != 1:
            raise ValueError("--shield-guard-steps needs --shield")

        fallback = fallback_from_args(args)
        model = load_model(Path(args.model))  # "reference": the shipped one
        if args.prior_setting is not None:
            settings = parse_settings(args.prior_setting, "--prior-setting")
            set_prior_kwargs(model, settings)
    except ValueError as e:
        parser.error(str(e))
    points = select_points(args.only)
    if not points:
        parser.error(f"--only matches no point; the points are {[p[0].split()[0] for p in POINTS]}")
    out = {"model": args.model, "seed": args.seed, "episodes": args.episodes, "prior_settings": settings, "points": []}
    goal = {} if args.goal_choice is None else {"goal_choice": args.goal_choice}
    out.update(goal)
    if shield is not None:
        out["shield"] = shield.config()
    if fallback is not None:
        out["fallback"] = fallback
    if args.json.exists():  # an interrupted table continues: points already on file with the same settings are kept
        old = json.loads(args.json.read_text())
        same = (args.model, args.seed, args.episodes, settings, args.goal_choice, out.get("shield"), out.get("fallback"))
        if (old.get("model"), old.get("seed"), old.get("episodes"), old.get("prior_settings"), old.get("goal_choice"),
                old.get("shield"), old.get("fallback")) == same:
            out["points"] = old["points"]
    done = {p["label"] for p in out["points"]}
    for label, scenario, paper in points:
        if label in done:
            continue
        t0 = time.time()
        res = evaluate_model(model, args.episodes, seed=args.seed, n_envs=args.n_envs, env_kwargs={"backend": "pybullet", **goal, **scenario},
                             shield=shield, fallback=fallback)
        row = {"label": label, "scenario": scenario, "paper": paper, "wall_s": round(time.time() - t0, 1),
               **{k: res[k] for k in ("ASR", "SSR", "collision_rate", "APE", "AOE", "ABAE")}}
        if fallback is not None:
            row["fallback"] = {k: res["fallback"][k] for k in ("episodes_handed", "asr_handed", "asr_kept", "planning_s_per_episode",
                                                                "handed_back", "motion_replans", "handed_late", "asr_handed_late",
                                                                "watch_replans", "mass_estimate_median", "speed_estimate_median") if k in res["fallback"]}
        out["points"].append(row)
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2))
        print(f"{label}: ASR {row['ASR']:.3f} SSR {row['SSR']:.3f} contacts {row['collision_rate']:.3f} ({row['wall_s']} s)", flush=True)
    print(f"\n| scenario ({args.episodes} PyBullet episodes of seed {args.seed}) | paper | ASR | SSR | collision rate | AOE [rad] |")
    print("|---|---|---|---|---|---|")
    for r in out["points"]:
        paper = f"{r['paper']:.2f}" if isinstance(r["paper"], float) else r["paper"]
        print(f"| {r['label']} | {paper} | {r['ASR']:.3f} | {r['SSR']:.3f} | {r['collision_rate']:.3f} | {r['AOE']:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
