"""The ceiling table (issue 33): what the trajectory-optimisation expert reaches, beside DACMP and
the RRT*+PID baselines, on the same PyBullet episodes.

Every evaluation here is ``python -m sb3_dacmp.evaluate ... --episodes N --n-envs 2 --seed 0``:
env i is seeded ``seed + i`` and its records come in order, env 0's first, so the first N
episodes of a run with 2 envs are env 0's first N/2 and env 1's first N/2 — records
``0 .. N/2-1`` and ``500 .. 500+N/2-1`` of a 1000-episode run. The table compares every row on
that subset.

    python -m benchmarks.ceiling --trajopt benchmarks/results/ceiling/trajopt_200.json \\
        --mpc benchmarks/results/ceiling/trajopt-mpc_100.json --out benchmarks/results/ceiling/table.md
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Dict, List, Sequence

import numpy as np

from sb3_dacmp.analysis.failures import THRESHOLDS
from envs.space_manipulator.task import aggregate_metrics

RESULTS = Path(__file__).resolve().parent / "results"
# The 1000-episode PyBullet evaluations of the learned planner and the baselines (seed 0, 2 envs).
REFERENCE_ROWS = (
    ("DACMP, bf16, seed 0", "dacmp_gj_bf16_s0_eval.json"),
    ("DACMP, fp32, seed 0", "ab_goal_joints_eval.json"),
    ("DACMP, fp32, seed 1", "dacmp_gj_s1_eval.json"),
    ("DACMP, fp32, seed 2", "dacmp_gj_s2_eval.json"),
    ("RRT*+PID (the paper's prior)", "rrt_pid_baseline.json"),
    ("RRT*+PID, closed loop", "rrt_closed_pid_baseline.json"),
)
CLASSES = ("success", "no feasible plan", "contact", "attitude alone", "pose", "window")


def subset(records: Sequence[Dict], n: int, total: int, n_envs: int = 2) -> List[Dict]:
    """The records of the first ``n`` episodes (``n_envs`` envs) of a run of ``total`` episodes."""
    per = [total // n_envs + (i < total % n_envs) for i in range(n_envs)]
    want = [n // n_envs + (i < n % n_envs) for i in range(n_envs)]
    start = np.concatenate([[0], np.cumsum(per)[:-1]])
    return [records[s + k] for s, w in zip(start, want) for k in range(w)]


def failure_class(r: Dict) -> str:
    """Why an episode failed: no feasible plan on the model (trajectory optimisation only), a
    contact, the bus attitude alone (pose within its thresholds over the final window), the pose,
    or the window (the means meet the thresholds, some final step did not)."""
    if r["success"]:
        return "success"
    if "model_success" in r and not r["model_success"]:
        return "no feasible plan"
    if r["collision"]:
        return "contact"
    over = {k for k, (field, eps) in THRESHOLDS.items() if r[field] > eps}  # final-window means above their thresholds
    return "attitude alone" if over == {"att"} else "pose" if over else "window"


def wilson(k: float, n: int, z: float = 1.96) -> tuple:
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return c - h, c + h


def row(name: str, recs: Sequence[Dict], seconds: float = float("nan")) -> Dict:
    n = len(recs)
    agg = aggregate_metrics(recs)
    classes = [failure_class(r) for r in recs]
    return {"name": name, "n": n, "ASR": agg["ASR"], "ci": wilson(agg["ASR"] * n, n), "SSR": agg["SSR"], "collision": agg["collision_rate"],
            "APE": agg["APE"], "AOE": agg["AOE"], "ABAE": agg["ABAE"], "seconds": seconds,
            "planned": all("model_success" in r for r in recs), **{c: classes.count(c) / n for c in CLASSES}}


def table(rows: Sequence[Dict]) -> str:
    head = ("| policy | episodes | ASR (95 % CI) | SSR | collision | APE (m) | AOE (rad) | ABAE (rad) | s / episode | "
            + " | ".join(f"fail: {c}" for c in CLASSES[1:]) + " |")
    lines = [head, "|" + "---|" * (9 + len(CLASSES) - 1)]
    for r in rows:
        sec = "" if math.isnan(r["seconds"]) else f"{r['seconds']:.1f}"
        lines.append(f"| {r['name']} | {r['n']} | {r['ASR']:.3f} ({r['ci'][0]:.3f}–{r['ci'][1]:.3f}) | {r['SSR']:.3f} | "
                     f"{r['collision']:.3f} | {r['APE']:.4f} | {r['AOE']:.4f} | {r['ABAE']:.4f} | {sec} | "
                     + " | ".join("–" if c == "no feasible plan" and not r["planned"] else f"{r[c]:.3f}" for c in CLASSES[1:])
                     + " |")
    return "\n".join(lines)


def model_row(name: str, recs: Sequence[Dict]) -> str:
    n = len(recs)
    k = sum(bool(r["model_success"]) for r in recs)
    within = sum(bool(r["model_check"]["within"]) for r in recs)
    lo, hi = wilson(k, n)
    return (f"| {name} | {n} | {k / n:.3f} ({lo:.3f}–{hi:.3f}) | {within / n:.3f} | "
            f"{float(np.mean([r['model_check']['e_att'] for r in recs])):.4f} |")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.ceiling", description=__doc__.split("\n\n")[0])
    p.add_argument("--trajopt", type=Path, required=True, help="evaluate --expert trajopt --json output")
    p.add_argument("--mpc", type=Path, default=None, help="evaluate --expert trajopt-mpc --json output")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    runs = {"open loop": json.loads(args.trajopt.read_text())}
    if args.mpc is not None:
        runs["receding horizon"] = json.loads(args.mpc.read_text())
    parts = []
    for label, run in runs.items():
        n = len(run["per_episode"])
        recs = run["per_episode"]
        rows = [row(f"trajectory optimisation, {label}", recs, run["planning"]["mean_time_s"])]
        if label == "receding horizon":  # the open loop on the same (first n) episodes
            ol = runs["open loop"]
            rows.append(row("trajectory optimisation, open loop", subset(ol["per_episode"], n, len(ol["per_episode"])),
                            ol["planning"]["mean_time_s"]))
        for name, file in REFERENCE_ROWS:
            ref = json.loads((RESULTS / file).read_text())
            rows.append(row(name, subset(ref["per_episode"], n, len(ref["per_episode"]))))
        parts.append(f"### The first {n} episodes: {label}\n\n{table(rows)}\n")
    ol = runs["open loop"]["per_episode"]
    parts.insert(0, "### The model's ceiling: plans that meet all three thresholds on the momentum model\n\n"
                 "| plans | episodes | feasible, no contact (95 % CI) | within the thresholds | mean final bus attitude error (rad) |\n"
                 "|---|---|---|---|---|\n" + model_row("trajectory optimisation at reset", ol) + "\n")
    args.out.write_text("\n".join(parts))
    print(args.out.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
