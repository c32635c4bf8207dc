"""``python -m sb3_dacmp.experiments run GRID [--results DIR] [--address ADDR] [--num-cpus N] [--only M ...] [--local]``,
``python -m sb3_dacmp.experiments status GRID [--results DIR]``,
``python -m sb3_dacmp.experiments report DIR [--out DIR]`` and
``python -m sb3_dacmp.experiments sweep (--model M | --expert rrt) --scenario NAME --values 0,1,3`` and
``python -m sb3_dacmp.experiments sweeps experiments/robustness.yml (--model reference | --expert rrt)`` and
``python -m sb3_dacmp.experiments compare experiments/robustness.yml --labels LABEL [LABEL ...]``."""

from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    from ..evaluation import EXPERT_KINDS

    EXPERTS = tuple(EXPERT_KINDS)
    parser = argparse.ArgumentParser(prog="python -m sb3_dacmp.experiments", description="Grids of methods x seeds on Ray, and their reports")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run (or continue) the trials of a grid file")
    run.add_argument("grid", help="grid file, e.g. experiments/table2.yml")
    run.add_argument("--results", default=None, help="results folder (default: the grid's 'results')")
    run.add_argument("--address", default=None, help="an existing Ray cluster (e.g. HEAD:6379 or 'auto'); default: start Ray here")
    run.add_argument("--num-cpus", type=int, default=None, help="CPUs Ray may use here (default: all)")
    run.add_argument("--only", nargs="+", default=None, help="run only these methods of the grid")
    run.add_argument("--local", action="store_true", help="no Ray: the trials one after another in this process")
    st = sub.add_parser("status", help="which trials of a grid are done, part-way (update k of n) or not started, and the hours left")
    st.add_argument("grid", help="grid file, e.g. experiments/table2.yml")
    st.add_argument("--results", default=None, help="results folder (default: the grid's 'results')")
    st.add_argument("--only", nargs="+", default=None, help="only these methods of the grid")
    rep = sub.add_parser("report", help="table (markdown + CSV) and curve figure of a results folder")
    rep.add_argument("results")
    rep.add_argument("--out", default=None, help="where to write (default: the results folder)")
    sw = sub.add_parser("sweep", help="evaluate a model (or a model-based baseline) across the values of one scenario")
    what = sw.add_mutually_exclusive_group(required=True)
    what.add_argument("--model", help="a saved model (.zip)")
    what.add_argument("--expert", choices=EXPERTS, help="a model-based baseline")
    sw.add_argument("--scenario", required=True, help="a scenario keyword of the env, e.g. disturbance_torque")
    sw.add_argument("--values", required=True, help="comma-separated values, e.g. 0,1,3,5,10")
    sw.add_argument("--episodes", type=int, default=1000)
    sw.add_argument("--seed", type=int, default=0)
    sw.add_argument("--extra", nargs="*", default=[], help="fixed scenario keywords KEY=VALUE (e.g. wheel_model=budget)")
    sw.add_argument("--out", default="benchmarks/results/sweeps")
    sw.add_argument("--label", default=None)
    sw.add_argument("--address", default=None)
    sw.add_argument("--num-cpus", type=int, default=None)
    su = sub.add_parser("sweeps", help="every sweep of a suite file (e.g. experiments/robustness.yml) for one model or baseline")
    su.add_argument("suite", help="suite file, e.g. experiments/robustness.yml")
    what = su.add_mutually_exclusive_group(required=True)
    what.add_argument("--model", help="a saved model (.zip), or 'reference' (the shipped one)")
    what.add_argument("--expert", choices=EXPERTS, help="a model-based baseline")
    su.add_argument("--episodes", type=int, default=None, help="episodes per point (default: the suite's)")
    su.add_argument("--only", nargs="+", default=None, help="run only these sweeps of the suite")
    su.add_argument("--label", default=None, help="file prefix (default: the model's file name, or rrt_pid / gjm_pid / rrt-closed_pid)")
    su.add_argument("--out", default=None, help="folder (default: the suite's 'out')")
    su.add_argument("--address", default=None)
    su.add_argument("--num-cpus", type=int, default=None)
    co = sub.add_parser("compare", help="the sweeps of several models or baselines side by side (table and figure)")
    co.add_argument("suite", help="suite file, e.g. experiments/robustness.yml")
    co.add_argument("--labels", nargs="+", required=True, help="the subjects' file prefixes, e.g. ft_ref_control rrt_pid")
    co.add_argument("--dir", default=None, help="folder of the sweep files (default: the suite's 'out')")
    co.add_argument("--stem", default="compare", help="output file name without extension (default: compare)")
    args = parser.parse_args(argv)
    try:
        if args.command == "run":
            from .runner import run_grid

            for s in run_grid(args.grid, args.results, args.address, args.num_cpus, args.only, args.local):
                print(f"{s['name']} seed {s['seed']}: ASR {s['ASR']}")
        elif args.command == "status":
            from .runner import grid_status

            rows = grid_status(args.grid, args.results, args.only)
            left = [r["hours_left"] for r in rows if r["state"] != "done"]
            for r in rows:
                where = f"update {r['updates']} of {r['budget']}" if r["budget"] else "evaluation only"
                rate = f", {r['s_per_update']:.0f} s per update" if r["s_per_update"] else ""
                hours = "" if r["state"] == "done" else (f", {r['hours_left']:.1f} h left" if r["hours_left"] is not None else ", not timed yet")
                print(f"{r['method']} seed {r['seed']}: {r['state']} ({where}{rate}{hours})")
            known = [h for h in left if h is not None]
            print(f"{sum(r['state'] == 'done' for r in rows)} of {len(rows)} trials done; "
                  f"{sum(known):.1f} h left on the timed ones" + (f", {len(left) - len(known)} not timed" if len(known) < len(left) else ""))
        elif args.command == "sweep":
            from .sweep import run_sweep

            try:
                values = [float(v) for v in args.values.split(",") if v.strip()]
            except ValueError:
                raise ValueError(f"--values must be comma-separated numbers, got {args.values!r}") from None
            extra = {}
            for item in args.extra:
                key, sep, val = item.partition("=")
                if not sep:
                    raise ValueError(f"--extra takes KEY=VALUE, got {item!r}")
                try:
                    extra[key] = float(val)
                except ValueError:
                    extra[key] = val
            rep = run_sweep(args.scenario, values, args.model, args.expert, args.episodes, args.seed, extra, args.out,
                            args.label, args.address, args.num_cpus)
            for p in rep["points"]:
                print(f"{args.scenario} = {p['value']:g}: ASR {p['ASR']:.3f} APE {p['APE']:.4f} AOE {p['AOE']:.4f} ABAE {p['ABAE']:.4f}")
        elif args.command == "sweeps":
            from .sweep import run_suite

            if args.episodes is not None and args.episodes < 1:
                raise ValueError(f"--episodes must be a positive integer, got {args.episodes}")
            summary = run_suite(args.suite, args.model, args.expert, args.episodes, args.only, args.label, args.out,
                                args.address, args.num_cpus)
            for name, rep in summary["sweeps"].items():
                print(f"{name}: " + ", ".join(f"{p['value']:g} -> ASR {p['ASR']:.3f}" for p in rep["points"]))
        elif args.command == "compare":
            from .sweep import compare_sweeps

            res = compare_sweeps(args.suite, args.labels, args.dir, args.stem)
            print(f"wrote {args.stem}.md and {args.stem}.png: {len(res['sweeps'])} sweeps"
                  + (f"; not on file: {', '.join(res['missing'])}" if res["missing"] else ""))
        else:
            from .report import write_report

            for kind, path in write_report(args.results, args.out).items():
                print(f"{kind}: {path}")
    except ValueError as e:
        parser.error(str(e))
    return 0


if __name__ == "__main__":
    sys.exit(main())
