"""Plot learning curves: ``python -m benchmarks.plot_learning dacmp noguidance [--baseline rrt_pid_baseline.json]``.

Reads ``benchmarks/results/<name>_curve.csv`` (written by ``benchmarks.learning``) and draws, per
metric (ASR, ABAE, APE, AOE), the rollout curve (solid: the executed, partly expert-driven
episodes during guidance) and the periodic deterministic evaluation of the agents alone
(markers), with the RRT*+PID baseline as a horizontal line. Writes
``benchmarks/results/learning_curves.png``.

``--seeds LABEL`` takes the names as seeds of one configuration and draws, per metric, the mean
over them (rollouts: line; deterministic evaluations: markers) with a band of one sample
standard deviation, over the updates all of them reached.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

RESULTS = Path("benchmarks/results")
METRICS = (("ASR", "ASR"), ("ABAE", "ABAE [rad]"), ("APE", "APE [m]"), ("AOE", "AOE [rad]"))


def read_curve(name: str):
    path = RESULTS / f"{name}_curve.csv"
    if not path.exists():
        raise SystemExit(f"{path} does not exist: run python -m benchmarks.learning --name {name} first")
    return list(csv.DictReader(path.open()))


def _mean_std(columns):
    """Mean and sample std (ddof = 1) over the seeds of each row of ``columns`` (seeds x points)."""
    import numpy as np

    a = np.asarray(columns, float)
    return a.mean(0), a.std(0, ddof=1)


def _plot_runs(axes, names) -> None:
    for n, name in enumerate(names):
        rows = read_curve(name)
        colour = f"C{n}"
        x = [int(r["update"]) + 1 for r in rows]
        for ax, (key, label) in zip(axes.flat, METRICS):
            ax.plot(x, [float(r[key]) for r in rows], color=colour, lw=1.2, label=f"{name} (rollouts)")
            ev = [(xi, float(r[f"eval_{key}"])) for xi, r in zip(x, rows) if r.get(f"eval_{key}", "") != ""]
            if ev:
                ax.plot(*zip(*ev), "o--", color=colour, ms=3, lw=0.8, label=f"{name} (deterministic eval)")
            ax.set_ylabel(label)


def _plot_seeds(axes, label, curves) -> None:
    n = min(len(rows) for rows in curves)  # the updates every seed reached
    x = [int(r["update"]) + 1 for r in curves[0][:n]]
    for ax, (key, ylabel) in zip(axes.flat, METRICS):
        mean, std = _mean_std([[float(r[key]) for r in rows[:n]] for rows in curves])
        ax.plot(x, mean, color="C0", lw=1.2, label=f"{label} (rollouts, mean of {len(curves)} seeds)")
        ax.fill_between(x, mean - std, mean + std, color="C0", alpha=0.2)
        at = [i for i in range(n) if all(rows[i].get(f"eval_{key}", "") != "" for rows in curves)]
        if at:
            mean, std = _mean_std([[float(rows[i][f"eval_{key}"]) for i in at] for rows in curves])
            xs = [x[i] for i in at]
            ax.errorbar(xs, mean, yerr=std, fmt="o--", color="C1", ms=3, lw=0.8, capsize=2,
                        label=f"{label} (deterministic eval, mean ± std)")
        ax.set_ylabel(ylabel)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="+", help="run names (benchmarks/results/<name>_curve.csv)")
    parser.add_argument("--baseline", default="rrt_pid_baseline.json", help="RRT*+PID result in benchmarks/results ('' for none)")
    parser.add_argument("--out", type=Path, default=RESULTS / "learning_curves.png")
    parser.add_argument("--seeds", metavar="LABEL", help="the names are seeds of one configuration: draw mean +- std")
    args = parser.parse_args(argv)
    if args.seeds is not None and len(args.names) < 2:
        parser.error(f"--seeds needs the runs of at least 2 seeds, got {len(args.names)}")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    baseline = json.loads((RESULTS / args.baseline).read_text()) if args.baseline else None
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    if args.seeds is not None:
        _plot_seeds(axes, args.seeds, [read_curve(name) for name in args.names])
    else:
        _plot_runs(axes, args.names)
    for ax, (key, _) in zip(axes.flat, METRICS):
        if baseline is not None:
            ax.axhline(baseline[key], color="k", ls=":", lw=1, label="RRT*+PID")
        ax.grid(alpha=0.3)
    for ax in axes[1]:
        ax.set_xlabel("update (80 000 transitions each)")
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
