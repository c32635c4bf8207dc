"""``python -m sb3_dacmp.experiments run GRID [--results DIR] [--address ADDR] [--num-cpus N] [--only M ...]``
and ``python -m sb3_dacmp.experiments report DIR [--out DIR]``."""

from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sb3_dacmp.experiments", description="Grids of methods x seeds on Ray, and their reports")
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run (or continue) the trials of a grid file")
    run.add_argument("grid", help="grid file, e.g. experiments/table2.yml")
    run.add_argument("--results", default=None, help="results folder (default: the grid's 'results')")
    run.add_argument("--address", default=None, help="an existing Ray cluster (e.g. HEAD:6379 or 'auto'); default: start Ray here")
    run.add_argument("--num-cpus", type=int, default=None, help="CPUs Ray may use here (default: all)")
    run.add_argument("--only", nargs="+", default=None, help="run only these methods of the grid")
    rep = sub.add_parser("report", help="table (markdown + CSV) and curve figure of a results folder")
    rep.add_argument("results")
    rep.add_argument("--out", default=None, help="where to write (default: the results folder)")
    args = parser.parse_args(argv)
    try:
        if args.command == "run":
            from .runner import run_grid

            for s in run_grid(args.grid, args.results, args.address, args.num_cpus, args.only):
                print(f"{s['name']} seed {s['seed']}: ASR {s['ASR']}")
        else:
            from .report import write_report

            for kind, path in write_report(args.results, args.out).items():
                print(f"{kind}: {path}")
    except ValueError as e:
        parser.error(str(e))
    return 0


if __name__ == "__main__":
    sys.exit(main())
