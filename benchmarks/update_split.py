"""One DualPPO update's time split, fp32 against bf16 side by side in one run:
``python -m benchmarks.update_split [--rounds 3] [--phase early|late|both]``.

Two models of the default training config (64 momentum envs with contacts, the goal
configuration observed, C = 80 000, N = 8 000, 9 epochs, the paper's networks), one with
``train_precision="fp32"`` and one with ``"bf16"``, trained update by update in alternation (so a
slow spell of the machine hits both). Each update is split into simulation (the env's step),
policy inference, the expert, hindsight relabelling, the gradient steps and the rest (the
rollout's own bookkeeping: log-probabilities of executed expert actions, buffers, bootstraps).
``early``: the phase with TESG and relabelling on (the paper's first 15 updates; relabelling runs
for 70); ``late``: neither (the last 80 of 150 updates). Prints medians over the rounds and the
bf16 / fp32 ratios, and the projected wall clock of 150 updates (15 early with guidance, 55 with
relabelling only, counted as early — an over-estimate —, 80 late).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from envs.space_manipulator.vec_env import SpaceManipulatorVecEnv
from sb3_dacmp import DualPPO

PARTS = ("env", "inference", "expert", "relabel", "gradient", "other", "total")


def make(precision: str, phase: str, n_envs: int, n_steps: int) -> DualPPO:
    early = phase == "early"
    return DualPPO(
        "DualAgentPolicy", SpaceManipulatorVecEnv(n_envs, goal_joint_obs=True), n_steps=n_steps, batch_size=n_envs * n_steps // 10,
        n_epochs=9, seed=0, train_precision=precision, guidance="tesg" if early else "none", her_updates=70 if early else 0,
        expert={"class": "sb3_dacmp.experts.paper_prior", "kwargs": {"checker": "geometry"}} if early else None,
    )


def one_update(model: DualPPO) -> dict:
    t0 = time.perf_counter()
    model.learn(model.n_steps * model.n_envs, reset_num_timesteps=False)
    total = time.perf_counter() - t0
    t = model.timings
    row = {"env": t["rollout_env_s"], "inference": t["rollout_inference_s"], "expert": t["rollout_expert_s"],
           "relabel": t.get("rollout_relabel_s", 0.0), "gradient": t["update_s"], "total": total}
    row["other"] = total - sum(row[k] for k in ("env", "inference", "expert", "relabel", "gradient"))
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3, help="updates per model and phase (medians)")
    parser.add_argument("--phase", choices=("early", "late", "both"), default="both")
    parser.add_argument("--n-envs", type=int, default=64)
    parser.add_argument("--n-steps", type=int, default=1250, help="steps per env per update (64 x 1250 = the paper's C)")
    args = parser.parse_args(argv)
    phases = ("early", "late") if args.phase == "both" else (args.phase,)
    medians = {}
    for phase in phases:
        models = {p: make(p, phase, args.n_envs, args.n_steps) for p in ("fp32", "bf16")}
        rows = {p: [] for p in models}
        for r in range(args.rounds):
            for p, m in models.items():
                rows[p].append(one_update(m))
                print(f"{phase} round {r + 1} {p}: " + ", ".join(f"{k} {rows[p][-1][k]:.1f}" for k in PARTS) + " s", flush=True)
        medians[phase] = {p: {k: float(np.median([row[k] for row in rows[p]])) for k in PARTS} for p in models}
        print(f"\n{phase} phase, median of {args.rounds} updates per precision (s)")
        print(f"{'part':<12}{'fp32':>9}{'bf16':>9}{'bf16/fp32':>11}")
        for k in PARTS:
            a, b = medians[phase]["fp32"][k], medians[phase]["bf16"][k]
            print(f"{k:<12}{a:>9.2f}{b:>9.2f}{(b / a if a > 0 else float('nan')):>11.2f}")
        print()
    if len(phases) == 2:
        for p in ("fp32", "bf16"):
            est = 70 * medians["early"][p]["total"] + 80 * medians["late"][p]["total"]
            print(f"projected 150 updates in {p}: {est / 60:.0f} min (70 early-phase + 80 late-phase updates)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
