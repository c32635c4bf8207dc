"""Mean and spread of one configuration over its seeds:
``python -m sb3_dacmp.analysis.seeds A_eval.json B_eval.json [...] [--label NAME] [--markdown]``.

Each file is an evaluation JSON (``python -m sb3_dacmp.evaluate ... --json`` or the
``*_eval.json`` of ``python -m sb3_dacmp.train``), one per seed of the same configuration. The
evaluations must be comparable — the same episodes (seed, number, env count) and scenario —
or the spread would mix tasks with seeds, so that is checked. Prints each metric's mean, its
sample standard deviation over the seeds (ddof = 1, as ``experiments report``) and the
standard error of the mean, and with ``--markdown`` one README table row.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any, Dict, List, Sequence

from ..experiments.report import _mean_std

METRICS = ("ASR", "SSR", "collision_rate", "APE", "AOE", "ABAE")
# what must agree for the evaluations to be over the same episodes
SAME_EPISODES = ("episodes", "seed", "n_envs", "backend", "env_kwargs")


ENV_DEFAULTS = {"goal_choice": "nearest"}  # keywords an evaluation may or may not write down at their default


def _filled(cfg: Dict[str, Any]) -> Dict[str, Any]:
    """An evaluation's config with the env keywords' defaults filled in (a later version of the
    training command records ``goal_choice`` where an earlier one left it out)."""
    return {**cfg, "env_kwargs": {**ENV_DEFAULTS, **(cfg.get("env_kwargs") or {})}}


def load(paths: Sequence[str]) -> List[Dict[str, Any]]:
    if len(paths) < 2:
        raise ValueError(f"need the evaluations of at least 2 seeds, got {len(paths)} file(s)")
    results = []
    for p in paths:
        path = Path(p)
        if not path.exists():
            raise ValueError(f"{p}: no such file")
        r = json.loads(path.read_text())
        missing = [k for k in METRICS if k not in r]
        if missing:
            raise ValueError(f"{p}: not an evaluation JSON (no {missing})")
        results.append(r)
    first = _filled(results[0].get("config", {}))
    for p, r in zip(paths[1:], results[1:]):
        cfg = _filled(r.get("config", {}))
        for k in SAME_EPISODES:
            if cfg.get(k) != first.get(k):
                raise ValueError(f"{p}: config[{k!r}] = {cfg.get(k)!r}, but {paths[0]} has {first.get(k)!r}: "
                                 "the seeds must be evaluated over the same episodes")
    return results


def summarize(results: Sequence[Dict[str, Any]]) -> Dict[str, Dict[str, float]]:
    out = {}
    for k in METRICS:
        mean, std = _mean_std([float(r[k]) for r in results])
        out[k] = {"mean": mean, "std": std, "sem": std / math.sqrt(len(results))}
    return out


def markdown_row(label: str, summary: Dict[str, Dict[str, float]]) -> str:
    cells = []
    for k in METRICS:
        digits = 3 if k in ("ASR", "SSR", "collision_rate") else 4
        cells.append(f"{summary[k]['mean']:.{digits}f} ± {summary[k]['std']:.{digits}f}")
    return "| " + label + " | " + " | ".join(cells) + " |"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("evals", nargs="+", help="one evaluation JSON per seed")
    ap.add_argument("--label", default="mean ± std over seeds", help="first cell of the markdown row")
    ap.add_argument("--markdown", action="store_true", help="also print a README table row")
    args = ap.parse_args(argv)
    try:
        results = load(args.evals)
    except ValueError as e:
        ap.error(str(e))
    s = summarize(results)
    print(f"{len(results)} seeds, {int(results[0]['episodes'])} episodes each")
    print(f"{'metric':<15}{'mean':>10}{'std':>10}{'sem':>10}   per seed")
    for k in METRICS:
        per = "  ".join(f"{float(r[k]):.4f}" for r in results)
        print(f"{k:<15}{s[k]['mean']:>10.4f}{s[k]['std']:>10.4f}{s[k]['sem']:>10.4f}   {per}")
    if args.markdown:
        print(markdown_row(args.label, s))


if __name__ == "__main__":
    main()
