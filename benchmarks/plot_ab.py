"""A/B learning comparison: ``python -m benchmarks.plot_ab CONTROL VARIANT [--updates 40] [--out ab.png]``.

Reads ``benchmarks/results/<name>_curve.csv`` of two runs on the same seed and budget and the
``train/<agent>/std`` scalars of their TensorBoard logs (``runs/<name>/tb``; without one, the curve's
``std_<agent>`` columns), and draws the
periodic deterministic evaluation (ASR, APE) and each agent's exploration sigma per update.
Prints the evaluation rows side by side (the numbers the README quotes).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from benchmarks.plot_learning import RESULTS, read_curve


def tb_scalars(name: str, tag: str):
    """(step, value) of one TensorBoard scalar of run ``name`` (all event files of its log)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = []
    for f in sorted(Path("runs", name, "tb").rglob("events.out.tfevents.*")):
        acc = EventAccumulator(str(f), size_guidance={"scalars": 0})
        acc.Reload()
        if tag in acc.Tags().get("scalars", []):
            out += [(e.step, e.value) for e in acc.Scalars(tag)]
    return sorted(out)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("control")
    parser.add_argument("variant")
    parser.add_argument("--updates", type=int, default=40, help="compare the first N updates")
    parser.add_argument("--out", type=Path, default=None, help="figure (default benchmarks/results/ab_<variant>.png)")
    args = parser.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    table = {}
    for n, name in enumerate((args.control, args.variant)):
        rows = [r for r in read_curve(name) if int(r["update"]) < args.updates]
        ev = [(int(r["update"]) + 1, float(r["eval_ASR"]), float(r["eval_APE"])) for r in rows if r.get("eval_ASR", "") != ""]
        table[name] = {u: (a, p) for u, a, p in ev}
        axes[0].plot([e[0] for e in ev], [e[1] for e in ev], "o-", color=f"C{n}", label=name)
        axes[1].plot([e[0] for e in ev], [e[2] for e in ev], "o-", color=f"C{n}", label=name)
        for agent, ls in (("manipulator", "-"), ("base", "--")):
            pts = [(s / 80_000, v) for s, v in tb_scalars(name, f"train/{agent}/std") if s <= args.updates * 80_000]
            if not pts:  # no TensorBoard log here (a committed run): the curve's rollout sigma, the same value per update
                pts = [(int(r["update"]) + 1, float(r[f"std_{agent}"])) for r in rows if r.get(f"std_{agent}", "") != ""]
            if pts:
                axes[2].plot([s for s, _ in pts], [v for _, v in pts], ls, color=f"C{n}", label=f"{name} {agent}")
    axes[0].set_ylabel("eval ASR (256 momentum episodes)")
    axes[1].set_ylabel("eval APE [m]")
    axes[2].set_ylabel("action sigma (train/<agent>/std)")
    for ax in axes:
        ax.set_xlabel("update")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    out = args.out or RESULTS / f"ab_{args.variant}.png"
    fig.savefig(out, dpi=110)
    print(f"{'update':>6}  {args.control:>24}  {args.variant:>24}   (eval ASR / APE)")
    for u in sorted(set(table[args.control]) | set(table[args.variant])):
        cells = [f"{table[n][u][0]:.3f} / {table[n][u][1]:.4f}" if u in table[n] else "-" for n in (args.control, args.variant)]
        print(f"{u:>6}  {cells[0]:>24}  {cells[1]:>24}")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
